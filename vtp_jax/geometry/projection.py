"""The project layer: sample 2D heatmaps of every view at the projections of voxel centres.

Note: V = views, J = joints, H W = heatmap rows/columns, X Y Z = voxel axes (x slowest,
z fastest), N = X * Y * Z voxels.

This is VoxelPose's ``ProjectLayer`` (PROTOCOLS.md 1.4), written for one view and
vmapped over views:
  1. project every voxel centre into the original image (``project_points``);
  2. mask = inside the ORIGINAL image (0 <= u < W, 0 <= v < H) and in front of the camera;
  3. clamp u, v to [-1, max(W, H)], apply the letterbox transform to heatmap pixels;
  4. normalise to grid_sample's [-1, 1], clamp to [-1.1, 1.1] (as the reference does);
  5. bilinear sampling with zero padding; ``align_corners=True`` (VoxelPose) samples at
     heatmap pixel u_hm, ``align_corners=False`` (VTP as released: the argument was
     dropped, torch >= 1.3 default) samples at u_hm * W / (W - 1) - 0.5;
  6. average over the views that see the voxel: sum / (count + 1e-6), NaN -> 0, clamp [0, 1].
     Masked samples are dropped with a select, so only a NaN in a view that sees the
     voxel zeroes it (the reference multiplies by the mask, so NaN * 0 also poisons).

Sampling uses a (H * W + 1, J) row layout per view and a 4-corner gather (the extra
row is all zeros and receives out-of-image corners): with gradients this was about
1.7x faster on CPU than ``jax.scipy.ndimage.map_coordinates`` on [J, H, W].
"""

import functools

import jax
import jax.numpy as jnp

from vtp_jax.geometry.cameras import Camera, project_points
from vtp_jax.geometry.transforms import image_to_heatmap
from vtp_jax.geometry.voxels import VoxelGrid


# Normalised grid_sample coordinates are clamped to this range by the reference.
GRID_CLAMP = 1.1
# Added to the per-voxel view count before dividing (reference constant).
COUNT_EPS = 1e-6


def _flatten_heatmap(heatmap: jax.Array) -> jax.Array:
    """[J, H, W] -> [H * W + 1, J]; the last row is zero (target of out-of-image corners)."""
    j, h, w = heatmap.shape
    flat = heatmap.reshape(j, h * w).T  # [H*W, J]
    return jnp.concatenate([flat, jnp.zeros((1, j), flat.dtype)], axis=0)  # [H*W+1, J]


def _gather_bilinear(flat: jax.Array, u: jax.Array, v: jax.Array, width: int,
                     height: int) -> jax.Array:
    """Bilinear samples [N, J] of a flattened heatmap [H*W+1, J] at pixels (u, v) [N]."""
    u0, v0 = jnp.floor(u), jnp.floor(v)
    du, dv = u - u0, v - v0
    iu0, iv0 = u0.astype(jnp.int32), v0.astype(jnp.int32)
    pad_row = height * width
    out = None
    for ou, ov, weight in ((0, 0, (1 - du) * (1 - dv)), (1, 0, du * (1 - dv)),
                           (0, 1, (1 - du) * dv), (1, 1, du * dv)):
        iu, iv = iu0 + ou, iv0 + ov
        inside = (iu >= 0) & (iu < width) & (iv >= 0) & (iv < height)
        index = jnp.where(inside, iv * width + iu, pad_row)  # [N]
        term = flat.at[index].get(mode="promise_in_bounds")  # [N, J]
        term = term * weight.astype(flat.dtype)[:, None]
        out = term if out is None else out + term
    return out


def sample_heatmap_bilinear(heatmap: jax.Array, uv_hm: jax.Array) -> jax.Array:
    """Bilinear sampling of a heatmap at heatmap pixels, zero outside.

    Pixel (u, v) = (column, row); integer coordinates hit pixel centres exactly
    (grid_sample with ``align_corners=True``, ``padding_mode='zeros'``).

    Args:
      heatmap: [J, H, W] heatmap.
      uv_hm: [N, 2] (u_hm, v_hm) heatmap pixels.

    Returns:
      [N, J] samples.
    """
    if heatmap.ndim != 3:
        raise ValueError(f"sample_heatmap_bilinear: heatmap must be [J, H, W], got {heatmap.shape}")
    if uv_hm.ndim != 2 or uv_hm.shape[-1] != 2:
        raise ValueError(f"sample_heatmap_bilinear: uv_hm must be [N, 2], got {uv_hm.shape}")
    _, h, w = heatmap.shape
    return _gather_bilinear(_flatten_heatmap(heatmap), uv_hm[:, 0], uv_hm[:, 1], w, h)


