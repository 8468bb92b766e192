"""Built-in camera rig, capture-space presets, and a numpy twin of the projection.

* ``default_rig``: V cameras on a circle around a square space, at ~2.75 m height,
  each looking at the centre (analytic look-at, no distortion), for demos and the
  generic synthetic preset. No data files needed.
* ``SHELF_SPACE``, ``CAMPUS_SPACE``, ``PANOPTIC_SPACE``: the reference CPN capture
  grids (PROTOCOLS.md 1.5), as ``VoxelGrid`` specs.
* ``space_for_rig``: a generic capture grid for any rig: the floor box seen by at
  least two cameras, 2000 mm tall.
* ``project_points_np``: float64 numpy twin of ``geometry.cameras.project_points``
  over V stacked cameras. The scene sampler projects a handful of points per retry,
  where a jax dispatch per call would cost more than the arithmetic; tests check it
  against ``project_points``.

World frame: z up, mm; cameras: ``R`` world->camera, ``T`` centre (see cameras.py).
Note: V views, P people, J joints.
"""

import numpy as np

from vtp_jax.geometry.cameras import MIN_DEPTH_MM, REFERENCE_DEPTH_EPS, Camera, stack_cameras
from vtp_jax.geometry.voxels import VoxelGrid


# Reference CPN capture spaces: centre (mm), size (mm), grid shape (voxels).
SHELF_SPACE = VoxelGrid(center_mm=(450.0, -320.0, 800.0), size_mm=(8000.0, 8000.0, 2000.0),
                        shape=(80, 80, 20))
CAMPUS_SPACE = VoxelGrid(center_mm=(3000.0, 4500.0, 1000.0),
                         size_mm=(12000.0, 12000.0, 2000.0), shape=(80, 80, 20))
PANOPTIC_SPACE = VoxelGrid(center_mm=(0.0, -500.0, 800.0), size_mm=(8000.0, 8000.0, 2000.0),
                           shape=(80, 80, 20))


class RigError(ValueError):
    """Bad rig or space parameters."""


def _np_cameras(cameras: Camera) -> dict[str, np.ndarray]:
    fields = {n: np.asarray(getattr(cameras, n), np.float64)
              for n in ("R", "T", "f", "c", "k", "p", "image_wh")}
    if fields["R"].ndim == 2:  # a single camera: add the V axis.
        fields = {n: v[None] for n, v in fields.items()}
    if fields["R"].shape[1:] != (3, 3) or fields["T"].shape[1:] != (3,):
        raise RigError(f"cameras: expected V-stacked R [V, 3, 3] and T [V, 3], got "
                       f"{fields['R'].shape} and {fields['T'].shape}")
    return fields


def project_points_np(cameras: Camera, points_mm) -> tuple[np.ndarray, np.ndarray]:
    """Projects world points into every view (numpy float64).

    Args:
      cameras: V-stacked ``Camera`` (or one camera, treated as V = 1).
      points_mm: [..., 3] world points in mm.

    Returns:
      uv: [V, ..., 2] original-image px; in_front: [V, ...] bool (depth > MIN_DEPTH_MM).

    References: ``vtp_jax.geometry.cameras.project_points`` (same formula).
    """
    cam = _np_cameras(cameras)
    pts = np.asarray(points_mm, np.float64)
    if pts.shape[-1:] != (3,):
        raise RigError(f"project_points_np: points must be [..., 3] mm, got {pts.shape}")
    flat = pts.reshape(-1, 3)  # [N, 3]
    xc = np.einsum("vij,vnj->vni", cam["R"], flat[None] - cam["T"][:, None, :])  # [V, N, 3]
    depth = xc[..., 2]
    in_front = depth > MIN_DEPTH_MM
    xy = xc[..., :2] / (np.where(in_front, depth, 1.0) + REFERENCE_DEPTH_EPS)[..., None]
    x, y = xy[..., 0], xy[..., 1]
    k, p = cam["k"][:, None, :], cam["p"][:, None, :]  # [V, 1, 3], [V, 1, 2]
    r2 = x * x + y * y
    radial = 1.0 + r2 * (k[..., 0] + r2 * (k[..., 1] + r2 * k[..., 2]))
    xd = x * radial + 2.0 * p[..., 0] * x * y + p[..., 1] * (r2 + 2.0 * x * x)
    yd = y * radial + p[..., 0] * (r2 + 2.0 * y * y) + 2.0 * p[..., 1] * x * y
    uv = np.stack([xd, yd], -1) * cam["f"][:, None, :] + cam["c"][:, None, :]  # [V, N, 2]
    num_views = uv.shape[0]
    return uv.reshape((num_views,) + pts.shape[:-1] + (2,)), \
        in_front.reshape((num_views,) + pts.shape[:-1])


