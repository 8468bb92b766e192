"""Tests of vtp_jax.geometry.cameras: project_points against cv2.projectPoints and the
reference formula, on random cameras and the real Shelf, Campus and Panoptic rigs."""

import cv2
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.test_util import check_grads

from vtp_jax.data.calibration import camera_to_opencv, load_calibration
from vtp_jax.geometry.cameras import Camera, project_points, stack_cameras, world_to_camera


REAL_CALIBRATIONS = [
    "calibration/calibration_shelf.json",
    "calibration/calibration_campus.json",
    "panoptic/160906_band1/calibration_160906_band1.json",
]


def random_rotation(rng) -> np.ndarray:
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    q = q * np.sign(np.diag(r))[None, :]
    return q if np.linalg.det(q) > 0 else -q


def random_camera(rng, dtype=np.float64, distortion=True) -> Camera:
    R = random_rotation(rng)
    k = rng.uniform([-0.3, -0.1, -0.02], [0.3, 0.1, 0.02]) if distortion else np.zeros(3)
    p = rng.uniform(-0.01, 0.01, size=2) if distortion else np.zeros(2)
    return Camera.create(R=R, T=rng.uniform(-3000, 3000, size=3), fx=rng.uniform(400, 1600),
                         fy=rng.uniform(400, 1600), cx=rng.uniform(300, 700),
                         cy=rng.uniform(200, 500), k=k, p=p, image_wh=(1000, 800), dtype=dtype)


def points_in_front(rng, camera: Camera, n: int, half_fov=0.5) -> np.ndarray:
    """World points [n, 3] mm in front of the camera (normalised |x|, |y| < half_fov)."""
    z = rng.uniform(1000.0, 8000.0, size=n)
    xy = rng.uniform(-half_fov, half_fov, size=(n, 2)) * z[:, None]
    xc = np.concatenate([xy, z[:, None]], axis=1)
    R, T = np.asarray(camera.R, np.float64), np.asarray(camera.T, np.float64)
    return xc @ R + T[None, :]


def cv2_project(camera: Camera, points: np.ndarray) -> np.ndarray:
    _, tvec, K, dist = camera_to_opencv(camera)
    # cv2 accepts the 3x3 matrix in place of rvec and uses it as is; the Rodrigues rvec
    # re-orthonormalises R, which moves Shelf projections (R rounded to 1e-6) by ~1e-3 px.
    R = np.asarray(camera.R, np.float64)
    uv, _ = cv2.projectPoints(np.asarray(points, np.float64).reshape(-1, 1, 3), R, tvec, K, dist)
    return uv.reshape(-1, 2)


def reference_project(camera: Camera, points: np.ndarray) -> np.ndarray:
    """VoxelPose cameras_cpu.project_pose, transcribed (numpy float64)."""
    R, T = np.asarray(camera.R, np.float64), np.asarray(camera.T, np.float64)
    f, c = np.asarray(camera.f, np.float64), np.asarray(camera.c, np.float64)
    k, p = np.asarray(camera.k, np.float64), np.asarray(camera.p, np.float64)
    xcam = R @ (points.T - T[:, None])  # [3, N]
    y = xcam[:2] / (xcam[2] + 1e-5)
    r2 = np.sum(y ** 2, axis=0)
    radial = 1 + k[0] * r2 + k[1] * r2 ** 2 + k[2] * r2 ** 3
    tan = p[0] * y[1] + p[1] * y[0]
    y = y * (radial + 2 * tan) + np.outer(np.array([p[1], p[0]]), r2)
    return (f[:, None] * y + c[:, None]).T


@pytest.mark.parametrize("seed", range(4))
def test_project_points_matches_cv2_random_float64(seed):
    rng = np.random.default_rng(seed)
    with jax.enable_x64(True):
        cam = random_camera(rng)
        pts = points_in_front(rng, cam, 200)
        uv, in_front = project_points(cam, jnp.asarray(pts))
        assert uv.dtype == jnp.float64
        # cv2 divides by z, the reference (and project_points) by z + 1e-5 mm: ~1e-6 px.
        np.testing.assert_allclose(np.asarray(uv), cv2_project(cam, pts), atol=1e-4)
        np.testing.assert_allclose(np.asarray(uv), reference_project(cam, pts), atol=1e-8)
        assert bool(jnp.all(in_front))


@pytest.mark.parametrize("seed", range(2))
def test_project_points_matches_cv2_random_float32(seed):
    rng = np.random.default_rng(100 + seed)
    cam = random_camera(rng, dtype=np.float32)
    pts = points_in_front(rng, cam, 200).astype(np.float32)
    uv, _ = project_points(cam, jnp.asarray(pts))
    np.testing.assert_allclose(np.asarray(uv), cv2_project(cam, pts), atol=1e-3)


