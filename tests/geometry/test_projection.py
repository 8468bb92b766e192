"""Tests of vtp_jax.geometry.projection (the project layer) against a loop-based numpy
transcription of VoxelPose's ProjectLayer on the real Shelf rig."""

import re

import cv2
import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.ndimage
from jax.test_util import check_grads

from vtp_jax.data.calibration import load_calibration
from vtp_jax.geometry.cameras import Camera, stack_cameras
from vtp_jax.geometry.projection import aggregate_views, sample_heatmap_bilinear
from vtp_jax.geometry.voxels import VoxelGrid


# Jitted once per static configuration: op-by-op eager execution dominates test time.
aggregate = jax.jit(aggregate_views,
                    static_argnames=("grid", "input_wh", "align_corners", "stop_gradient",
                                     "channels_last"))

SHELF_INPUT_WH = (800, 608)
SHELF_HEATMAP_WH = (200, 152)
SHELF_SPACE = VoxelGrid((450.0, -320.0, 800.0), (8000.0, 8000.0, 2000.0), (8, 8, 4))


@pytest.fixture
def shelf(data_file):
    cams = load_calibration(data_file("calibration/calibration_shelf.json"))
    return list(cams.values())


# ---- numpy reference (VoxelPose cameras_cpu.project_pose + ProjectLayer + grid_sample) ----

def ref_project(cam: Camera, x: np.ndarray):
    R, T = np.asarray(cam.R, np.float64), np.asarray(cam.T, np.float64)
    f, c = np.asarray(cam.f, np.float64), np.asarray(cam.c, np.float64)
    k, p = np.asarray(cam.k, np.float64), np.asarray(cam.p, np.float64)
    xc = R @ (x.T - T[:, None])  # [3, N]
    y = xc[:2] / (xc[2] + 1e-5)
    r2 = np.sum(y ** 2, axis=0)
    radial = 1 + k[0] * r2 + k[1] * r2 ** 2 + k[2] * r2 ** 3
    tan = p[0] * y[1] + p[1] * y[0]
    y = y * (radial + 2 * tan) + np.outer(np.array([p[1], p[0]]), r2)
    return (f[:, None] * y + c[:, None]).T, xc[2]


def ref_affine(image_wh, input_wh) -> np.ndarray:
    """VoxelPose get_scale + get_affine_transform (rot 0), via cv2.getAffineTransform."""
    w, h = image_wh
    w_pad = h / input_wh[1] * input_wh[0] if w / input_wh[0] < h / input_wh[1] else w
    src0, dst0 = np.array([w / 2, h / 2]), np.array(input_wh) / 2
    src1, dst1 = src0 + [0, -0.5 * w_pad], dst0 + [0, -0.5 * input_wh[0]]
    third = lambda a, b: b + np.array([-(a - b)[1], (a - b)[0]])  # noqa: E731
    src = np.stack([src0, src1, third(src0, src1)]).astype(np.float32)
    dst = np.stack([dst0, dst1, third(dst0, dst1)]).astype(np.float32)
    return cv2.getAffineTransform(src, dst)


def ref_grid_sample(hm: np.ndarray, gx: float, gy: float, align_corners: bool) -> np.ndarray:
    """torch grid_sample (bilinear, zeros) of [J, H, W] at one normalised point -> [J]."""
    _, h, w = hm.shape
    if align_corners:
        x, y = (gx + 1) / 2 * (w - 1), (gy + 1) / 2 * (h - 1)
    else:
        x, y = ((gx + 1) * w - 1) / 2, ((gy + 1) * h - 1) / 2
    x0, y0 = int(np.floor(x)), int(np.floor(y))
    out = np.zeros(hm.shape[0])
    for xi, wx in ((x0, x0 + 1 - x), (x0 + 1, x - x0)):
        for yi, wy in ((y0, y0 + 1 - y), (y0 + 1, y - y0)):
            if 0 <= xi < w and 0 <= yi < h:
                out = out + hm[:, yi, xi] * (wx * wy)
    return out


