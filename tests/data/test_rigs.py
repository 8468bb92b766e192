"""Tests for vtp_jax.data.rigs: default rig, space presets, numpy projection twin."""

import jax
import numpy as np
import pytest

from vtp_jax.data import rigs
from vtp_jax.data.calibration import load_calibration
from vtp_jax.geometry.cameras import Camera, project_points, stack_cameras


def _shelf(data_file):
    path = data_file("calibration/calibration_shelf.json")
    return stack_cameras(list(load_calibration(path).values()))


def test_default_rig_sees_space_centre_in_all_cameras():
    cams = rigs.default_rig(4)
    assert np.asarray(cams.R).shape == (4, 3, 3)
    centre = np.array([[0.0, 0.0, 1000.0], [0.0, 0.0, 0.0], [0.0, 0.0, 1800.0]])
    uv, in_front = rigs.project_points_np(cams, centre)
    assert in_front.all()
    assert rigs.inside_image_np(cams, uv, margin_px=10).all()
    # The look-at point lands on the principal point.
    np.testing.assert_allclose(uv[:, 0], np.asarray(cams.c), atol=1e-3)


@pytest.mark.parametrize("num_cameras", [1, 3, 5])
def test_default_rig_geometry(num_cameras):
    cams = rigs.default_rig(num_cameras, height_mm=2600.0, image_wh=(960, 540))
    R = np.asarray(cams.R, np.float64)
    eye = np.broadcast_to(np.eye(3), R.shape)
    np.testing.assert_allclose(R @ np.swapaxes(R, 1, 2), eye, atol=1e-6)
    np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=1e-6)
    T = np.asarray(cams.T)
    np.testing.assert_allclose(T[:, 2], 2600.0)
    assert np.all(np.hypot(T[:, 0], T[:, 1]) > 4000.0)  # around, outside the 8 x 8 m space
    # Camera y axis (image down) points downwards in the world.
    assert np.all(R[:, 1, 2] < 0)
    np.testing.assert_array_equal(np.asarray(cams.image_wh), np.tile([960, 540], (num_cameras, 1)))


def test_default_rig_bad_input():
    with pytest.raises(rigs.RigError, match="num_cameras"):
        rigs.default_rig(0)
    with pytest.raises(rigs.RigError, match="look_at"):
        rigs.look_at([0, 0, 3000], [0, 0, 0])


def test_project_points_np_matches_project_points(data_file):
    shelf = _shelf(data_file)
    # Add distortion so every term of the formula is exercised.
    distorted = Camera(**{**vars(shelf), "k": np.tile([[-0.2, 0.05, -0.01]], (5, 1)).astype(
        np.float32), "p": np.tile([[0.001, -0.002]], (5, 1)).astype(np.float32)})
    pts = np.random.default_rng(0).uniform([-2000, -2000, 0], [2000, 2000, 2000], (7, 3))
    for cams in (shelf, distorted):
        uv, in_front = rigs.project_points_np(cams, pts)
        # Per point and per view: project_points broadcasts [N, 3] against T [3], which
        # rank_promotion="raise" rejects.
        per_point = jax.vmap(project_points, in_axes=(None, 0))
        uv_j, front_j = jax.vmap(per_point, in_axes=(0, None))(cams, pts.astype(np.float32))
        np.testing.assert_allclose(uv, np.asarray(uv_j), rtol=1e-4, atol=0.05)
        np.testing.assert_array_equal(in_front, np.asarray(front_j))
    uv, _ = rigs.project_points_np(shelf, pts.reshape(7, 1, 3))
    assert uv.shape == (5, 7, 1, 2)
    with pytest.raises(rigs.RigError, match="points"):
        rigs.project_points_np(shelf, pts[:, :2])


def test_space_presets_match_protocols():
    np.testing.assert_allclose(rigs.SHELF_SPACE.pitch_mm, (101.27, 101.27, 105.26), atol=0.01)
    np.testing.assert_allclose(rigs.CAMPUS_SPACE.pitch_mm, (151.90, 151.90, 105.26), atol=0.01)
    assert rigs.SHELF_SPACE.center_mm == (450.0, -320.0, 800.0)
    assert rigs.CAMPUS_SPACE.center_mm == (3000.0, 4500.0, 1000.0)
    assert rigs.PANOPTIC_SPACE.center_mm == (0.0, -500.0, 800.0)
    for grid in (rigs.SHELF_SPACE, rigs.CAMPUS_SPACE, rigs.PANOPTIC_SPACE):
        assert grid.shape == (80, 80, 20)


def test_space_for_default_rig_is_seen_by_two_views():
    cams = rigs.default_rig(4)
    space = rigs.space_for_rig(cams)
    assert space.size_mm[2] == 2000.0 and space.center_mm[2] == 1000.0
    lo = np.asarray(space.center_mm[:2]) - np.asarray(space.size_mm[:2]) / 2
    hi = np.asarray(space.center_mm[:2]) + np.asarray(space.size_mm[:2]) / 2
    # It covers most of the 8 x 8 m floor, around the centre.
    assert np.all(lo < -3000) and np.all(hi > 3000)
    # Floor points near the centre are seen by >= 2 views; a far point is outside.
    pts = np.array([[0.0, 0.0, 0.0], [2500.0, -2500.0, 0.0], [-2500.0, 1000.0, 0.0]])
    uv, front = rigs.project_points_np(cams, pts)
    assert np.all((front & rigs.inside_image_np(cams, uv)).sum(axis=0) >= 2)


def test_space_for_shelf_rig_contains_shelf_box(data_file):
    space = rigs.space_for_rig(_shelf(data_file))
    lo = np.asarray(space.center_mm[:2]) - np.asarray(space.size_mm[:2]) / 2
    hi = np.asarray(space.center_mm[:2]) + np.asarray(space.size_mm[:2]) / 2
    assert np.all(lo <= [-1000, -1600]) and np.all(hi >= [2000, 1600])
    with pytest.raises(rigs.RigError, match="min_views"):
        rigs.space_for_rig(_shelf(data_file), min_views=6)
