"""Capture spaces for any camera rig: estimate the box the cameras see, and voxel grids for it.

Note: V = views/cameras, N = sampled floor points, X Y Z = voxel axes.

VoxelPose needs a capture box (``SPACE_CENTER``, ``SPACE_SIZE``, PROTOCOLS.md 1.5) and
users of their own rigs keep asking how to choose it (PROTOCOLS.md 7, item 3). Here:

* ``estimate_capture_space``: the floor region where a standing person is seen whole by
  at least ``min_views`` cameras, from a usable distance and from directions far enough
  apart to triangulate, as a box from the floor to ``height_mm``.
* ``grid_for_space``: a ``VoxelGrid`` over that box with a pitch close to ``voxel_mm`` and
  every axis divisible by 4 (the V2V network pools twice).
* ``adapt_grid``: a grid for a new space at the voxel size a network was trained with.

World frame: z up, mm; cameras: ``R`` world->camera, ``T`` centre (see cameras.py).
Pure numpy / jax.numpy, no file I/O.
"""

import math
from collections.abc import Mapping

import jax
import jax.numpy as jnp
import numpy as np

from vtp_jax.geometry.cameras import Camera, project_points, stack_cameras
from vtp_jax.geometry.voxels import VoxelGrid


# A standing person, from feet to head top (mm): the whole of it must be in view.
PERSON_HEIGHT_MM = 1800.0
# Heights (between the floor and the person's height) at which each floor point is tested.
NUM_TEST_HEIGHTS = 3
# Farther than where a person spans this fraction of the image height, 2D detectors fail.
MIN_PERSON_FRACTION = 0.2
# Two rays closer in angle than this triangulate badly (depth error ~ 1 / sin(angle)).
MIN_ANGLE_DEG = 25.0
# Default number of floor samples along the longer side of the search area.
SAMPLES_PER_AXIS = 256
# The reference grids hold 80 x 80 x 20 = 128 k voxels; well above this memory explodes.
MAX_VOXELS = 1 << 20


class SpaceError(ValueError):
    """No usable capture space, or bad space / grid parameters."""


def as_stacked_cameras(cameras) -> tuple[Camera, list[str]]:
    """A ``{name: Camera}`` dict or a V-stacked ``Camera`` -> (V-stacked Camera, names).

    Names of a stacked ``Camera`` are "0" .. "V-1". Fields become float64 numpy.
    """
    if isinstance(cameras, Mapping):
        if not cameras:
            raise SpaceError("cameras: expected at least one camera, got an empty dict")
        names = [str(n) for n in cameras]
        stacked = stack_cameras(list(cameras.values()))
    elif isinstance(cameras, Camera):
        stacked = cameras
        if np.ndim(stacked.R) == 2:  # one camera: add the V axis.
            stacked = jax.tree.map(lambda x: np.asarray(x)[None], stacked)
        names = [str(i) for i in range(np.shape(stacked.R)[0])]
    else:
        raise SpaceError(f"cameras: expected a dict of Camera or a V-stacked Camera, got "
                         f"{type(cameras).__name__}")
    stacked = jax.tree.map(lambda x: np.asarray(x, np.float64), stacked)
    if stacked.R.ndim != 3 or stacked.R.shape[1:] != (3, 3) or stacked.T.shape[1:] != (3,):
        raise SpaceError(f"cameras: expected R [V, 3, 3] and T [V, 3], got {stacked.R.shape} "
                         f"and {stacked.T.shape}")
    return stacked, names


@jax.jit
def _visible_flat(cams: Camera, flat: jax.Array) -> jax.Array:
    """[V, N] visibility of points [N, 3] (see ``visible``)."""
    uv, in_front = jax.vmap(project_points, in_axes=(0, None))(cams, flat)  # [V, N, 2]
    wh = cams.image_wh[:, None, :]  # [V, 1, 2]
    inside = jnp.all((uv >= 0) & (uv < wh), axis=-1)
    xc = jnp.einsum("vij,vnj->vni", cams.R, flat[None] - cams.T[:, None, :])  # [V, N, 3]
    depth = jnp.where(in_front, xc[..., 2], 1.0)
    pinhole = xc[..., :2] / depth[..., None] * cams.f[:, None, :] + cams.c[:, None, :]
    near_frame = jnp.all((pinhole >= -0.5 * wh) & (pinhole < 1.5 * wh), axis=-1)
    return in_front & inside & near_frame