def ref_aggregate(heatmaps, cams, grid, input_wh, align_corners=True, view_valid=None,
                  center_mm=None):
    heatmaps = np.asarray(heatmaps, np.float64)
    nv, nj, h, w = heatmaps.shape
    pts = np.asarray(grid.coordinates_mm(center_mm), np.float64).reshape(-1, 3)
    total, count = np.zeros((len(pts), nj)), np.zeros(len(pts))
    for v, cam in enumerate(cams):
        if view_valid is not None and not view_valid[v]:
            continue
        iw, ih = (float(x) for x in np.asarray(cam.image_wh))
        uv, depth = ref_project(cam, pts)
        bounding = ((uv[:, 0] >= 0) & (uv[:, 1] >= 0) & (uv[:, 0] < iw) & (uv[:, 1] < ih)
                    & (depth > 1.0))
        uv = np.clip(uv, -1.0, max(iw, ih))
        trans = ref_affine((iw, ih), input_wh)
        uv = (uv @ trans[:, :2].T + trans[:, 2]) * np.array([w, h]) / np.array(input_wh)
        g = np.clip(uv / (np.array([w, h]) - 1) * 2 - 1, -1.1, 1.1)
        for n in range(len(pts)):
            if bounding[n]:  # views that do not see the voxel add nothing (not even NaN)
                total[n] += ref_grid_sample(heatmaps[v], g[n, 0], g[n, 1], align_corners)
        count += bounding
    cube = total / (count[:, None] + 1e-6)
    cube[np.isnan(cube)] = 0.0
    return np.clip(cube, 0, 1).T.reshape(nj, *grid.shape)


# ---- tests ----

def random_heatmaps(key, num_views=5, joints=2, wh=SHELF_HEATMAP_WH):
    return jax.random.uniform(key, (num_views, joints, wh[1], wh[0]), minval=0.0, maxval=1.0)


@pytest.mark.parametrize("align_corners", [True, False])
def test_matches_numpy_reference_on_shelf(shelf, getkey, align_corners):
    hm = random_heatmaps(getkey())
    got = aggregate(hm, stack_cameras(shelf), SHELF_SPACE, input_wh=SHELF_INPUT_WH,
                          align_corners=align_corners)
    expected = ref_aggregate(hm, shelf, SHELF_SPACE, SHELF_INPUT_WH, align_corners)
    assert got.shape == (2, 8, 8, 4)
    np.testing.assert_allclose(np.asarray(got), expected, atol=2e-4)
    # The grid spans the room: some voxels are seen by no camera, most by several.
    assert 0 < np.mean(expected == 0) < 0.5
    last = aggregate(hm, stack_cameras(shelf), SHELF_SPACE, input_wh=SHELF_INPUT_WH,
                     align_corners=align_corners, channels_last=True)
    assert last.shape == (8, 8, 4, 2)
    np.testing.assert_allclose(np.asarray(last), expected.transpose(1, 2, 3, 0), atol=2e-4)


def test_align_corners_false_samples_at_shifted_pixel(shelf):
    # One view, a horizontal ramp heatmap (value = u_hm / (2 W)): interior voxels read back
    # their sample column, u_hm (True) or u_hm * W / (W - 1) - 0.5 (False, released VTP).
    w, h = SHELF_HEATMAP_WH
    ramp = jnp.broadcast_to(jnp.arange(w, dtype=jnp.float32)[None, None, None] / (2 * w),
                            (1, 1, h, w))
    cams = stack_cameras(shelf[:1])
    a = np.asarray(aggregate(ramp, cams, SHELF_SPACE, input_wh=SHELF_INPUT_WH)) * 2 * w
    b = np.asarray(aggregate(ramp, cams, SHELF_SPACE, input_wh=SHELF_INPUT_WH,
                                   align_corners=False)) * 2 * w
    np.testing.assert_allclose(b / (2 * w), ref_aggregate(ramp, shelf[:1], SHELF_SPACE,
                                                          SHELF_INPUT_WH, False), atol=2e-4)
    # Voxels whose projection is well inside the heatmap in both modes.
    pts = np.asarray(SHELF_SPACE.coordinates_mm(), np.float64).reshape(-1, 3)
    uv, depth = ref_project(shelf[0], pts)
    iw, ih = np.asarray(shelf[0].image_wh, np.float64)
    trans = ref_affine((iw, ih), SHELF_INPUT_WH)
    uv_hm = (uv @ trans[:, :2].T + trans[:, 2]) * np.array([w, h]) / np.array(SHELF_INPUT_WH)
    interior = ((uv_hm[:, 0] > 2) & (uv_hm[:, 0] < w - 3) & (uv_hm[:, 1] > 2)
                & (uv_hm[:, 1] < h - 3) & (uv[:, 0] < iw) & (uv[:, 1] < ih) & (depth > 1))
    interior = interior.reshape(1, 8, 8, 4)
    assert interior.sum() >= 10
    np.testing.assert_allclose(a[interior], uv_hm[interior.reshape(-1), 0], atol=2e-3)
    np.testing.assert_allclose(b[interior], a[interior] * w / (w - 1) - 0.5, atol=2e-3)


