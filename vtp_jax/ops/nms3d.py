"""3D max-pool non-maximum suppression and fixed-K top-k proposals on a root volume.

References: VoxelPose ``ProposalLayer`` / ``nms_by_max_pool`` (PROTOCOLS.md 1.5): a
3x3x3 max-pool (stride 1, padding 1) keeps the voxels equal to their local maximum,
``top-k`` (k = 10) over the flattened NMS volume gives the proposals, and the world
position is the grid node ``idx / (N - 1) * S + C - S / 2`` (never refined).
"""

import jax
import jax.numpy as jnp

from vtp_jax.geometry.voxels import VoxelGrid


def max_pool_nms(root_volume: jax.Array) -> jax.Array:
    """Zeroes every voxel that is not the maximum of its 3x3x3 neighbourhood.

    Args:
      root_volume: [X, Y, Z] scores.

    Returns:
      [X, Y, Z] ``root_volume * (root_volume == maxpool3(root_volume))``; padding is
      -inf as in ``torch.nn.functional.max_pool3d``.
    """
    pooled = jax.lax.reduce_window(
        root_volume, -jnp.inf, jax.lax.max, window_dimensions=(3, 3, 3),
        window_strides=(1, 1, 1), padding="SAME")  # [X, Y, Z]
    keep = (root_volume == pooled).astype(root_volume.dtype)
    return root_volume * keep


def nms_topk(root_volume: jax.Array, grid: VoxelGrid, *, k: int = 10,
             threshold: float = 0.1) -> tuple[jax.Array, jax.Array, jax.Array, jax.Array]:
    """Fixed-K proposals from a root volume (static shapes, jittable).

    Note: K = number of proposals, X Y Z = voxel axes of ``grid``.

    Args:
      root_volume: [X, Y, Z] root scores on ``grid`` (raw CPN output).
      grid: the capture-space voxel grid (static).
      k: number of proposals K (static).
      threshold: a proposal is valid iff its score is > threshold (test-time rule).

    Returns:
      centers_mm: [K, 3] world positions of the proposal voxels (mm).
      scores: [K] NMS scores, descending.
      valid: [K] bool, ``scores > threshold``.
      index: [K, 3] int32 voxel indices (ix, iy, iz).
    """
    root_volume = jnp.asarray(root_volume)
    if root_volume.ndim != 3 or tuple(root_volume.shape) != tuple(grid.shape):
        raise ValueError(
            f"nms_topk (vtp_jax/ops/nms3d.py): root_volume must be [X, Y, Z] == grid.shape "
            f"{grid.shape}, got shape {root_volume.shape}")
    if not 1 <= k <= grid.num_voxels:
        raise ValueError(
            f"nms_topk (vtp_jax/ops/nms3d.py): k must be in [1, {grid.num_voxels}], got {k}")
    nms = max_pool_nms(root_volume)
    scores, flat = jax.lax.top_k(nms.reshape(-1), k)  # [K], [K]
    index = jnp.stack(jnp.unravel_index(flat, grid.shape), axis=-1).astype(jnp.int32)  # [K, 3]
    # vmap: VoxelGrid.voxel_to_world broadcasts [3] against [..., 3] implicitly, which
    # jax_numpy_rank_promotion='raise' rejects for batched indices.
    centers_mm = jax.vmap(grid.voxel_to_world)(index)  # [K, 3]
    return centers_mm, scores, scores > threshold, index
