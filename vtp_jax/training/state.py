"""The training state pytree and its construction from an ``init_fn`` and an optax optimiser.

The state holds no PRNG key: the per-step key is ``jax.random.fold_in(loop_key, state.step)``
(STYLE point 8), so a run resumed from a checkpoint reproduces the random stream exactly.
"""

from collections.abc import Callable
from typing import Any

import flax.struct
import jax
import jax.numpy as jnp
import optax


PyTree = Any
# ``init_fn(key) -> variables``: a Flax variables dict with "params" and optionally
# "batch_stats", e.g. ``lambda key: model.init({"params": key}, dummy, train=False)``.
InitFn = Callable[[jax.Array], dict]


class TrainState(flax.struct.PyTreeNode):
    """Everything that changes during training, as one pytree.

    Attributes:
        step: [] int32, number of train steps taken (skipped non-finite steps included), i.e.
            the index of the next batch.
        params: model parameters.
        batch_stats: BatchNorm running statistics ({} for models without BatchNorm).
        opt_state: optax optimiser state.
        skipped_steps: [] int32, consecutive steps skipped because the loss or a gradient was
            non-finite (reset to 0 by the next finite step).
        total_skipped: [] int32, all skipped steps since the start of the run.
    """

    step: jax.Array
    params: PyTree
    batch_stats: PyTree
    opt_state: optax.OptState
    skipped_steps: jax.Array
    total_skipped: jax.Array

    def to_dict(self) -> dict:
        """The plain dict that is checkpointed (keys match the field names)."""
        return {
            "step": self.step,
            "params": self.params,
            "batch_stats": self.batch_stats,
            "opt_state": self.opt_state,
            "skipped_steps": self.skipped_steps,
            "total_skipped": self.total_skipped,
        }

    @classmethod
    def from_dict(cls, tree: dict) -> "TrainState":
        """Inverse of :meth:`to_dict`."""
        return cls(**tree)


def _init_state(init_fn: InitFn, tx: optax.GradientTransformation, key: jax.Array) -> TrainState:
    variables = init_fn(key)
    if "params" not in variables:
        raise ValueError(
            f"init_fn must return a Flax variables dict with a 'params' entry; got keys "
            f"{sorted(variables)}"
        )
    params = variables["params"]
    return TrainState(
        step=jnp.zeros((), jnp.int32),
        params=params,
        batch_stats=variables.get("batch_stats", {}),
        opt_state=tx.init(params),
        skipped_steps=jnp.zeros((), jnp.int32),
        total_skipped=jnp.zeros((), jnp.int32),
    )


def abstract_train_state(
    init_fn: InitFn,
    tx: optax.GradientTransformation,
    *,
    key: jax.Array,
    sharding: jax.sharding.Sharding | None = None,
) -> TrainState:
    """Shapes and dtypes of the state (``jax.eval_shape``: nothing is computed or allocated).

    Args:
        init_fn: ``init_fn(key) -> variables`` (see :data:`InitFn`).
        tx: the optimiser.
        key: typed PRNG key (only its shape matters here).
        sharding: if given, attached to every leaf (the checkpoint restore target).

    Returns:
        A ``TrainState`` of ``jax.ShapeDtypeStruct`` leaves.
    """
    abstract = jax.eval_shape(lambda k: _init_state(init_fn, tx, k), key)
    if sharding is None:
        return abstract
    return jax.tree.map(
        lambda x: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=sharding), abstract
    )


def trace_train_state(
    init_fn: InitFn,
    tx: optax.GradientTransformation,
    *,
    key: jax.Array,
    sharding: jax.sharding.Sharding | None = None,
) -> jax.stages.Traced:
    """The jitted state initialisation, traced once: its ``out_info`` is the abstract state
    (the checkpoint restore target, shardings attached) and :func:`run_init` compiles and
    runs it. One trace serves both (tracing the model costs seconds; a train start that
    restores needs only the shapes).

    Args:
        init_fn: ``init_fn(key) -> variables``.
        tx: the optimiser.
        key: typed PRNG key (only its shape matters for the trace).
        sharding: sharding of every leaf (default: the first device).

    Returns:
        A ``jax.stages.Traced`` of ``key -> TrainState``.
    """
    if sharding is None:
        sharding = jax.sharding.SingleDeviceSharding(jax.devices()[0])
    # One sharding is a prefix of the whole output tree: every leaf is created where it
    # lives (no host round trip).
    init = jax.jit(lambda k: _init_state(init_fn, tx, k), out_shardings=sharding)
    return init.trace(key)


def run_init(traced: jax.stages.Traced, key: jax.Array) -> TrainState:
    """Compiles and runs a :func:`trace_train_state` program for ``key``."""
    # Runs once, so it is compiled without LLVM's optimisations: the initialisers' unrolled
    # threefry rounds made it the slowest program to compile (29 s against 3.5 s for the
    # smoke model on a 2-core CPU) while running in milliseconds either way. The random
    # bits are the same (threefry is integer arithmetic); a normal initialiser's erfinv
    # can differ in the last bit.
    return traced.lower().compile(INIT_COMPILER_OPTIONS)(key)


def create_train_state(
    init_fn: InitFn,
    tx: optax.GradientTransformation,
    *,
    key: jax.Array,
    sharding: jax.sharding.Sharding | None = None,
) -> TrainState:
    """Initialises the state under ``jit``, placing every leaf directly with ``sharding``.

    Args:
        init_fn: ``init_fn(key) -> variables``.
        tx: the optimiser.
        key: typed PRNG key for the parameter initialisation.
        sharding: sharding of every leaf (default: replicated on the first device).

    Returns:
        The initial ``TrainState`` (step 0, counters 0).
    """
    return run_init(trace_train_state(init_fn, tx, key=key, sharding=sharding), key)


# XLA debug options for programs that run once (``create_train_state``).
INIT_COMPILER_OPTIONS = {"xla_backend_optimization_level": 0}
