"""Finite-loss guard: skip updates with a non-finite loss or gradient, stop after M in a row.

The device part (:func:`all_finite`, :func:`guard_state`) is pure and runs inside the jitted
train step. It is written with ``optax.tree_utils.tree_where`` rather than
``optax.apply_if_finite`` because that wrapper only looks at the gradients (not the loss),
does not protect the BatchNorm statistics (a NaN batch would poison ``batch_stats`` through the
forward pass) and gives up after ``max_consecutive_errors``, applying the bad update anyway.
The host part (:func:`check_skips`) raises :class:`NonFiniteLossError`, naming the steps and
the sample indices of the batches that caused it.
"""

import jax
import jax.numpy as jnp
import optax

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


def guard_state(old: TrainState, new: TrainState, finite: jax.Array) -> TrainState:
    """Keeps ``new`` if ``finite`` else ``old``'s params, batch_stats and opt_state.

    ``step`` is always taken from ``new`` so the loop moves on to the next batch (and the next
    PRNG key); the skip counters are updated.

    Args:
        old: the state before the step.
        new: the candidate state after the update.
        finite: [] bool from :func:`all_finite`.

    Returns:
        The guarded state: ``skipped_steps`` reset to 0 on a finite step, else incremented;
        ``total_skipped`` incremented on a skipped step.
    """
    params, batch_stats, opt_state = optax.tree_utils.tree_where(
        finite,
        (new.params, new.batch_stats, new.opt_state),
        (old.params, old.batch_stats, old.opt_state),
    )
    bad = jnp.logical_not(finite).astype(jnp.int32)
    return new.replace(
        params=params,
        batch_stats=batch_stats,
        opt_state=opt_state,
        skipped_steps=jnp.where(finite, 0, old.skipped_steps + 1).astype(jnp.int32),
        total_skipped=(old.total_skipped + bad).astype(jnp.int32),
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
