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

``train.py``, ``evaluate.py``, ``vtp-predict`` and the benchmarks call
:func:`keep_freed_host_memory` at start; ``VTP_KEEP_FREED_MEMORY=0`` turns it off. It is
a no-op (returning False) off Linux, without glibc, or when glibc refuses the setting.
"""

import ctypes
import os
import platform


# mallopt parameters (glibc's malloc.h).
_M_TRIM_THRESHOLD = -1
_M_MMAP_THRESHOLD = -3
# Blocks up to this size come from the heap (larger ones, rare, are still mapped anew).
MMAP_THRESHOLD_BYTES = 2 ** 30
# Free memory at the top of the heap is returned to the system only above this size.
TRIM_THRESHOLD_BYTES = 2 ** 31 - 1

ENV_SWITCH = "VTP_KEEP_FREED_MEMORY"


def keep_freed_host_memory() -> bool:
    """Sets glibc's mmap and trim thresholds (module doc) for this process.

    Returns:
      True if the policy is now in force; False when it is switched off
      (``VTP_KEEP_FREED_MEMORY=0``), off Linux/glibc, or refused by ``mallopt``.
    """
    if os.environ.get(ENV_SWITCH, "1").strip().lower() in ("0", "false", "no", "off"):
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
    return (mallopt(_M_MMAP_THRESHOLD, MMAP_THRESHOLD_BYTES) == 1
            and mallopt(_M_TRIM_THRESHOLD, TRIM_THRESHOLD_BYTES) == 1)
