"""3D max-pool non-maximum suppression and fixed-K top-k proposals on a root volume.

References: VoxelPose ``ProposalLayer`` / ``nms_by_max_pool`` (PROTOCOLS.md 1.5): a
3x3x3 max-pool (stride 1, padding 1) keeps the voxels equal to their local maximum,
``top-k`` (k = 10) over the flattened NMS volume gives the proposals, and the world
position is the grid node ``idx / (N - 1) * S + C - S / 2`` (never refined).

``refine_peaks`` is a departure from the reference, off unless asked for
(``CuboidProposalNet.refine``): it moves each proposal to the vertex of a parabola fitted
to the log scores at the node and its two neighbours along each axis, which is exact
for a Gaussian peak such as the CPN's training target (sigma 200 mm). On a coarse CPU
grid (Campus 40x40x12: 308 x 308 x 182 mm pitch) the node alone is up to half a pitch
off the root, and the person cube is centred there.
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


REFINE_MODES = ("none", "gaussian")


def refine_peaks(root_volume: jax.Array, index: jax.Array, *,
                 min_score: float = 1e-6) -> jax.Array:
    """Sub-voxel peak positions: [K, 3] continuous voxel indices.

    Per axis, with f-, f0, f+ the scores at the node and its two neighbours, the offset
    is 0.5 (ln f- - ln f+) / (ln f- - 2 ln f0 + ln f+), clipped to [-0.5, 0.5] voxel. An
    axis keeps offset 0 where the node is on the grid border, a score is <= ``min_score``
    (the log is undefined; raw CPN outputs can be negative) or the log-parabola is not
    concave (a flat top).

    Args:
      root_volume: [X, Y, Z] scores.
      index: [K, 3] int voxel indices of the peaks (``nms_topk``'s ``index``).
      min_score: scores at or below this are not used.

    Returns:
      [K, 3] float32 ``index + offset``; ``VoxelGrid.voxel_to_world`` maps it to mm.
    """
    volume = jnp.asarray(root_volume, jnp.float32)
    index = jnp.asarray(index, jnp.int32)
    shape = jnp.asarray(volume.shape, jnp.int32)
    unit = jnp.eye(3, dtype=jnp.int32)

    def one(idx):  # [3] -> [3]
        f0 = volume[tuple(idx)]
        offsets = []
        for axis in range(3):
            fm = volume[tuple(jnp.clip(idx - unit[axis], 0, shape - 1))]
            fp = volume[tuple(jnp.clip(idx + unit[axis], 0, shape - 1))]
            inside = (idx[axis] >= 1) & (idx[axis] <= shape[axis] - 2)
            positive = (fm > min_score) & (f0 > min_score) & (fp > min_score)
            lm, l0, lp = (jnp.log(jnp.maximum(f, min_score)) for f in (fm, f0, fp))
            curvature = lm - 2.0 * l0 + lp
            ok = inside & positive & (curvature < 0)
            offset = 0.5 * (lm - lp) / jnp.where(ok, curvature, -1.0)
            offsets.append(jnp.where(ok, jnp.clip(offset, -0.5, 0.5), 0.0))
        return idx.astype(jnp.float32) + jnp.stack(offsets)

    return jax.vmap(one)(index)


def nms_topk(root_volume: jax.Array, grid: VoxelGrid, *, k: int = 10,
             threshold: float = 0.1, refine: str = "none") -> tuple[jax.Array, jax.Array, jax.Array, jax.Array]:
    """Fixed-K proposals from a root volume (static shapes, jittable).

    Note: K = number of proposals, X Y Z = voxel axes of ``grid``.

    Args:
      root_volume: [X, Y, Z] root scores on ``grid`` (raw CPN output).
      grid: the capture-space voxel grid (static).
      k: number of proposals K (static).
      threshold: a proposal is valid iff its score is > threshold (test-time rule).
      refine: "none" (the reference: centres are grid nodes) or "gaussian"
        (``refine_peaks``).

    Returns:
      centers_mm: [K, 3] world positions of the proposal voxels (mm), refined or not.
      scores: [K] NMS scores, descending.
      valid: [K] bool, ``scores > threshold``.
      index: [K, 3] int32 voxel indices (ix, iy, iz).
    """
    root_volume = jnp.asarray(root_volume)
    if root_volume.ndim != 3 or tuple(root_volume.shape) != tuple(grid.shape):
        raise ValueError(
            f"nms_topk (vtp_jax/ops/nms3d.py): root_volume must be [X, Y, Z] == grid.shape "
            f"{grid.shape}, got shape {root_volume.shape}")
    if refine not in REFINE_MODES:
        raise ValueError(f"nms_topk (vtp_jax/ops/nms3d.py): refine must be one of "
                         f"{REFINE_MODES}, got {refine!r}")
    if not 1 <= k <= grid.num_voxels:
        raise ValueError(
            f"nms_topk (vtp_jax/ops/nms3d.py): k must be in [1, {grid.num_voxels}], got {k}")
    nms = max_pool_nms(root_volume)
    scores, flat = jax.lax.top_k(nms.reshape(-1), k)  # [K], [K]
    index = jnp.stack(jnp.unravel_index(flat, grid.shape), axis=-1).astype(jnp.int32)  # [K, 3]
    # vmap: VoxelGrid.voxel_to_world broadcasts [3] against [..., 3] implicitly, which
    # jax_numpy_rank_promotion='raise' rejects for batched indices.
    position = index if refine == "none" else refine_peaks(root_volume, index)  # [K, 3]
    centers_mm = jax.vmap(grid.voxel_to_world)(position)  # [K, 3]
    return centers_mm, scores, scores > threshold, index
