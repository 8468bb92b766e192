"""Threefry on the CPU with its rounds unrolled: the same random bits, fewer kernels.

Why: every ``jax.random`` draw from a default (threefry) key hashes its counters with
threefry2x32. On the CPU, JAX lowers that hash as a rolled loop of 5 iterations (a
smaller program); XLA's CPU runtime then runs each iteration as its own kernels, over
the whole counter array each time, with the executor's gaps between them. On every
other backend JAX emits the rounds unrolled, the same function in one pass. The VTP
head draws dropout masks and Gumbel noise in every training step: with the unrolled
lowering on the CPU its step ran 1.09x (0.91-1.15x) faster at cpu-small, 1.07x
(1.02-1.17x) at cpu-tiny and 1.04x (0.98-1.04x) at released (2-core AMD EPYC Zen 4,
in-process alternation; benchmarks/RESULTS.md, session 14). The bits drawn do not
change, so neither do checkpoints, data streams or tests.

``train.py`` and the benchmarks call :func:`unroll_cpu_threefry` at start (evaluation
draws nothing unless ``stochastic_eval``); ``VTP_UNROLL_THREEFRY=0`` turns it off. It uses
JAX internals (``jax._src``): where they are missing it changes nothing and warns.
Functions already lowered keep the lowering they had.
"""

import warnings

from vtp_jax.host_memory import switched_off

ENV_SWITCH = "VTP_UNROLL_THREEFRY"


def _internals():
    """(register_lowering, threefry2x32_p, unrolled rule) from JAX's private modules."""
    from jax._src.interpreters import mlir
    from jax._src.random import threefry2x32

    return (mlir.register_lowering, threefry2x32.threefry2x32_p,
            threefry2x32._threefry2x32_lowering_rule)


def unroll_cpu_threefry() -> bool:
    """Lowers threefry2x32 on the CPU with its rounds unrolled (module doc).

    Returns:
      True if the unrolled lowering is now registered for the CPU; False when switched
      off (``VTP_UNROLL_THREEFRY=0``) or when JAX's internals have moved (with a
      ``RuntimeWarning``).
    """
    if switched_off(ENV_SWITCH):
        return False
    try:
        register_lowering, primitive, unrolled = _internals()
    except (ImportError, AttributeError) as e:
        warnings.warn(
            "vtp_jax.cpu_threefry.unroll_cpu_threefry: this JAX version does not have the "
            f"internals it replaces ({e}); threefry keeps JAX's rolled CPU lowering",
            RuntimeWarning, stacklevel=2)
        return False
    register_lowering(primitive, unrolled, platform="cpu")
    return True