def _sample_view(flat: jax.Array, camera: Camera, points_mm: jax.Array, *,
                 input_wh: tuple[int, int], heatmap_wh: tuple[int, int],
                 align_corners: bool) -> tuple[jax.Array, jax.Array]:
    """One view: samples [N, J] at the voxel projections and the visibility mask [N]."""
    uv, in_front = project_points(camera, points_mm)  # [N, 2], [N]
    img_w, img_h = camera.image_wh[0], camera.image_wh[1]
    u, v = uv[:, 0], uv[:, 1]
    mask = (u >= 0) & (v >= 0) & (u < img_w) & (v < img_h) & in_front
    # Clamping first keeps far-off (or behind-camera) projections finite and small.
    uv = jnp.clip(uv, -1.0, jnp.maximum(img_w, img_h))
    uv_hm = image_to_heatmap(uv, camera.image_wh, input_wh, heatmap_wh)  # [N, 2]
    hm_w, hm_h = heatmap_wh
    gu = jnp.clip(uv_hm[:, 0] / (hm_w - 1) * 2 - 1, -GRID_CLAMP, GRID_CLAMP)
    gv = jnp.clip(uv_hm[:, 1] / (hm_h - 1) * 2 - 1, -GRID_CLAMP, GRID_CLAMP)
    if align_corners:
        su, sv = (gu + 1) / 2 * (hm_w - 1), (gv + 1) / 2 * (hm_h - 1)
    else:
        su, sv = ((gu + 1) * hm_w - 1) / 2, ((gv + 1) * hm_h - 1) / 2
    return _gather_bilinear(flat, su, sv, hm_w, hm_h), mask


@jax.custom_jvp
def _fusion_barrier(x: jax.Array) -> jax.Array:
    """``x`` [N, J] unchanged, computed apart from its consumers.

    Fused into a consumer that reads the cube in another layout (the CPN's FFT front
    conv pads it channels-first), XLA recomputes the projections and 4-corner gathers
    once per joint, with strided reads: in VTPNet's Shelf frame (80x80x20, 5 views) that
    one fusion took 156 of the frame's 890 ms on a 2-core CPU. ``optimization_barrier``
    does not stop it (XLA's CPU pipeline expands it before fusion); a dot is never fused
    into a loop, so a product with the identity materialises ``x``: 2 N J^2 FLOPs, and
    exact for finite ``x`` at HIGHEST precision (no TF32 rounding on GPUs).
    """
    eye = jnp.eye(x.shape[-1], dtype=x.dtype)
    return jnp.matmul(x, eye, precision=jax.lax.Precision.HIGHEST)


@_fusion_barrier.defjvp
def _fusion_barrier_jvp(primals, tangents):
    # The identity on tangents: no product with the identity in the backward pass.
    return _fusion_barrier(*primals), tangents[0]


