"""Training losses of the two stages (pure jax.numpy; masks instead of boolean indexing).

References: VoxelPose/VTP ``PerJointMSELoss`` for the CPN and the weighted L1 pose loss
of the PRN (PROTOCOLS.md 1.5, 1.6).
"""

import jax
import jax.numpy as jnp


def cpn_loss(pred: jax.Array, target: jax.Array) -> jax.Array:
    """CPN root-heatmap loss: MSE of the raw output, mean over all voxels.

    Args:
      pred: [..., X, Y, Z] raw CPN output.
      target: same shape, the 3D Gaussian root target (sigma 200 mm, in [0, 1]).

    Returns:
      scalar loss.
    """
    if pred.shape != target.shape:
        raise ValueError(f"cpn_loss (vtp_jax/losses.py): pred and target must have the same "
                         f"shape, got {pred.shape} and {target.shape}")
    return jnp.mean(jnp.square(pred - target))


def pose_l1_loss(pred: jax.Array, gt: jax.Array, vis: jax.Array, valid: jax.Array) -> jax.Array:
    """Visibility-weighted L1 pose loss averaged over valid proposals.

    Per proposal: ``mean(|p * w - g * w|)`` over the J x 3 elements (invisible joints
    count as zeros in the mean); then the mean over valid proposals, 0 if none.

    Note: P = proposals (padded), J = joints.

    Args:
      pred: [P, J, 3] predicted joints (mm).
      gt: [P, J, 3] matched GT joints (mm).
      vis: [P, J] 3D visibility weights (bool or float).
      valid: [P] bool, proposals that were matched to a GT person.

    Returns:
      scalar loss (mm).
    """
    if pred.shape != gt.shape or pred.ndim != 3 or pred.shape[-1] != 3:
        raise ValueError(f"pose_l1_loss (vtp_jax/losses.py): pred and gt must be [P, J, 3], "
                         f"got {pred.shape} and {gt.shape}")
    if vis.shape != pred.shape[:2] or valid.shape != pred.shape[:1]:
        raise ValueError(f"pose_l1_loss (vtp_jax/losses.py): vis must be [P, J] and valid "
                         f"[P] for pred {pred.shape}, got {vis.shape} and {valid.shape}")
    w = vis.astype(pred.dtype)[..., None]  # [P, J, 1]
    per_proposal = jnp.mean(jnp.abs(pred * w - gt * w), axis=(1, 2))  # [P]
    per_proposal = jnp.where(valid, per_proposal, 0.0)  # masked rows may hold garbage
    return jnp.sum(per_proposal) / jnp.maximum(jnp.sum(valid.astype(pred.dtype)), 1.0)
