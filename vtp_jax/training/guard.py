"""Finite-loss guard: skip updates with a non-finite loss or gradient, stop after M in a row.

The device part (:func:`all_finite`, :func:`guarded_update`) is pure and runs inside the jitted
train step. It is written with ``lax.cond`` rather than
``optax.apply_if_finite`` because that wrapper only looks at the gradients (not the loss),
does not protect the BatchNorm statistics (a NaN batch would poison ``batch_stats`` through the
forward pass) and gives up after ``max_consecutive_errors``, applying the bad update anyway.
The host part (:func:`check_skips`) raises :class:`NonFiniteLossError`, naming the steps and
the sample indices of the batches that caused it.
"""

import jax
import jax.numpy as jnp

from vtp_jax.training.state import TrainState


class NonFiniteLossError(FloatingPointError):
    """Raised by the host loop after ``max_consecutive_skips`` non-finite steps in a row.

    Attributes:
        step: the last (0-based) step that was non-finite.
        first_step: the first step of the run of non-finite steps.
        batch_indices: ``range`` of the sample indices (``step * batch_size + i``) of the first
            bad batch.
    """

    def __init__(self, message: str, *, step: int, first_step: int, batch_indices: range):
        super().__init__(message)
        self.step = step
        self.first_step = first_step
        self.batch_indices = batch_indices


def all_finite(loss: jax.Array, grads) -> jax.Array:
    """True iff ``loss`` and every gradient leaf are finite.

    Args:
        loss: [] scalar loss.
        grads: gradient pytree.

    Returns:
        [] bool.
    """
    leaves = [jnp.all(jnp.isfinite(x)) for x in jax.tree.leaves(grads)]
    return jnp.all(jnp.stack([jnp.all(jnp.isfinite(loss)), *leaves]))


def guarded_update(state: TrainState, finite: jax.Array, update_fn) -> TrainState:
    """Applies ``update_fn`` if ``finite``, else keeps ``state``'s params, batch_stats and
    opt_state; always advances ``step`` and updates the skip counters.

    The update runs inside ``lax.cond`` rather than being computed and then selected leaf
    by leaf (``tree_where``): with a select, XLA fuses the all-leaves finiteness test into
    every parameter's update kernel (one copy per leaf: ~100 leaves x ~100 inputs), which
    doubled the train step's compile time; the cond computes the flag once, and a skipped
    step does not compute the update at all.

    Args:
        state: the state before the step.
        finite: [] bool from :func:`all_finite`.
        update_fn: ``() -> (params, batch_stats, opt_state)``, the candidate update.

    Returns:
        The guarded state with ``step + 1``: ``skipped_steps`` reset to 0 on a finite step,
        else incremented; ``total_skipped`` incremented on a skipped step.
    """
    params, batch_stats, opt_state = jax.lax.cond(
        finite, update_fn, lambda: (state.params, state.batch_stats, state.opt_state))
    bad = jnp.logical_not(finite).astype(jnp.int32)
    return state.replace(
        step=state.step + 1,
        params=params,
        batch_stats=batch_stats,
        opt_state=opt_state,
        skipped_steps=jnp.where(finite, 0, state.skipped_steps + 1).astype(jnp.int32),
        total_skipped=(state.total_skipped + bad).astype(jnp.int32),
    )


def check_skips(step: int, skipped_steps: int, *, max_consecutive: int, batch_size: int) -> None:
    """Host-side stop rule, called with the counters after ``step``.

    Args:
        step: the 0-based step just taken.
        skipped_steps: consecutive skipped steps after it (``state.skipped_steps``).
        max_consecutive: the limit M (>= 1).
        batch_size: global batch size, to name the sample indices.

    Raises:
        NonFiniteLossError: if ``skipped_steps >= max_consecutive``.
    """
    if skipped_steps < max_consecutive:
        return
    first = step - skipped_steps + 1
    samples = range(first * batch_size, (first + 1) * batch_size)
    raise NonFiniteLossError(
        f"non-finite loss or gradients for {skipped_steps} consecutive steps "
        f"(max_consecutive_skips={max_consecutive}): steps {first}..{step}, first bad batch is "
        f"step {first} = samples {samples.start}..{samples.stop - 1} of the batch stream "
        f"(batch_size={batch_size}); parameters were not updated on those steps",
        step=step,
        first_step=first,
        batch_indices=samples,
    )