def aggregate_views(heatmaps: jax.Array, cameras: Camera, grid: VoxelGrid, *,
                    input_wh: tuple[int, int], center_mm: jax.Array | None = None,
                    view_valid: jax.Array | None = None, align_corners: bool = True,
                    stop_gradient: bool = False, channels_last: bool = False) -> jax.Array:
    """Projects multi-view 2D heatmaps into a voxel volume (VoxelPose ProjectLayer).

    Note: V = views, J = joints, H W = heatmap size, X Y Z = ``grid.shape``.

    Args:
      heatmaps: [V, J, H, W] heatmaps of the network input (W_in, H_in) resized images.
      cameras: V-stacked ``Camera`` (``stack_cameras``); ``image_wh`` is the original size.
      grid: static voxel grid (mm).
      input_wh: (W_in, H_in) network input size px, static.
      center_mm: optional [3] grid centre (mm) overriding ``grid.center_mm``; may be
        traced (per-proposal cubes under vmap).
      view_valid: optional [V] bool; False views (padding) contribute nothing.
      align_corners: True samples at heatmap pixel u_hm (VoxelPose); False at
        u_hm * W / (W - 1) - 0.5 (what the released VTP effectively does).
      stop_gradient: block gradients into ``heatmaps`` (VTP's ``.detach()``).
      channels_last: return [X, Y, Z, J], the layout the 3D networks take. Much faster
        on CPU than transposing the [J, X, Y, Z] cube: fused into a transposed write,
        XLA redoes the 4-corner gathers once per joint, with strided reads (80x80x20
        grid, 5 Shelf views: 242 against 60 ms on a 2-core CPU).

    Returns:
      [J, X, Y, Z] (or [X, Y, Z, J]) cube in [0, 1]: per voxel the mean over the views
      in which it projects inside the original image; 0 where no view sees it or the
      sum is NaN.

    References: VoxelPose ``ProjectLayer`` / VTP; PROTOCOLS.md 1.4, 8 items 2-3.
    """
    if heatmaps.ndim != 4:
        raise ValueError(f"aggregate_views: heatmaps must be [V, J, H, W], got {heatmaps.shape}")
    num_views, num_joints, hm_h, hm_w = heatmaps.shape
    if cameras.R.shape != (num_views, 3, 3) or cameras.image_wh.shape != (num_views, 2):
        raise ValueError(
            f"aggregate_views: cameras must be stacked over the V={num_views} views of heatmaps "
            f"(R [V, 3, 3], image_wh [V, 2]), got R {cameras.R.shape}, "
            f"image_wh {cameras.image_wh.shape}")
    if len(input_wh) != 2:
        raise ValueError(f"aggregate_views: input_wh must be (W_in, H_in), got {input_wh}")
    if center_mm is not None and jnp.shape(center_mm) != (3,):
        raise ValueError(f"aggregate_views: center_mm must be [3] mm, got {jnp.shape(center_mm)}")
    if view_valid is not None and jnp.shape(view_valid) != (num_views,):
        raise ValueError(
            f"aggregate_views: view_valid must be [V={num_views}] bool, "
            f"got {jnp.shape(view_valid)}")
    if stop_gradient:
        heatmaps = jax.lax.stop_gradient(heatmaps)

    points = grid.coordinates_mm(center_mm).reshape(-1, 3)  # [N, 3]
    flat = jax.vmap(_flatten_heatmap)(heatmaps)  # [V, H*W+1, J]
    sample_fn = functools.partial(
        _sample_view, points_mm=points, input_wh=tuple(input_wh), heatmap_wh=(hm_w, hm_h),
        align_corners=align_corners)
    samples, mask = jax.vmap(sample_fn)(flat, cameras)  # [V, N, J], [V, N]
    if view_valid is not None:
        mask = mask & jnp.asarray(view_valid, bool)[:, None]
    # Select rather than multiply: a view that does not see a voxel contributes nothing,
    # not even a NaN (the reference multiplies, so a NaN sampled at a masked, e.g.
    # mirrored behind-camera, position would also zero the voxel there).
    # The sums over views are written out: XLA's CPU backend hands jnp.sum over the
    # leading view axis to a YNN reduction that took 225 of the 300 ms of an 80x80x20
    # Shelf frame (5 views), against a few ms for the fused adds.
    picked = jnp.where(mask[:, :, None], samples, 0.0)  # [V, N, J]
    total = functools.reduce(jnp.add, [picked[i] for i in range(num_views)])  # [N, J]
    count = functools.reduce(jnp.add, [mask[i].astype(samples.dtype)
                                       for i in range(num_views)])  # [N]
    cube = total / (count[:, None] + COUNT_EPS)  # [N, J]
    cube = jnp.clip(jnp.where(jnp.isnan(cube), 0.0, cube), 0.0, 1.0)
    cube = _fusion_barrier(cube)  # [N, J]
    if channels_last:
        return cube.reshape(*grid.shape, num_joints)  # [X, Y, Z, J]
    return cube.T.reshape(num_joints, *grid.shape)  # [J, X, Y, Z]