def inside_image_np(cameras: Camera, uv, margin_px: float = 0.0) -> np.ndarray:
    """[V, ...] bool: margin <= u <= W - 1 - margin and likewise for v (uv [V, ..., 2])."""
    wh = _np_cameras(cameras)["image_wh"]  # [V, 2]
    uv = np.asarray(uv, np.float64)
    extra = (1,) * (uv.ndim - 2)
    hi = (wh - 1.0 - margin_px).reshape((wh.shape[0],) + extra + (2,))
    return np.all((uv >= margin_px) & (uv <= hi), axis=-1)


def look_at(eye_mm, target_mm) -> np.ndarray:
    """[3, 3] world->camera rotation of a camera at ``eye`` looking at ``target`` (z up).

    Camera axes: x right, y down (image v), z forward, as in OpenCV.
    """
    eye, target = np.asarray(eye_mm, np.float64), np.asarray(target_mm, np.float64)
    forward = target - eye
    norm = np.linalg.norm(forward)
    horizontal = np.linalg.norm(forward[:2])
    if norm == 0 or horizontal < 1e-6 * norm:
        raise RigError(f"look_at: camera at {eye} must look at a different, not straight "
                       f"vertical, target {target}")
    forward /= norm
    right = np.cross(forward, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    down = np.cross(forward, right)
    return np.stack([right, down, forward])  # rows: camera axes in world coordinates


def default_rig(num_cameras: int = 4, *, space_size_mm=(8000.0, 8000.0),
                center_mm=(0.0, 0.0), height_mm: float = 2750.0, radius_mm: float | None = None,
                target_height_mm: float = 1000.0, image_wh=(1032, 776),
                focal_px: float = 1000.0, azimuth_offset_deg: float = 45.0) -> Camera:
    """A built-in V-camera rig around a square capture space.

    Cameras sit evenly on a circle (radius default: half the space diagonal + 1 m, so
    a 1032 px wide, f = 1000 px view covers most of the floor), ``height_mm`` above
    the floor, looking at (centre, ``target_height_mm``). The first camera is at
    ``azimuth_offset_deg`` (45 deg: the corners of the space). Zero distortion.

    Args:
      num_cameras: V >= 1.
      space_size_mm: (Sx, Sy) floor size in mm.
      center_mm: (x, y) floor centre in mm.
      height_mm: camera height above the floor, mm.
      radius_mm: horizontal distance from the centre to every camera, mm.
      target_height_mm: height of the look-at point, mm.
      image_wh: (W, H) image size px.
      focal_px: fx = fy in px; the principal point is the image centre.
      azimuth_offset_deg: azimuth of camera 0, degrees from +x.

    Returns:
      V-stacked ``Camera`` (float32 numpy fields).
    """
    if int(num_cameras) < 1:
        raise RigError(f"default_rig: num_cameras must be >= 1, got {num_cameras}")
    size = np.asarray(space_size_mm, np.float64).reshape(2)
    if radius_mm is None:
        radius_mm = 0.5 * float(np.hypot(*size)) + 1000.0
    if not (radius_mm > 0 and focal_px > 0 and min(image_wh) > 0):
        raise RigError(f"default_rig: radius, focal and image size must be positive, got "
                       f"{radius_mm}, {focal_px}, {image_wh}")
    centre = np.asarray(center_mm, np.float64).reshape(2)
    target = np.array([centre[0], centre[1], target_height_mm])
    cameras = []
    for i in range(int(num_cameras)):
        azimuth = np.deg2rad(azimuth_offset_deg + 360.0 * i / num_cameras)
        eye = np.array([centre[0] + radius_mm * np.cos(azimuth),
                        centre[1] + radius_mm * np.sin(azimuth), height_mm])
        cameras.append(Camera.create(
            R=look_at(eye, target), T=eye, fx=focal_px, fy=focal_px,
            cx=(image_wh[0] - 1) / 2.0, cy=(image_wh[1] - 1) / 2.0, image_wh=image_wh))
    return stack_cameras(cameras)


def space_for_rig(cameras: Camera, *, min_views: int = 2, height_mm: float = 2000.0,
                  floor_z_mm: float = 0.0, shape=(80, 80, 20)) -> VoxelGrid:
    """A generic capture grid of ``shape`` voxels over the space the rig sees.

    The box is ``vtp_jax.geometry.space.estimate_capture_space`` (the floor region where
    >= ``min_views`` cameras see a standing person well enough), ``height_mm`` tall.
    Keep each axis of ``shape`` divisible by 4 for the V2V net.

    Raises:
      RigError: ``min_views`` is not in [1, V] or no floor point is seen by that many.
    """
    from vtp_jax.geometry.space import SpaceError, estimate_capture_space

    num_views = int(np.asarray(cameras.R).reshape(-1, 3, 3).shape[0])
    if not 1 <= min_views <= num_views:
        raise RigError(f"space_for_rig: min_views must be in [1, V={num_views}], got {min_views}")
    try:
        center, size = estimate_capture_space(cameras, floor_z_mm=floor_z_mm,
                                              height_mm=height_mm, min_views=min_views)
    except SpaceError as e:
        raise RigError(f"space_for_rig: {e}") from e
    return VoxelGrid(center_mm=center, size_mm=size, shape=tuple(shape))
