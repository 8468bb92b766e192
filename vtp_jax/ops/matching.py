"""Training-time assignment of proposals to ground-truth roots.

References: VoxelPose ``ProposalLayer.filter_proposal`` (PROTOCOLS.md 1.5): every
proposal is matched to its nearest GT root and is valid iff that distance is <= 500 mm.
The assignment is not exclusive: several proposals may match the same GT person and
all of them train the pose head.
"""

import jax
import jax.numpy as jnp


def match_proposals(centers_mm: jax.Array, gt_roots_mm: jax.Array, gt_valid: jax.Array, *,
                    max_dist_mm: float = 500.0) -> tuple[jax.Array, jax.Array]:
    """Nearest-GT matching of proposals (static shapes, jittable).

    Note: K = proposals, P = padded GT persons.

    Args:
      centers_mm: [K, 3] proposal centres (mm).
      gt_roots_mm: [P, 3] GT root positions (mm); padded rows are ignored.
      gt_valid: [P] bool, which GT rows are real persons.
      max_dist_mm: a proposal is valid iff its nearest valid GT root is within this
        Euclidean distance (inclusive).

    Returns:
      gt_index: [K] int32 index of the matched GT person, -1 where not valid.
      valid: [K] bool.
    """
    centers_mm, gt_roots_mm = jnp.asarray(centers_mm), jnp.asarray(gt_roots_mm)
    gt_valid = jnp.asarray(gt_valid)
    if centers_mm.ndim != 2 or centers_mm.shape[-1] != 3:
        raise ValueError(f"match_proposals (vtp_jax/ops/matching.py): centers_mm must be "
                         f"[K, 3], got {centers_mm.shape}")
    bad_gt = gt_roots_mm.ndim != 2 or gt_roots_mm.shape[-1] != 3
    if bad_gt or gt_valid.shape != gt_roots_mm.shape[:1] or gt_roots_mm.shape[0] == 0:
        raise ValueError(f"match_proposals (vtp_jax/ops/matching.py): gt_roots_mm must be "
                         f"[P >= 1, 3] and gt_valid [P], got {gt_roots_mm.shape} and {gt_valid.shape}")
    diff = centers_mm[:, None, :] - gt_roots_mm[None, :, :]  # [K, P, 3]
    dist = jnp.sqrt(jnp.sum(diff * diff, axis=-1))  # [K, P]
    dist = jnp.where(gt_valid[None, :], dist, jnp.inf)  # [K, P]
    nearest = jnp.argmin(dist, axis=-1).astype(jnp.int32)  # [K]
    valid = jnp.min(dist, axis=-1) <= max_dist_mm  # [K]
    return jnp.where(valid, nearest, -1), valid