@pytest.mark.parametrize("relative", REAL_CALIBRATIONS)
@pytest.mark.parametrize("dtype", [np.float32, np.float64])
def test_project_points_matches_cv2_real_calibrations(data_file, relative, dtype):
    rng = np.random.default_rng(7)
    with jax.enable_x64(dtype == np.float64):
        cameras = load_calibration(data_file(relative), dtype=dtype)
        for name, cam in cameras.items():
            f, c = np.asarray(cam.f, np.float64), np.asarray(cam.c, np.float64)
            wh = np.asarray(cam.image_wh, np.float64)
            # Points whose undistorted projection lies inside the image.
            half_fov = 0.9 * float(np.min(np.minimum(c, wh - c) / f))
            pts = points_in_front(rng, cam, 300, half_fov=half_fov).astype(dtype)
            uv, in_front = project_points(cam, jnp.asarray(pts))
            assert bool(jnp.all(in_front)), name
            np.testing.assert_allclose(np.asarray(uv), cv2_project(cam, pts), atol=1e-3,
                                       err_msg=f"{relative} camera {name}")


def test_project_points_jit_equals_eager():
    rng = np.random.default_rng(1)
    cam = random_camera(rng, dtype=np.float32)
    pts = jnp.asarray(points_in_front(rng, cam, 50).astype(np.float32).reshape(5, 10, 3))
    uv, front = project_points(cam, pts)
    uv_j, front_j = jax.jit(project_points)(cam, pts)
    assert uv.shape == (5, 10, 2) and front.shape == (5, 10)
    np.testing.assert_allclose(np.asarray(uv_j), np.asarray(uv), rtol=1e-6, atol=1e-3)
    np.testing.assert_array_equal(np.asarray(front_j), np.asarray(front))


def test_project_points_vmap_over_cameras_equals_loop():
    rng = np.random.default_rng(2)
    cams = [random_camera(rng, dtype=np.float32) for _ in range(3)]
    pts = jnp.asarray(points_in_front(rng, cams[0], 40).astype(np.float32))
    uv_v, front_v = jax.vmap(project_points, in_axes=(0, None))(stack_cameras(cams), pts)
    assert uv_v.shape == (3, 40, 2)
    for i, cam in enumerate(cams):
        uv, front = jax.jit(project_points)(cam, pts)
        # Points far outside camera i project to ~1e24 px through the distortion
        # polynomial, where float32 round-off alone is ~1e-6 relative.
        np.testing.assert_allclose(np.asarray(uv_v[i]), np.asarray(uv), rtol=2e-5, atol=1e-3)
        np.testing.assert_array_equal(np.asarray(front_v[i]), np.asarray(front))


def test_project_points_gradients():
    rng = np.random.default_rng(3)
    with jax.enable_x64(True):
        cam = random_camera(rng)
        pts = jnp.asarray(points_in_front(rng, cam, 6))
        check_grads(jax.jit(lambda x: project_points(cam, x)[0]), (pts,), order=2,
                    modes=["fwd", "rev"], eps=1e-3)


def test_in_front_flag_for_points_behind():
    rng = np.random.default_rng(4)
    cam = random_camera(rng, dtype=np.float32)
    front = points_in_front(rng, cam, 20)
    R, T = np.asarray(cam.R, np.float64), np.asarray(cam.T, np.float64)
    behind = 2 * T[None, :] - front  # mirrored through the camera centre: negative depth
    depth_behind = np.asarray(world_to_camera(cam, jnp.asarray(behind, jnp.float32)))[:, 2]
    assert np.all(depth_behind < 0)
    on_plane = T[None, :] + np.array([[1.0, 0.0, 0.0]]) @ R  # depth 0 (x axis of the camera)
    pts = np.concatenate([front, behind, on_plane]).astype(np.float32)
    uv, in_front = jax.jit(project_points)(cam, jnp.asarray(pts))
    np.testing.assert_array_equal(np.asarray(in_front), [True] * 20 + [False] * 21)
    assert bool(jnp.all(jnp.isfinite(uv)))
    grads = jax.jit(jax.grad(lambda x: jnp.sum(project_points(cam, x)[0])))(jnp.asarray(pts))
    assert bool(jnp.all(jnp.isfinite(grads)))


def test_project_points_bad_shape_raises():
    cam = random_camera(np.random.default_rng(5), dtype=np.float32)
    with pytest.raises(ValueError, match=r"\[\.\.\., 3\]"):
        project_points(cam, jnp.zeros((4, 2)))


def test_stack_cameras_and_K():
    rng = np.random.default_rng(6)
    cams = [random_camera(rng, dtype=np.float32) for _ in range(2)]
    stacked = stack_cameras(cams)
    assert stacked.R.shape == (2, 3, 3) and stacked.image_wh.shape == (2, 2)
    K = np.asarray(stacked.K)
    assert K.shape == (2, 3, 3)
    np.testing.assert_allclose(K[1], camera_to_opencv(cams[1])[2], rtol=1e-6)
    with pytest.raises(ValueError, match="at least one camera"):
        stack_cameras([])

