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


def create_train_state(
    init_fn: InitFn,
    tx: optax.GradientTransformation,
    *,
    key: jax.Array,
    sharding: jax.sharding.Sharding | None = None,
) -> TrainState:
    """Initialises the state under ``jit``, placing every leaf directly with ``sharding``.

    The shapes come from ``jax.eval_shape`` first so the output shardings can be given to
    ``jit`` (the parameters are created where they live; no host round trip).

    Args:
        init_fn: ``init_fn(key) -> variables``.
        tx: the optimiser.
        key: typed PRNG key for the parameter initialisation.
        sharding: sharding of every leaf (default: replicated on the first device).

    Returns:
        The initial ``TrainState`` (step 0, counters 0).
    """
    abstract = jax.eval_shape(lambda k: _init_state(init_fn, tx, k), key)
    if sharding is None:
        sharding = jax.sharding.SingleDeviceSharding(jax.devices()[0])
    out_shardings = jax.tree.map(lambda _: sharding, abstract)
    init = jax.jit(lambda k: _init_state(init_fn, tx, k), out_shardings=out_shardings)
    # Runs once, so it is compiled without LLVM's optimisations: the initialisers' unrolled
    # threefry rounds made it the slowest program to compile (29 s against 3.5 s for the
    # smoke model on a 2-core CPU) while running in milliseconds either way. The random
    # bits are the same (threefry is integer arithmetic); a normal initialiser's erfinv
    # can differ in the last bit.
    return init.lower(key).compile(INIT_COMPILER_OPTIONS)(key)


# XLA debug options for programs that run once (``create_train_state``).
INIT_COMPILER_OPTIONS = {"xla_backend_optimization_level": 0}
