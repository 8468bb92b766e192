"""Host memory policy for CPU runs: keep freed blocks in glibc's heap for reuse.

Why: glibc serves every block above its mmap threshold (128 KiB, adapting up to 32 MiB)
with a fresh ``mmap`` and hands it back with ``munmap`` when freed. XLA's CPU runtime
allocates a program's buffers anew on every run, so on every step the kernel maps and
zero-fills the same pages again at their first touch: an exp over 16 M floats took 32
ms with the default policy and 13 ms with this one, the cpu-small head's forward /
train step 64 / 189 -> 52 / 174 ms (torch's eager head, which allocates the same way,
88 / 269 -> 82 / 240; 2-core AMD EPYC, one process, alternating, benchmarks/RESULTS.md
session 8). Serving those blocks from the heap and never trimming it keeps the pages
mapped: the process then holds its peak footprint until it exits, which a training or
evaluation process reaches in its first step anyway.

Two more things keep XLA's own buffers in that heap (benchmarks/RESULTS.md, session 13):

- The threshold is the largest glibc accepts (``MMAP_THRESHOLD_BYTES``, 2 GiB - 1): the
  released head's training step has a 1.39 GiB temporary buffer.
- JAX's CPU client runs computations inline, on the calling thread, instead of handing
  them to a dispatch thread (``jax_cpu_enable_async_dispatch=False``). glibc gives every
  other thread its own arena of 64 MiB heaps, and a larger block requested there is
  always mapped anew, whatever the threshold: with async dispatch the cpu-small head's
  91 MB buffer was mapped and zero-filled on every step (21,700 page faults per step),
  the released head's 1.4 GB (400,000). Inline, the block comes from the main heap:
  0 and 16,000 page faults. The caller waits for the result where it would otherwise
  block on it; the work itself still runs on XLA's thread pool. It only takes effect
  before JAX's CPU backend starts (``keep_freed_host_memory`` warns otherwise), and
  only for the CPU client.

``train.py``, ``evaluate.py``, ``vtp-predict`` and the benchmarks call
:func:`keep_freed_host_memory` at start; ``VTP_KEEP_FREED_MEMORY=0`` turns it all off.
It is a no-op (returning False) off Linux, without glibc, or when glibc refuses the
setting.
"""

import ctypes
import os
import platform
import warnings


# mallopt parameters (glibc's malloc.h).
_M_TRIM_THRESHOLD = -1
_M_MMAP_THRESHOLD = -3
# Blocks up to this size come from the heap (larger ones are still mapped anew); mallopt
# takes a C int, so this is the most it can be.
MMAP_THRESHOLD_BYTES = 2 ** 31 - 1
# Free memory at the top of the heap is never returned to the system: -1 turns glibc's
# trimming off (mallopt(3)). The largest positive setting, 2 GiB - 1, still trimmed
# whenever more than that lay free at the top at once, as when a process runs two
# frameworks' steps in turn: the paper head's JAX train step then faulted up to
# 436,000 pages (1.7 GB) back in, 2.9 -> 4.9 s, alternated with PyTorch's in one
# process (benchmarks/RESULTS.md, session 23).
TRIM_THRESHOLD_BYTES = -1

ENV_SWITCH = "VTP_KEEP_FREED_MEMORY"
_OFF_VALUES = ("0", "false", "no", "off")


def switched_off(env_var: str) -> bool:
    """True when the environment variable ``env_var`` turns a process-wide CPU policy
    off (0, false, no or off; unset means on): this one's and ``vtp_jax.cpu_threefry``'s."""
    return os.environ.get(env_var, "1").strip().lower() in _OFF_VALUES


def keep_freed_host_memory() -> bool:
    """Sets glibc's mmap and trim thresholds for this process and makes JAX's CPU client
    run computations inline (module doc). Call it before the first JAX computation.

    Returns:
      True if the policy is now in force; False when it is switched off
      (``VTP_KEEP_FREED_MEMORY=0``), off Linux/glibc, or refused by ``mallopt``.
    """
    if switched_off(ENV_SWITCH):
        return False
    if platform.system() != "Linux" or platform.libc_ver()[0] != "glibc":
        return False
    try:
        libc = ctypes.CDLL("libc.so.6")
    except OSError:
        return False
    mallopt = getattr(libc, "mallopt", None)
    if mallopt is None:
        return False
    mallopt.argtypes, mallopt.restype = (ctypes.c_int, ctypes.c_int), ctypes.c_int
    # mallopt returns 1 on success, 0 on a refused value.
    if not (mallopt(_M_MMAP_THRESHOLD, MMAP_THRESHOLD_BYTES) == 1
            and mallopt(_M_TRIM_THRESHOLD, TRIM_THRESHOLD_BYTES) == 1):
        return False
    _run_cpu_computations_inline()
    return True


def _run_cpu_computations_inline() -> None:
    """``jax_cpu_enable_async_dispatch=False`` (module doc), if JAX's backends have not
    started yet; a warning if they have, since the CPU client reads it once."""
    import jax

    if not jax.config.read("jax_cpu_enable_async_dispatch"):
        return
    try:  # a private function: should it go, the update below is merely late at worst
        from jax._src.xla_bridge import backends_are_initialized
    except ImportError:
        backends_are_initialized = lambda: False  # noqa: E731
    if backends_are_initialized():
        warnings.warn(
            "vtp_jax.host_memory.keep_freed_host_memory: JAX's backends have started, so "
            "CPU computations keep their async dispatch and XLA's buffers larger than 64 "
            "MiB are mapped anew on every run; call it before the first JAX computation",
            RuntimeWarning, stacklevel=3)
        return
    jax.config.update("jax_cpu_enable_async_dispatch", False)
