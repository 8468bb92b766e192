"""vtp_jax.host_memory: the kept-heap policy takes effect (a freed 64 MiB block stays
mapped for reuse instead of being unmapped), its switch, and its no-op fallbacks.

The policy checks run in subprocesses: it changes the whole process's allocator."""

import platform
import subprocess
import sys

import pytest

from vtp_jax import host_memory

from conftest import REPO_ROOT


# Prints the resident-set growth (MiB) that survives freeing a 64 MiB numpy block, and
# whether the policy was applied.
_PROBE = """
import numpy as np
from vtp_jax import host_memory
applied = host_memory.keep_freed_host_memory() if {apply} else False
def rss_mib():
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * 4096 / 2**20
before = rss_mib()
block = np.ones(64 * 2**20 // 8)  # touched: every page mapped
del block
print(applied, round(rss_mib() - before))
"""


glibc_linux = pytest.mark.skipif(
    platform.system() != "Linux" or platform.libc_ver()[0] != "glibc",
    reason="the policy is glibc's (elsewhere it is a no-op, tested below)")


def _probe(apply: bool, env_switch: str | None = None) -> tuple[str, int]:
    import os

    env = dict(os.environ)
    env.pop(host_memory.ENV_SWITCH, None)
    if env_switch is not None:
        env[host_memory.ENV_SWITCH] = env_switch
    out = subprocess.run([sys.executable, "-c", _PROBE.format(apply=apply)], cwd=REPO_ROOT,
                         env=env, capture_output=True, text=True, timeout=120, check=True)
    applied, kept = out.stdout.split()
    return applied, int(kept)


@glibc_linux
def test_freed_blocks_stay_mapped_only_with_the_policy():
    assert _probe(apply=False) == ("False", 0)  # glibc unmaps the freed block
    applied, kept = _probe(apply=True)
    assert applied == "True" and kept >= 60, kept  # kept in the heap for reuse


@glibc_linux
def test_switch_off_by_environment():
    assert _probe(apply=True, env_switch="0") == ("False", 0)


def test_no_op_without_glibc(monkeypatch):
    monkeypatch.setattr(host_memory.platform, "libc_ver", lambda: ("", ""))
    assert host_memory.keep_freed_host_memory() is False
    monkeypatch.setattr(host_memory.platform, "system", lambda: "Darwin")
    assert host_memory.keep_freed_host_memory() is False