def test_gaussian_point_peaks_in_its_voxel(shelf):
    grid = VoxelGrid((250.0, -250.0, 900.0), (2100.0, 2100.0, 1000.0), (8, 8, 5))
    voxel = np.array([4, 3, 2])
    # Near, but not at, the centre of one voxel (pitch 300 x 300 x 250 mm).
    point = np.asarray(grid.coordinates_mm())[tuple(voxel)] + np.array([40.0, -30.0, 20.0])
    w, h = SHELF_HEATMAP_WH
    rows, cols = np.mgrid[0:h, 0:w]
    maps = []
    for cam in shelf:
        uv, depth = ref_project(cam, point[None])
        iw, ih = np.asarray(cam.image_wh, np.float64)
        assert 0 <= uv[0, 0] < iw and 0 <= uv[0, 1] < ih and depth[0] > 0
        trans = ref_affine((iw, ih), SHELF_INPUT_WH)
        u, v = (trans[:, :2] @ uv[0] + trans[:, 2]) * np.array([w, h]) / SHELF_INPUT_WH
        maps.append(np.exp(-((cols - u) ** 2 + (rows - v) ** 2) / (2 * 3.0 ** 2))[None])
    cube = aggregate(jnp.asarray(np.stack(maps), jnp.float32), stack_cameras(shelf), grid,
                           input_wh=SHELF_INPUT_WH)
    got_idx = np.unravel_index(int(jnp.argmax(cube[0])), grid.shape)
    np.testing.assert_array_equal(got_idx, voxel)
    assert float(cube[0][tuple(voxel)]) > 0.5


def test_unseen_voxels_and_invalid_views_give_zero(shelf, getkey):
    hm = random_heatmaps(getkey())
    cams = stack_cameras(shelf)
    far = VoxelGrid((450.0, -320.0, 60000.0), (2000.0, 2000.0, 2000.0), (3, 3, 3))
    out = aggregate(hm, cams, far, input_wh=SHELF_INPUT_WH)
    np.testing.assert_array_equal(np.asarray(out), 0.0)
    none = aggregate(hm, cams, SHELF_SPACE, input_wh=SHELF_INPUT_WH,
                           view_valid=jnp.zeros(5, bool))
    np.testing.assert_array_equal(np.asarray(none), 0.0)
    valid = np.array([True, False, True, True, False])
    some = aggregate(hm, cams, SHELF_SPACE, input_wh=SHELF_INPUT_WH,
                           view_valid=jnp.asarray(valid))
    np.testing.assert_allclose(np.asarray(some), ref_aggregate(hm, shelf, SHELF_SPACE,
                                                               SHELF_INPUT_WH, view_valid=valid),
                               atol=2e-4)


def test_nan_heatmaps_give_zero_not_nan(shelf, getkey):
    hm = np.array(random_heatmaps(getkey()))
    hm[0] = np.nan  # view 0 entirely NaN
    hm[2, 1, 70:90, 90:120] = np.nan  # a NaN patch in view 2
    out = np.asarray(aggregate(jnp.asarray(hm), stack_cameras(shelf), SHELF_SPACE,
                                     input_wh=SHELF_INPUT_WH))
    assert np.all(np.isfinite(out))
    expected = ref_aggregate(hm, shelf, SHELF_SPACE, SHELF_INPUT_WH)
    np.testing.assert_allclose(out, expected, atol=2e-4)
    # Voxels seen by view 0 are zeroed; others still carry values.
    assert np.mean(out == 0) > np.mean(ref_aggregate(np.nan_to_num(hm), shelf, SHELF_SPACE,
                                                     SHELF_INPUT_WH) == 0)
    assert out.max() > 0


def test_gradients_wrt_heatmaps(shelf, getkey):
    grid = VoxelGrid((450.0, -320.0, 800.0), (4000.0, 4000.0, 1500.0), (3, 3, 2))
    with jax.enable_x64(True):
        cams = stack_cameras(shelf)
        hm = random_heatmaps(getkey(), joints=1, wh=(25, 19)).astype(jnp.float64) * 0.8 + 0.1
        fn = jax.jit(lambda x: aggregate_views(x, cams, grid, input_wh=(100, 76)))
        check_grads(fn, (hm,), order=1, modes=["fwd", "rev"])
        assert float(jnp.abs(jax.jit(jax.grad(lambda x: jnp.sum(fn(x))))(hm)).sum()) > 0
        stopped = jax.jit(jax.grad(lambda x: jnp.sum(aggregate_views(
            x, cams, grid, input_wh=(100, 76), stop_gradient=True))))(hm)
        np.testing.assert_array_equal(np.asarray(stopped), 0.0)