def visible(cameras: Camera, points_mm) -> np.ndarray:
    """[V, ...] bool: the point projects in front of the camera and inside its image.

    Inside means 0 <= u < W and 0 <= v < H (the project layer's rule, PROTOCOLS.md 1.4).
    The undistorted pinhole projection must also land within half an image of the frame,
    so points far outside the field of view cannot fold back in through the distortion
    polynomial.

    Args:
      cameras: V-stacked ``Camera``.
      points_mm: [..., 3] world points, mm.
    """
    pts = np.asarray(points_mm, np.float32)
    flat = pts.reshape(-1, 3)  # [N, 3]
    # Pad N to a power of two so repeated calls reuse a few compiled shapes.
    padded = np.zeros((max(1 << int(np.ceil(np.log2(max(len(flat), 1)))), 1024), 3), np.float32)
    padded[:len(flat)] = flat
    cams = jax.tree.map(lambda x: jnp.asarray(x, jnp.float32), cameras)
    ok = np.asarray(_visible_flat(cams, jnp.asarray(padded)))[:, :len(flat)]  # [V, N]
    return ok.reshape((ok.shape[0],) + pts.shape[:-1])


def _coverage(cameras: Camera, xy: np.ndarray, *, floor_z_mm, person_height_mm, min_views,
              min_person_fraction, min_angle_deg) -> np.ndarray:
    """[N] bool: floor points xy [N, 2] seen well by >= min_views cameras."""
    heights = floor_z_mm + np.linspace(0.0, person_height_mm, NUM_TEST_HEIGHTS)  # [K]
    pts = np.concatenate([np.broadcast_to(xy[:, None, :], xy.shape[:1] + (len(heights), 2)),
                          np.broadcast_to(heights[None, :, None], xy.shape[:1] +
                                          (len(heights), 1))], -1)  # [N, K, 3]
    seen = visible(cameras, pts).all(axis=-1)  # [V, N]
    mid = pts[:, len(heights) // 2]  # [N, 3]
    rays = mid[None] - cameras.T[:, None, :]  # [V, N, 3]
    dist = np.linalg.norm(rays, axis=-1)  # [V, N]
    max_dist = cameras.f[:, 1] * person_height_mm / (min_person_fraction * cameras.image_wh[:, 1])
    seen &= dist <= max_dist[:, None]
    if min_views <= 1:
        return seen.sum(axis=0) >= min_views
    rays /= np.maximum(dist, 1e-9)[..., None]
    cos_max = math.cos(math.radians(min_angle_deg))
    # A view counts when some other view also sees the point from far enough apart.
    partnered = np.zeros_like(seen)
    for a in range(seen.shape[0]):
        cos = np.einsum("nd,vnd->vn", rays[a], rays)  # [V, N]
        partnered[a] = seen[a] & np.any(seen & (cos <= cos_max), axis=0)
    return partnered.sum(axis=0) >= min_views


def estimate_capture_space(cameras, *, floor_z_mm: float = 0.0, height_mm: float = 2000.0,
                           min_views: int = 2, voxel_mm: float | None = None,
                           margin_mm: float = 0.0, person_height_mm: float = PERSON_HEIGHT_MM,
                           min_person_fraction: float = MIN_PERSON_FRACTION,
                           min_angle_deg: float = MIN_ANGLE_DEG,
                           step_mm: float | None = None):
    """The capture box of a rig: where a standing person is seen well by ``min_views`` views.

    A floor point (x, y) counts for a camera when the points at ``NUM_TEST_HEIGHTS``
    heights from the floor up to ``person_height_mm`` all project in front of it and
    inside its image, and the person is near enough to span at least
    ``min_person_fraction`` of the image height (distance <= fy * person_height /
    (fraction * H)). With ``min_views >= 2`` a camera only counts when another counting
    camera sees the point from a direction at least ``min_angle_deg`` away (otherwise
    depth is ill-conditioned, and two cameras looking the same way "see" far beyond the
    room). The box is the xy bounding box of the floor points that count for at least
    ``min_views`` cameras, grown by ``margin_mm`` per side, and spans z from the floor to
    ``floor_z_mm + height_mm``.

    On the real calibrations this gives Shelf (-590, -980) 8.6 x 8.4 m and Campus
    (1680, 4420) 9.7 x 8.0 m; the hand-set reference boxes are (450, -320) 8 x 8 m and
    (3000, 4500) 12 x 12 m (PROTOCOLS.md 1.5).

    Args:
      cameras: ``{name: Camera}`` or a V-stacked ``Camera`` (world z up, mm).
      floor_z_mm: floor height, mm.
      height_mm: box height above the floor, mm.
      min_views: cameras that must see a floor point.
      voxel_mm: when given, the xy sizes are rounded up so that a grid with exactly this
        pitch and a multiple of 4 nodes fits (see ``grid_for_space``).
      margin_mm: extra room added on every xy side, mm.
      person_height_mm: height of the person that must be seen whole, mm.
      min_person_fraction: smallest person height / image height a detector handles.
      min_angle_deg: smallest angle between two views' rays to a point, degrees.
      step_mm: floor sampling step, mm (default: the search area / ``SAMPLES_PER_AXIS``).

    Returns:
      (center_mm, size_mm): two (x, y, z) tuples of floats, mm.

    Raises:
      SpaceError: bad parameters, or no floor point is covered (wrong units, a y-up
        world, cameras facing away: run ``vtp_jax.data.rig_checks.check_rig``).
    """
    cams, _ = as_stacked_cameras(cameras)
    num_views = cams.R.shape[0]
    if not 1 <= int(min_views) <= num_views:
        raise SpaceError(f"estimate_capture_space: min_views must be in [1, V={num_views}], "
                         f"got {min_views}")
    for name, value in (("height_mm", height_mm), ("person_height_mm", person_height_mm),
                        ("min_person_fraction", min_person_fraction)):
        if not (np.isfinite(value) and value > 0):
            raise SpaceError(f"estimate_capture_space: {name} must be positive, got {value}")
    if voxel_mm is not None and not voxel_mm > 0:
        raise SpaceError(f"estimate_capture_space: voxel_mm must be positive, got {voxel_mm}")
    person = min(float(person_height_mm), float(height_mm))
    max_dist = cams.f[:, 1] * person / (min_person_fraction * cams.image_wh[:, 1])  # [V]
    lo = (cams.T[:, :2] - max_dist[:, None]).min(axis=0)
    hi = (cams.T[:, :2] + max_dist[:, None]).max(axis=0)
    step = float(step_mm) if step_mm is not None else float(np.max(hi - lo)) / SAMPLES_PER_AXIS
    xs, ys = np.arange(lo[0], hi[0] + step, step), np.arange(lo[1], hi[1] + step, step)
    gx, gy = np.meshgrid(xs, ys, indexing="ij")
    xy = np.stack([gx.ravel(), gy.ravel()], -1)  # [N, 2]
    covered = _coverage(cams, xy, floor_z_mm=float(floor_z_mm), person_height_mm=person,
                        min_views=int(min_views), min_person_fraction=min_person_fraction,
                        min_angle_deg=min_angle_deg)
    if not covered.any():
        raise SpaceError(
            f"estimate_capture_space: no floor point (z = {floor_z_mm} mm) is seen whole by "
            f">= {min_views} of the {num_views} cameras from within a usable distance: the "
            "calibration may be in metres/cm, y-up, or cameras face away (run "
            "vtp_jax.data.rig_checks.check_rig)")
    pts = xy[covered]
    # Half a step on each side: the covered area extends to between samples.
    lo_xy = pts.min(axis=0) - step / 2 - margin_mm
    hi_xy = pts.max(axis=0) + step / 2 + margin_mm
    size_xy = hi_xy - lo_xy
    if voxel_mm is not None:
        n = np.ceil(size_xy / voxel_mm + 1 - 1e-9)
        n = np.ceil(n / 4) * 4
        size_xy = (n - 1) * voxel_mm
    center_xy = (lo_xy + hi_xy) / 2
    center = (float(center_xy[0]), float(center_xy[1]), float(floor_z_mm + height_mm / 2))
    size = (float(size_xy[0]), float(size_xy[1]), float(height_mm))
    return center, size


def _per_axis(value, name: str) -> np.ndarray:
    arr = np.broadcast_to(np.asarray(value, np.float64), (3,))
    if not np.all(np.isfinite(arr)) or np.any(arr <= 0):
        raise SpaceError(f"{name}: expected positive finite mm (one value or x, y, z), "
                         f"got {value}")
    return arr


def grid_for_space(center_mm, size_mm, voxel_mm, divisible_by: int = 4) -> VoxelGrid:
    """A ``VoxelGrid`` over a box with a pitch close to ``voxel_mm``.

    Per axis N = (size / voxel + 1) rounded to the nearest multiple of ``divisible_by``
    (at least ``divisible_by``); the size is kept, so the pitch size / (N - 1) is close
    to ``voxel_mm``. The reference grids follow: 8000 mm at 100 mm -> 80 nodes (101.3
    mm), 2000 mm -> 20 (105.3 mm), 12000 mm at 150 mm -> 80 (151.9 mm).

    Args:
      center_mm: (x, y, z) box centre, mm.
      size_mm: (Sx, Sy, Sz) distance between the first and last node per axis, mm.
      voxel_mm: wanted pitch, mm (one value or per axis).
      divisible_by: every N is a multiple of this (4 for the V2V network's two poolings).

    Returns:
      ``VoxelGrid(center_mm, size_mm, shape)``.
    """
    size = _per_axis(size_mm, "grid_for_space: size_mm")
    voxel = _per_axis(voxel_mm, "grid_for_space: voxel_mm")
    if int(divisible_by) < 1:
        raise SpaceError(f"grid_for_space: divisible_by must be >= 1, got {divisible_by}")
    d = max(int(divisible_by), 1)
    n = np.maximum(np.round((size / voxel + 1) / d) * d, max(d, 2))
    return VoxelGrid(center_mm=tuple(center_mm), size_mm=tuple(size),
                     shape=tuple(int(v) for v in n))


def adapt_grid(trained: VoxelGrid, center_mm, size_mm, *, divisible_by: int = 4,
               max_voxels: int = MAX_VOXELS) -> tuple[VoxelGrid, str | None]:
    """A grid over a new space with the voxel pitch a network was trained at.

    The V2V network is fully convolutional, so a CPN trained on one space runs on another
    of any shape, as long as the voxel pitch (what its filters learned) stays the same.
    Per axis N = ceil(size / pitch) + 1 rounded up to a multiple of ``divisible_by`` and
    the size becomes (N - 1) * pitch, so the box covers at least the requested one.
    When that grid would exceed ``max_voxels``, the pitch is coarsened uniformly until it
    fits and a warning says so (results degrade: retrain, or shrink the space).

    Args:
      trained: the grid the network was trained on.
      center_mm: (x, y, z) new box centre, mm.
      size_mm: (Sx, Sy, Sz) new box size, mm.
      divisible_by: every N is a multiple of this.
      max_voxels: the largest grid accepted at the trained pitch.

    Returns:
      (grid, warning): the new ``VoxelGrid`` and a message, or None when the trained pitch
      was kept.
    """
    size = _per_axis(size_mm, "adapt_grid: size_mm")
    pitch = np.asarray(trained.pitch_mm, np.float64)
    d = max(int(divisible_by), 1)

    def shape_for(p):
        n = np.ceil(size / p - 1e-9) + 1
        return np.maximum(np.ceil(n / d) * d, max(d, 2))

    n = shape_for(pitch)
    warning = None
    if np.prod(n) > max_voxels:
        scale = 1.0
        while np.prod(shape_for(pitch * scale)) > max_voxels:
            scale *= 1.02
        new_pitch = pitch * scale
        n = shape_for(new_pitch)
        warning = (f"adapt_grid: the space {tuple(np.round(size).tolist())} mm at the trained "
                   f"pitch {tuple(np.round(pitch, 1).tolist())} mm needs "
                   f"{int(np.prod(shape_for(pitch)))} voxels (> max_voxels={max_voxels}); "
                   f"using pitch {tuple(np.round(new_pitch, 1).tolist())} mm instead, which the "
                   "network was not trained at: expect worse proposals; retrain on this space "
                   "or shrink it")
        pitch = new_pitch
    grid = VoxelGrid(center_mm=tuple(center_mm), size_mm=tuple((n - 1) * pitch),
                     shape=tuple(int(v) for v in n))
    return grid, warning
