"""vtp_jax.host_memory: the kept-heap policy takes effect (a freed 64 MiB block stays
mapped for reuse instead of being unmapped, and an XLA program's 111 MiB temporary
buffer is not page-faulted anew on every run), its switch, and its no-op fallbacks.

The policy checks run in subprocesses: it changes the whole process's allocator."""

import platform

import pytest

from vtp_jax import host_memory

from conftest import run_python


# Prints the resident-set growth (MiB) that survives freeing {count} numpy blocks of
# {mib} MiB at once, and whether the policy was applied.
_PROBE = """
import numpy as np
from vtp_jax import host_memory
applied = host_memory.keep_freed_host_memory() if {apply} else False
def rss_mib():
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * 4096 / 2**20
before = rss_mib()
blocks = [np.ones({mib} * 2**20 // 8) for _ in range({count})]  # touched: every page mapped
del blocks
print(applied, round(rss_mib() - before))
"""


glibc_linux = pytest.mark.skipif(
    platform.system() != "Linux" or platform.libc_ver()[0] != "glibc",
    reason="the policy is glibc's (elsewhere it is a no-op, tested below)")


def _run_probe(code: str, env_switch: str | None = None, timeout: int = 120):
    """``code`` in a fresh CPU-only Python (warnings shown), with the policy's switch unset
    or set to ``env_switch``; the finished process."""
    return run_python(code, {host_memory.ENV_SWITCH: env_switch}, timeout)


def _probe(apply: bool, env_switch: str | None = None, *, mib: int = 64,
           count: int = 1) -> tuple[str, int]:
    code = _PROBE.format(apply=apply, mib=mib, count=count)
    applied, kept = _run_probe(code, env_switch).stdout.split()
    return applied, int(kept)


@glibc_linux
def test_freed_blocks_stay_mapped_only_with_the_policy():
    assert _probe(apply=False) == ("False", 0)  # glibc unmaps the freed block
    applied, kept = _probe(apply=True)
    assert applied == "True" and kept >= 60, kept  # kept in the heap for reuse


@glibc_linux
def test_switch_off_by_environment():
    assert _probe(apply=True, env_switch="0") == ("False", 0)


@glibc_linux
def test_the_heap_is_not_trimmed_however_much_is_freed_at_once():
    """More than the largest positive trim threshold (2 GiB - 1) freed at the top of the
    heap (three 800 MiB blocks, each below the mmap threshold) stays mapped: the policy
    turns trimming off rather than raising its bar."""
    applied, kept = _probe(apply=True, mib=800, count=3)
    assert applied == "True" and kept >= 2300, kept


# Prints whether the policy applied, the program's temporary buffer (MiB), the fewest
# page faults of three runs after the first, and whether async dispatch is on.
_XLA_PROBE = """
import resource
from vtp_jax import host_memory
{before}
applied = host_memory.keep_freed_host_memory() if {apply} else False
import jax, jax.numpy as jnp
x = jnp.ones((3072, 3072), jnp.float32)
@jax.jit
def f(x):  # buffers XLA cannot fuse away: 111 MiB of temporaries
    w = jnp.concatenate([jnp.cos(x) * 2.0, jnp.exp(x), jnp.tanh(x)], axis=0)
    return (jnp.sin(x) @ x[:256].T).sum() + jnp.sort(w[:, 0]).sum() + w[::7].sum()
run = f.lower(x).compile()
temp_mib = run.memory_analysis().temp_size_in_bytes / 2**20
run(x).block_until_ready()
faults = []
for _ in range(3):
    start = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    run(x).block_until_ready()
    faults.append(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - start)
print(applied, round(temp_mib), min(faults), jax.config.read("jax_cpu_enable_async_dispatch"))
"""


def _xla_probe(apply: bool, before: str = "") -> list[str]:
    out = _run_probe(_XLA_PROBE.format(apply=apply, before=before), timeout=300)
    return out.stdout.split() + [out.stderr]


@glibc_linux
def test_xla_temporaries_above_64_mib_are_not_faulted_anew_with_the_policy():
    applied, temp_mib, faults, async_dispatch, _ = _xla_probe(apply=False)
    # A buffer above glibc's 64 MiB arena heaps: mapped and zero-filled on every run.
    assert applied == "False" and int(temp_mib) > 64 and async_dispatch == "True"
    assert int(faults) >= int(temp_mib) * 256 * 0.9, faults  # ~every 4 KiB page of it
    applied, temp_mib, faults, async_dispatch, _ = _xla_probe(apply=True)
    assert applied == "True" and async_dispatch == "False"
    assert int(faults) < int(temp_mib) * 256 * 0.05, faults  # served from the kept heap


@glibc_linux
def test_a_call_after_jax_started_warns_and_keeps_async_dispatch():
    applied, _, _, async_dispatch, stderr = _xla_probe(
        apply=True, before="import jax.numpy as jnp; jnp.ones(1)")
    assert applied == "True" and async_dispatch == "True"
    assert "JAX's backends have started" in stderr and "before the first JAX" in stderr


@pytest.mark.parametrize("module", ["train", "evaluate", "vtp_jax.predict"])
def test_entry_points_start_no_jax_backend_at_import(module):
    """train.py, evaluate.py and vtp-predict call the policy first thing in main(); that is
    in time only if importing them computes nothing."""
    probe = (f"import {module}\n"
             "from jax._src import xla_bridge\n"
             "print(xla_bridge.backends_are_initialized())")
    out = _run_probe(probe, timeout=300)
    assert out.stdout.split()[-1] == "False", out.stdout + out.stderr


def test_no_op_without_glibc(monkeypatch):
    monkeypatch.setattr(host_memory.platform, "libc_ver", lambda: ("", ""))
    assert host_memory.keep_freed_host_memory() is False
    monkeypatch.setattr(host_memory.platform, "system", lambda: "Darwin")
    assert host_memory.keep_freed_host_memory() is False
