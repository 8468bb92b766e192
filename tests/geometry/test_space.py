"""Tests for vtp_jax.geometry.space: capture-space estimation and grids for a space."""

import numpy as np
import pytest

from vtp_jax.data.calibration import load_calibration
from vtp_jax.data.rigs import CAMPUS_SPACE, SHELF_SPACE, default_rig, project_points_np
from vtp_jax.geometry.space import (SpaceError, adapt_grid, as_stacked_cameras,
                                    estimate_capture_space, grid_for_space, visible)
from vtp_jax.geometry.voxels import VoxelGrid


# The estimate is a coverage heuristic; the reference boxes were set by hand.
CENTRE_TOL_MM = 1500.0


def _load(data_file, name):
    return load_calibration(data_file(f"calibration/calibration_{name}.json"))


@pytest.mark.parametrize("name,reference", [("shelf", SHELF_SPACE), ("campus", CAMPUS_SPACE)])
def test_estimate_matches_reference_space(data_file, name, reference):
    center, size = estimate_capture_space(_load(data_file, name))
    ref = np.asarray(reference.center_mm)
    lo, hi = np.asarray(center) - np.asarray(size) / 2, np.asarray(center) + np.asarray(size) / 2
    assert np.all(lo[:2] < ref[:2]) and np.all(ref[:2] < hi[:2]), (center, size)
    assert np.linalg.norm(np.asarray(center[:2]) - ref[:2]) < CENTRE_TOL_MM, center
    assert all(6000.0 <= s <= 16000.0 for s in size[:2]), size
    assert center[2] == 1000.0 and size[2] == 2000.0


def test_estimate_builtin_rig_is_centred_and_covers_design_space():
    cams = default_rig(4, space_size_mm=(8000.0, 8000.0), center_mm=(500.0, -300.0))
    center, size = estimate_capture_space(cams)
    np.testing.assert_allclose(center[:2], (500.0, -300.0), atol=150.0)
    assert all(8000.0 <= s <= 16000.0 for s in size[:2]), size
    # More required views -> a smaller (nested) region.
    c4, s4 = estimate_capture_space(cams, min_views=4)
    assert all(a <= b + 1e-6 for a, b in zip(s4[:2], size[:2]))
    assert s4[0] >= 4000.0


def test_estimate_accepts_dict_and_stacked_and_margin(data_file):
    cams = _load(data_file, "campus")
    stacked, names = as_stacked_cameras(cams)
    assert names == list(cams)
    c1, s1 = estimate_capture_space(cams)
    c2, s2 = estimate_capture_space(stacked, margin_mm=250.0, floor_z_mm=-100.0,
                                    height_mm=2400.0)
    np.testing.assert_allclose(c2[:2], c1[:2], atol=1e-6)
    np.testing.assert_allclose(np.asarray(s2[:2]) - np.asarray(s1[:2]), 500.0, atol=1e-6)
    assert c2[2] == pytest.approx(1100.0) and s2[2] == 2400.0


def test_estimate_with_voxel_gives_exact_pitch_grid():
    cams = default_rig(4)
    center, size = estimate_capture_space(cams, voxel_mm=125.0)
    grid = grid_for_space(center, size, 125.0)
    np.testing.assert_allclose(grid.pitch_mm[:2], 125.0, rtol=1e-9)
    assert all(n % 4 == 0 for n in grid.shape)


def test_visible_matches_numpy_reference(data_file):
    cams = _load(data_file, "shelf")
    stacked, _ = as_stacked_cameras(cams)
    rng = np.random.default_rng(0)
    pts = rng.uniform([-6000, -6000, -500], [6000, 6000, 3000], (2000, 3))
    got = visible(stacked, pts)  # [V, N]
    uv, in_front = project_points_np(stacked, pts)
    wh = stacked.image_wh[:, None, :]
    expect = in_front & np.all((uv >= 0) & (uv < wh), axis=-1)
    # Float32 vs float64 pixels: allow disagreement only within 0.01 px of an edge.
    edge = np.min(np.abs(np.concatenate([uv, uv - wh], -1)), axis=-1) < 1e-2
    assert np.all((got == expect) | edge)
    assert 0.05 < expect.mean() < 0.95


