"""Tests for vtp_jax.data.body_shape: the per-person torso / neck / leg / height scales."""

import dataclasses

import numpy as np
import pytest

from vtp_jax.data import rigs, synthetic
from vtp_jax.data.body_shape import BodyShape, BodyShapeError, reshape_bodies
from vtp_jax.data.procedural_poses import procedural_pose_bank

BANK = procedural_pose_bank(50, seed=3)
HIPS, SHOULDERS, FACE, ANKLES = [11, 12], [5, 6], [0, 1, 2, 3, 4], [15, 16]


def _mid(joints, ids):
    return joints[:, ids].mean(axis=1)


def _factors(n, height=1.0, torso=1.0, neck=1.0, leg=1.0):
    return np.tile([height, torso, neck, leg], (n, 1)).astype(np.float64)


def test_unit_factors_change_nothing_and_input_is_not_modified():
    poses = BANK.poses_mm[:7].astype(np.float64)
    before = poses.copy()
    np.testing.assert_allclose(reshape_bodies(poses, _factors(7)), poses, atol=1e-9)
    reshape_bodies(poses, _factors(7, 1.1, 1.3, 1.5, 0.9))
    np.testing.assert_array_equal(poses, before)


def test_torso_scales_the_hip_to_shoulder_vector_and_moves_the_arms_rigidly():
    poses = BANK.poses_mm[:5].astype(np.float64)
    out = reshape_bodies(poses, _factors(5, torso=1.4))
    np.testing.assert_allclose(_mid(out, SHOULDERS) - _mid(out, HIPS),
                               1.4 * (_mid(poses, SHOULDERS) - _mid(poses, HIPS)), atol=1e-9)
    # Arms and face keep their shape relative to the shoulders; hips and legs stay.
    for j in range(11):
        np.testing.assert_allclose(out[:, j] - out[:, 5], poses[:, j] - poses[:, 5], atol=1e-9)
    np.testing.assert_allclose(out[:, 11:], poses[:, 11:], atol=1e-9)


def test_neck_scales_the_shoulder_to_face_vector():
    poses = BANK.poses_mm[:5].astype(np.float64)
    out = reshape_bodies(poses, _factors(5, neck=2.0))
    np.testing.assert_allclose(_mid(out, FACE) - _mid(out, SHOULDERS),
                               2.0 * (_mid(poses, FACE) - _mid(poses, SHOULDERS)), atol=1e-9)
    np.testing.assert_allclose(out[:, 5:], poses[:, 5:], atol=1e-9)  # only the face moves
    # The face keeps its own shape (a translation).
    np.testing.assert_allclose(out[:, FACE] - out[:, [0]], poses[:, FACE] - poses[:, [0]],
                               atol=1e-9)


def test_legs_scale_about_the_mid_hip_with_feet_kept_on_the_floor():
    poses = BANK.poses_mm[:5].astype(np.float64)
    out = reshape_bodies(poses, _factors(5, leg=1.2))
    floor = poses[:, ANKLES, 2].min(axis=1)
    np.testing.assert_allclose(out[:, ANKLES, 2].min(axis=1), floor, atol=1e-9)
    # Knee-to-ankle vectors scale by 1.2; the body above the legs is lifted rigidly.
    np.testing.assert_allclose(out[:, 15] - out[:, 13], 1.2 * (poses[:, 15] - poses[:, 13]),
                               atol=1e-9)
    lift = out[:, :13] - poses[:, :13]
    np.testing.assert_allclose(lift, np.broadcast_to(lift[:, :1], lift.shape), atol=1e-9)
    assert np.all(lift[:, 0, 2] > 0) and np.allclose(lift[:, 0, :2], 0)


def test_height_scales_every_distance_about_the_floor_point():
    poses = BANK.poses_mm[:5].astype(np.float64)
    out = reshape_bodies(poses, _factors(5, height=1.15))
    d_old = np.linalg.norm(poses[:, :, None] - poses[:, None], axis=-1)
    d_new = np.linalg.norm(out[:, :, None] - out[:, None], axis=-1)
    np.testing.assert_allclose(d_new, 1.15 * d_old, atol=1e-6)
    np.testing.assert_allclose(_mid(out, HIPS)[:, :2], _mid(poses, HIPS)[:, :2], atol=1e-9)
    np.testing.assert_allclose(out[:, ANKLES, 2].min(1), poses[:, ANKLES, 2].min(1), atol=1e-9)


def test_sampling_is_seeded_and_within_the_ranges():
    shape = BodyShape(height_scale=(0.9, 1.1), torso_scale=(1.0, 1.5), neck_scale=(1.0, 2.0),
                      leg_scale=(0.8, 1.2))
    a = shape.sample(np.random.default_rng(1), 400)
    np.testing.assert_array_equal(a, shape.sample(np.random.default_rng(1), 400))
    lo, hi = np.array([0.9, 1.0, 1.0, 0.8]), np.array([1.1, 1.5, 2.0, 1.2])
    assert a.shape == (400, 4) and np.all(a >= lo) and np.all(a <= hi)
    assert np.all(a.max(0) - a.min(0) > 0.8 * (hi - lo))  # the ranges are used


def test_bad_ranges_and_shapes_fail_with_the_field_named():
    with pytest.raises(BodyShapeError, match="torso_scale"):
        BodyShape(torso_scale=(1.5, 1.0))
    with pytest.raises(BodyShapeError, match="height_scale"):
        BodyShape(height_scale=(0.0, 1.0))
    with pytest.raises(BodyShapeError, match=r"\[n, 17, 3\]"):
        reshape_bodies(np.zeros((2, 15, 3)), _factors(2))
    with pytest.raises(BodyShapeError, match="factors"):
        reshape_bodies(np.zeros((2, 17, 3)), np.ones((2, 3)))


def test_scene_with_the_augmentation_off_is_unchanged_and_on_reshapes_people(data_file):
    from vtp_jax.data.calibration import load_calibration
    from vtp_jax.geometry.cameras import stack_cameras

    cams = stack_cameras(list(load_calibration(
        data_file("calibration/calibration_shelf.json")).values()))
    base = dataclasses.replace(synthetic.SHELF_SCENE, num_people=(1, 1))
    shaped = dataclasses.replace(base, body_shape=BodyShape(torso_scale=(1.5, 1.5),
                                                            height_scale=(1, 1),
                                                            neck_scale=(1, 1),
                                                            leg_scale=(1, 1)))
    rng = np.random.default_rng((0, 0))
    plain, _ = synthetic.sample_scene(rng, BANK, cams, base, rigs.SHELF_SPACE)
    # Off: the pose is the bank pose (heights kept exactly).
    rng = np.random.default_rng((0, 0))
    rng.integers(1, 2)
    original = BANK.poses_mm[rng.integers(0, len(BANK), 1)][0].astype(np.float64)
    np.testing.assert_allclose(plain[0, :, 2], original[:, 2])
    rng = np.random.default_rng((0, 0))
    out, _ = synthetic.sample_scene(rng, BANK, cams, shaped, rigs.SHELF_SPACE)
    torso = lambda p: p[0, SHOULDERS, 2].mean() - p[0, HIPS, 2].mean()  # noqa: E731
    np.testing.assert_allclose(torso(out), 1.5 * torso(original[None]), rtol=1e-6)
    np.testing.assert_allclose(out[0, 11:, 2], original[11:, 2])  # hips and legs unchanged
