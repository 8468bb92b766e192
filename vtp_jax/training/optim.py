"""Optimiser factory (Adam 1e-4 by default) and the CPN loss schedule of the reference code.

Reference (PROTOCOLS §1.8): Adam, lr 1e-4, constant, no weight decay, no clipping. VTP
back-propagates the CPN loss (loss_3d) only on every 4th iteration and takes one Adam step per
iteration over all parameters.

Choice made here:

* ``cpn_schedule="summed"`` (default, cleaner): one loss ``loss_2d + loss_cord + loss_3d``
  every step, one Adam step.
* ``cpn_schedule="every_n"`` (faithful to VTP): the loss side multiplies the CPN term by
  :func:`cpn_loss_weight` (1 on every n-th step, 0 otherwise) and the optimiser is unchanged.
  On the zero-weight steps the CPN gradients are exactly zero, yet Adam still moves the CPN
  parameters through its first/second moments, exactly as torch 1.4 does (its grads are zeroed,
  not None, so ``optimizer.step()`` updates them). No ``multi_transform`` is needed for that,
  since Adam's moments are per parameter anyway. ``cpn_param_prefix`` is then only used to
  check, at ``tx.init``, that the parameter tree really has a CPN sub-tree for the mask to act
  on (a config that masks nothing is an error, not a silent no-op).
"""

from collections.abc import Sequence

import jax
import jax.numpy as jnp
import optax


SCHEDULES = ("constant", "cosine", "warmup_cosine", "step")
CPN_SCHEDULES = ("summed", "every_n")


def cpn_loss_weight(step: jax.Array | int, schedule: str = "summed", n: int = 4) -> jax.Array:
    """Weight of the CPN loss term at ``step`` (pure; works on traced steps).

    Args:
        step: [] int, the 0-based train step (``state.step``).
        schedule: "summed" (always 1) or "every_n" (1 on every n-th iteration, 0 otherwise).
        n: period of "every_n" (4 in VTP).

    Returns:
        [] float32, 1.0 or 0.0. With "every_n" the weight is 1 when ``(step + 1) % n == 0``,
        as in the reference's ``(i + 1) % 4 == 0``: steps n-1, 2n-1, ...
    """
    if schedule == "summed":
        return jnp.ones((), jnp.float32)
    if schedule == "every_n":
        if n < 1:
            raise ValueError(f"cpn_loss_weight: n must be >= 1, got {n}")
        return jnp.where((jnp.asarray(step) + 1) % n == 0, 1.0, 0.0).astype(jnp.float32)
    raise ValueError(f"cpn_loss_weight: schedule must be one of {CPN_SCHEDULES}, got {schedule!r}")


def make_schedule(
    learning_rate: float,
    schedule: str,
    *,
    total_steps: int | None,
    warmup_steps: int,
    step_boundaries: Sequence[int],
    step_factor: float,
) -> optax.Schedule:
    """The learning-rate schedule ``step -> lr`` (see :func:`make_optimizer`)."""
    if schedule not in SCHEDULES:
        raise ValueError(f"make_optimizer: schedule must be one of {SCHEDULES}, got {schedule!r}")
    if schedule == "constant":
        return optax.constant_schedule(learning_rate)
    if schedule == "step":
        if not step_boundaries:
            raise ValueError("make_optimizer: schedule='step' needs step_boundaries (train steps)")
        return optax.piecewise_constant_schedule(
            learning_rate, {int(b): step_factor for b in step_boundaries}
        )
    if total_steps is None or total_steps <= warmup_steps:
        raise ValueError(
            f"make_optimizer: schedule={schedule!r} needs total_steps > warmup_steps, got "
            f"total_steps={total_steps}, warmup_steps={warmup_steps}"
        )
    if schedule == "cosine":
        return optax.cosine_decay_schedule(learning_rate, decay_steps=total_steps)
    return optax.warmup_cosine_decay_schedule(
        init_value=0.0,
        peak_value=learning_rate,
        warmup_steps=warmup_steps,
        decay_steps=total_steps,
    )


def _check_cpn_params(params, prefix: str) -> None:
    names = list(params) if isinstance(params, dict) or hasattr(params, "keys") else []
    if not any(str(name).startswith(prefix) for name in names):
        raise ValueError(
            f"make_optimizer: cpn_schedule='every_n' but no top-level parameter collection "
            f"starts with cpn_param_prefix={prefix!r}; top-level names are {names}"
        )


def make_optimizer(
    learning_rate: float = 1e-4,
    schedule: str = "constant",
    *,
    total_steps: int | None = None,
    warmup_steps: int = 0,
    step_boundaries: Sequence[int] = (),
    step_factor: float = 0.1,
    clip_norm: float | None = None,
    weight_decay: float = 0.0,
    cpn_schedule: str = "summed",
    cpn_every_n: int = 4,
    cpn_param_prefix: str = "cpn",
) -> optax.GradientTransformation:
    """Adam (AdamW when ``weight_decay > 0``) with an optional schedule and clipping.

    The defaults are the reference settings (Adam, constant lr 1e-4, no decay, no clipping).
    See the module docstring for the meaning of ``cpn_schedule`` (the masking itself happens
    in the loss, through :func:`cpn_loss_weight`).

    Args:
        learning_rate: peak learning rate.
        schedule: "constant", "cosine" (decay to 0 over ``total_steps``), "warmup_cosine"
            (linear warm-up from 0 over ``warmup_steps``, then cosine), or "step" (multiply by
            ``step_factor`` at each of ``step_boundaries``; mmpose uses epochs [8, 9], 0.1).
        total_steps: train steps, needed by the cosine schedules.
        warmup_steps: warm-up length in steps ("warmup_cosine").
        step_boundaries: steps at which the "step" schedule decays.
        step_factor: decay factor of the "step" schedule.
        clip_norm: if set, clip gradients to this global norm before Adam.
        weight_decay: decoupled weight decay (AdamW) on kernels (ndim > 1) only.
        cpn_schedule: "summed" or "every_n" (see the module docstring).
        cpn_every_n: period of "every_n" (4 in VTP), for the loss side.
        cpn_param_prefix: name prefix of the CPN parameter sub-tree ("every_n" only).

    Returns:
        An ``optax.GradientTransformation``.
    """
    if cpn_schedule not in CPN_SCHEDULES:
        raise ValueError(
            f"make_optimizer: cpn_schedule must be one of {CPN_SCHEDULES}, got {cpn_schedule!r}"
        )
    if cpn_every_n < 1:
        raise ValueError(f"make_optimizer: cpn_every_n must be >= 1, got {cpn_every_n}")
    if clip_norm is not None and clip_norm <= 0:
        raise ValueError(f"make_optimizer: clip_norm must be > 0 or None, got {clip_norm}")
    lr = make_schedule(
        learning_rate,
        schedule,
        total_steps=total_steps,
        warmup_steps=warmup_steps,
        step_boundaries=step_boundaries,
        step_factor=step_factor,
    )
    if weight_decay > 0:
        kernels_only = lambda params: jax.tree.map(lambda x: x.ndim > 1, params)  # noqa: E731
        adam = optax.adamw(lr, weight_decay=weight_decay, mask=kernels_only)
    else:
        adam = optax.adam(lr)
    tx = adam if clip_norm is None else optax.chain(optax.clip_by_global_norm(clip_norm), adam)
    if cpn_schedule == "summed":
        return tx

    def init_fn(params):
        _check_cpn_params(params, cpn_param_prefix)
        return tx.init(params)

    return optax.GradientTransformation(init_fn, tx.update)