def test_visible_rejects_points_folded_in_by_distortion():
    cam = default_rig(1)
    # Strong barrel distortion: the polynomial turns over and maps far-off-axis points back in.
    cam = type(cam)(**{**cam.__dict__, "k": np.array([[-0.5, 0.0, 0.0]], np.float32)})
    forward = np.asarray(cam.R)[0, 2]
    side = np.asarray(cam.R)[0, 0]
    # x = sqrt(2) (55 deg off axis, the half field of view is 27 deg): x (1 - 0.5 x^2) = 0.
    far_off_axis = np.asarray(cam.T)[0] + 1000.0 * forward + 1414.2 * side
    uv, in_front = project_points_np(cam, far_off_axis[None])
    assert in_front[0, 0] and 0 <= uv[0, 0, 0] < 1032 and 0 <= uv[0, 0, 1] < 776  # folded in
    assert not visible(cam, far_off_axis[None])[0, 0]


@pytest.mark.parametrize("size,voxel,shape", [
    ((8000.0, 8000.0, 2000.0), 100.0, (80, 80, 20)),
    ((12000.0, 12000.0, 2000.0), (150.0, 150.0, 100.0), (80, 80, 20)),
    ((2000.0, 2000.0, 2000.0), 200.0 / 3.0, (32, 32, 32)),
])
def test_grid_for_space_reference_shapes(size, voxel, shape):
    grid = grid_for_space((1.0, 2.0, 3.0), size, voxel)
    assert grid.shape == shape
    assert grid.size_mm == size and grid.center_mm == (1.0, 2.0, 3.0)


def test_grid_for_space_divisibility_and_pitch():
    for s in np.linspace(1000.0, 15000.0, 29):
        grid = grid_for_space((0, 0, 0), (s, s / 2, 2000.0), 110.0, divisible_by=8)
        assert all(n % 8 == 0 for n in grid.shape)
        # Rounding N to a multiple of 8 moves the pitch by at most 4 steps out of N - 1.
        for p, n in zip(grid.pitch_mm, grid.shape):
            assert abs(p - 110.0) <= 110.0 * 4.5 / (n - 1) + 1e-9


def test_adapt_grid_keeps_trained_pitch():
    grid, warning = adapt_grid(SHELF_SPACE, (100.0, 200.0, 900.0), (10000.0, 6000.0, 2200.0))
    assert warning is None
    np.testing.assert_allclose(grid.pitch_mm, SHELF_SPACE.pitch_mm, rtol=1e-9)
    assert all(n % 4 == 0 for n in grid.shape)
    assert all(g >= s - 1e-6 for g, s in zip(grid.size_mm, (10000.0, 6000.0, 2200.0)))
    assert all(g < s + 4 * p for g, s, p in zip(grid.size_mm, (10000.0, 6000.0, 2200.0),
                                                 grid.pitch_mm))
    assert grid.center_mm == (100.0, 200.0, 900.0)
    same, warning = adapt_grid(SHELF_SPACE, SHELF_SPACE.center_mm, SHELF_SPACE.size_mm)
    assert warning is None and same.shape == SHELF_SPACE.shape


def test_adapt_grid_warns_when_trained_pitch_does_not_fit():
    grid, warning = adapt_grid(SHELF_SPACE, (0, 0, 1000), (60000.0, 60000.0, 2000.0),
                               max_voxels=500_000)
    assert warning is not None and "pitch" in warning and "retrain" in warning
    assert grid.num_voxels <= 500_000
    assert grid.pitch_mm[0] > SHELF_SPACE.pitch_mm[0]


def test_bad_inputs_raise():
    cams = default_rig(3)
    with pytest.raises(SpaceError, match="min_views"):
        estimate_capture_space(cams, min_views=4)
    with pytest.raises(SpaceError, match="height_mm"):
        estimate_capture_space(cams, height_mm=-1.0)
    metres = type(cams)(**{**cams.__dict__, "T": np.asarray(cams.T) / 1000.0})
    with pytest.raises(SpaceError, match="no floor point"):
        estimate_capture_space(metres)
    with pytest.raises(SpaceError, match="voxel_mm"):
        grid_for_space((0, 0, 0), (1000, 1000, 1000), 0.0)
    with pytest.raises(SpaceError, match="size_mm"):
        adapt_grid(SHELF_SPACE, (0, 0, 0), (1000, -1, 1000))
    with pytest.raises(SpaceError, match="cameras"):
        estimate_capture_space([1, 2])
    assert isinstance(grid_for_space((0, 0, 0), (1000, 1000, 1000), 100), VoxelGrid)
