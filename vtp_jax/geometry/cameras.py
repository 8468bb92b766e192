"""The camera model: a pytree value type and the projection of world points.

Conventions (stated once, used everywhere in vtp_jax):
  * World frame: z up, millimetres. Panoptic data (cm, y down) is converted on
    load (see ``vtp_jax.data.calibration``).
  * ``R`` rotates world to camera; ``T`` is the camera *centre* in world mm, so
    a world point X maps to camera coordinates ``X_c = R (X - T)``. An OpenCV
    extrinsic ``x_c = R X + t`` corresponds to ``T = -R^T t``.
  * Pixels: the origin is the centre of the top-left pixel of the *original*
    image, u to the right, v down (OpenCV's convention). No skew.
  * Distortion: OpenCV's Brown-Conrady model with radial k1 k2 k3 and
    tangential p1 p2, in OpenCV's order and meaning (``k`` = (k1, k2, k3),
    ``p`` = (p1, p2)); this is exactly the reference ``project_pose``.
  * Points behind the camera: the reference divides by ``z + 1e-5`` and
    mirrors such points into the image. We keep the same formula for points in
    front, and return an ``in_front`` flag (depth > ``MIN_DEPTH_MM``) that every
    consumer uses as part of its visibility mask; behind-camera points get a
    finite, meaningless pixel that must be masked.

A ``Camera`` may carry leading batch axes on every field (e.g. V stacked
cameras from ``stack_cameras``); ``project_points`` is written for one camera
and ``jax.vmap`` maps it over views.
"""

import dataclasses
from collections.abc import Sequence

import jax
import jax.numpy as jnp
import numpy as np


# Depth below which a point is treated as behind (or on) the image plane.
MIN_DEPTH_MM = 1.0
# The reference adds this to the depth before the perspective divide.
REFERENCE_DEPTH_EPS = 1e-5


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Camera:
    """A calibrated pinhole camera with Brown-Conrady distortion.

    Fields (each may have leading batch axes, e.g. ``[V, ...]``):
      R: [3, 3] world-to-camera rotation.
      T: [3] camera centre in world millimetres.
      f: [2] focal lengths (fx, fy) in pixels.
      c: [2] principal point (cx, cy) in pixels.
      k: [3] radial distortion (k1, k2, k3).
      p: [2] tangential distortion (p1, p2), OpenCV order.
      image_wh: [2] original image size (width, height) in pixels.
    """

    R: jax.Array
    T: jax.Array
    f: jax.Array
    c: jax.Array
    k: jax.Array
    p: jax.Array
    image_wh: jax.Array

    @classmethod
    def create(cls, *, R, T, fx, fy, cx, cy, k=(0.0, 0.0, 0.0), p=(0.0, 0.0),
               image_wh, dtype=np.float32) -> "Camera":
        """Builds a camera from plain numbers/arrays (numpy, float32 by default)."""
        arr = lambda x, shape: np.asarray(x, dtype=dtype).reshape(shape)  # noqa: E731
        return cls(
            R=arr(R, (3, 3)), T=arr(T, (3,)), f=arr([fx, fy], (2,)),
            c=arr([cx, cy], (2,)), k=arr(k, (3,)), p=arr(p, (2,)),
            image_wh=arr(image_wh, (2,)),
        )

    @property
    def K(self) -> jax.Array:
        """[..., 3, 3] intrinsic matrix (no skew)."""
        f, c = jnp.asarray(self.f), jnp.asarray(self.c)
        zero, one = jnp.zeros_like(f[..., 0]), jnp.ones_like(f[..., 0])
        rows = [
            jnp.stack([f[..., 0], zero, c[..., 0]], -1),
            jnp.stack([zero, f[..., 1], c[..., 1]], -1),
            jnp.stack([zero, zero, one], -1),
        ]
        return jnp.stack(rows, -2)


def stack_cameras(cameras: Sequence[Camera]) -> Camera:
    """Stacks cameras along a new leading axis V (for ``jax.vmap`` over views)."""
    if not cameras:
        raise ValueError("stack_cameras: expected at least one camera, got none")
    return jax.tree.map(lambda *xs: np.stack([np.asarray(x) for x in xs]), *cameras)


def _lead(x: jax.Array, ndim: int) -> jax.Array:
    """Reshapes a per-camera vector [D] to [1, ..., 1, D] for explicit broadcasting
    (the package runs with ``jax_numpy_rank_promotion="raise"``)."""
    x = jnp.asarray(x)
    return jnp.reshape(x, (1,) * (ndim - 1) + x.shape[-1:])


def world_to_camera(camera: Camera, points_mm: jax.Array) -> jax.Array:
    """World points [..., 3] (mm) -> camera-frame points [..., 3] (mm) of one camera."""
    points_mm = jnp.asarray(points_mm)
    d = points_mm - _lead(camera.T, points_mm.ndim)
    # d @ R^T written out as three scaled columns of R: a [N, 3] x [3, 3] dot runs as a
    # matrix product of its own on CPU (XLA fuses no dot into a loop), 20 ms for the
    # CPN grid's 128000 voxels x 5 views on a 2-core AMD EPYC; the adds fuse.
    r = camera.R
    cols = [d[..., k:k + 1] * _lead(r[:, k], d.ndim) for k in range(3)]
    return cols[0] + cols[1] + cols[2]


def distort(camera: Camera, xy: jax.Array) -> jax.Array:
    """Applies Brown-Conrady distortion to normalised coordinates [..., 2]."""
    x, y = xy[..., 0], xy[..., 1]
    k1, k2, k3 = camera.k[0], camera.k[1], camera.k[2]
    p1, p2 = camera.p[0], camera.p[1]
    r2 = x * x + y * y
    radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
    xd = x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x)
    yd = y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y
    return jnp.stack([xd, yd], axis=-1)


def project_points(camera: Camera, points_mm: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Projects world points into the original image of one camera.

    Args:
      camera: one ``Camera`` (no batch axes; ``jax.vmap`` over views).
      points_mm: [..., 3] world points in millimetres.

    Returns:
      uv: [..., 2] pixel coordinates (u, v) in the original image.
      in_front: [...] bool, depth > ``MIN_DEPTH_MM``. Pixels of points that are
        not in front are finite but meaningless; mask them.

    References: VoxelPose ``cameras.project_pose`` (PROTOCOLS.md 1.2).
    """
    points_mm = jnp.asarray(points_mm)
    if points_mm.shape[-1:] != (3,):
        raise ValueError(f"project_points: points must have shape [..., 3], got {points_mm.shape}")
    xc = world_to_camera(camera, points_mm)
    depth = xc[..., 2]
    in_front = depth > MIN_DEPTH_MM
    # Behind-camera points: divide by a safe positive depth so values (and
    # gradients) stay finite; the mask says they are invalid.
    safe_depth = jnp.where(in_front, depth, 1.0) + REFERENCE_DEPTH_EPS
    xy = xc[..., :2] / safe_depth[..., None]
    uv = distort(camera, xy) * _lead(camera.f, xy.ndim) + _lead(camera.c, xy.ndim)
    return uv, in_front