def test_jit_equals_eager_and_vmap_over_center(shelf, getkey):
    hm = random_heatmaps(getkey())
    cams = stack_cameras(shelf)
    cube = VoxelGrid((0.0, 0.0, 0.0), (2000.0, 2000.0, 2000.0), (4, 4, 4))
    centers = jnp.array([[450.0, -320.0, 900.0], [-500.0, 700.0, 1000.0], [1200.0, 0.0, 800.0]])
    fn = lambda c: aggregate_views(hm, cams, cube, input_wh=SHELF_INPUT_WH,  # noqa: E731
                                   center_mm=c)
    batched = jax.jit(jax.vmap(fn))(centers)
    assert batched.shape == (3, 2, 4, 4, 4)
    eager = fn(centers[0])
    np.testing.assert_allclose(np.asarray(batched[0]), np.asarray(eager), atol=2e-5)
    for i in range(3):  # vmap == loop of references with static centres
        moved = cube.with_center(tuple(np.asarray(centers[i])))
        np.testing.assert_allclose(np.asarray(batched[i]),
                                   ref_aggregate(hm, shelf, moved, SHELF_INPUT_WH), atol=2e-4)


def test_cube_is_computed_apart_from_a_transposing_consumer(shelf, getkey):
    # The CPN's FFT front conv pads the cube channels-first; fused into that pad, XLA
    # redid every view's gathers once per joint (156 ms of a 890 ms Shelf frame).
    hm = random_heatmaps(getkey(), joints=17)
    cams = stack_cameras(shelf)
    grid = VoxelGrid((450.0, -320.0, 800.0), (8000.0, 8000.0, 2000.0), (16, 16, 8))

    def padded_channels_first(x):
        cube = aggregate_views(x, cams, grid, input_wh=SHELF_INPUT_WH, channels_last=True)
        return jnp.pad(jnp.moveaxis(cube, -1, 0), 2)  # [J+4, X+4, Y+4, Z+4]

    compiled = jax.jit(padded_channels_first).lower(hm).compile()
    computations = re.split(r"\n(?=\S)", compiled.as_text())
    gathering = [c for c in computations if " gather(" in c]
    assert gathering, "expected the bilinear sampling to compile to gathers"
    for computation in gathering:
        name = computation.split(None, 1)[0]
        assert " pad(" not in computation and " transpose(" not in computation, (
            f"{name} gathers from the heatmaps inside the consumer's pad/transpose")
    np.testing.assert_allclose(
        np.asarray(compiled(hm))[2:-2, 2:-2, 2:-2, 2:-2],
        ref_aggregate(hm, shelf, grid, SHELF_INPUT_WH), atol=2e-4)


def test_sample_heatmap_bilinear_matches_scipy(getkey):
    hm = jax.random.uniform(getkey(), (3, 6, 9))
    uv = jax.random.uniform(getkey(), (40, 2), minval=-1.5, maxval=10.0)
    got = jax.jit(sample_heatmap_bilinear)(hm, uv)
    assert got.shape == (40, 3)
    for j in range(3):
        # 'grid-constant' blends towards 0 across the border like grid_sample(padding='zeros').
        ref = scipy.ndimage.map_coordinates(np.asarray(hm[j], np.float64),
                                            [np.asarray(uv[:, 1]), np.asarray(uv[:, 0])],
                                            order=1, mode="grid-constant", cval=0.0)
        np.testing.assert_allclose(np.asarray(got[:, j]), ref, atol=1e-5)
    on_pixels = sample_heatmap_bilinear(hm, jnp.array([[0.0, 0.0], [8.0, 5.0], [3.0, 2.0]]))
    np.testing.assert_allclose(np.asarray(on_pixels), np.asarray(hm[:, [0, 5, 2], [0, 8, 3]]).T,
                               atol=1e-6)


def test_bad_inputs_raise(shelf):
    cams = stack_cameras(shelf)
    hm = jnp.zeros((5, 2, 152, 200))
    with pytest.raises(ValueError, match=r"\[V, J, H, W\]"):
        aggregate_views(hm[0], cams, SHELF_SPACE, input_wh=SHELF_INPUT_WH)
    with pytest.raises(ValueError, match="V=4"):
        aggregate_views(hm[:4], cams, SHELF_SPACE, input_wh=SHELF_INPUT_WH)
    with pytest.raises(ValueError, match="view_valid"):
        aggregate_views(hm, cams, SHELF_SPACE, input_wh=SHELF_INPUT_WH,
                        view_valid=jnp.ones(4, bool))
    with pytest.raises(ValueError, match="center_mm"):
        aggregate_views(hm, cams, SHELF_SPACE, input_wh=SHELF_INPUT_WH, center_mm=jnp.zeros(2))
    with pytest.raises(ValueError, match=r"\[N, 2\]"):
        sample_heatmap_bilinear(hm[0], jnp.zeros((3, 3)))
