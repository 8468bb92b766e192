"""Tests for vtp_jax.data.procedural_poses: anthropometry, feet on floor, determinism."""

import numpy as np
import pytest

from vtp_jax.data import procedural_poses as pp
from vtp_jax.data.pose_bank import PoseBank


def _length(poses, a, b):
    return np.linalg.norm(poses[:, a] - poses[:, b], axis=-1)


def test_bank_fields_and_determinism():
    bank = pp.procedural_pose_bank(300, seed=3)
    assert isinstance(bank, PoseBank) and len(bank) == 300
    assert bank.poses_mm.shape == (300, 17, 3) and bank.poses_mm.dtype == np.float32
    assert bank.vis.all()
    assert bank.sources == ("procedural",) and bank.licences == ("MIT (vtp-jax)",)
    np.testing.assert_array_equal(bank.poses_mm, pp.procedural_pose_bank(300, seed=3).poses_mm)
    assert not np.array_equal(bank.poses_mm, pp.procedural_pose_bank(300, seed=4).poses_mm)


def test_anthropometric_segment_lengths():
    poses, height = pp.sample_procedural_poses(np.random.default_rng(0), 2000)
    assert height.min() >= 1500 and height.max() <= 1950
    for (a, b), ratio in [((7, 5), 0.186), ((8, 6), 0.186), ((9, 7), 0.146), ((10, 8), 0.146),
                          ((13, 11), 0.245), ((14, 12), 0.245), ((15, 13), 0.246),
                          ((16, 14), 0.246)]:
        np.testing.assert_allclose(_length(poses, a, b) / height, ratio, rtol=1e-6)
    np.testing.assert_allclose(_length(poses, 5, 6) / height, 0.18, rtol=1e-6)
    np.testing.assert_allclose(_length(poses, 11, 12) / height, 0.116, rtol=1e-6)


def test_feet_on_floor_z_up_and_sides():
    poses, height = pp.sample_procedural_poses(np.random.default_rng(1), 2000)
    lowest = poses[:, 15:17, 2].min(axis=1)
    np.testing.assert_allclose(lowest, 0.039 * height, rtol=1e-6)
    assert np.all(poses[..., 2] >= 0.039 * height[:, None] - 1e-6)
    # Heads are up: the nose is above the hips, roughly at 0.9 H.
    assert np.all(poses[:, 0, 2] > poses[:, 11, 2] + 400)
    assert np.all(np.abs(poses[:, 0, 2] / height - 0.9) < 0.06)
    # Facing +x with left = +y: left shoulder/hip/ear at +y, mid-hip at the xy origin.
    for left, right in [(3, 4), (5, 6), (11, 12)]:
        assert np.all(poses[:, left, 1] > poses[:, right, 1])
    np.testing.assert_allclose(poses[:, [11, 12], :2].mean(axis=1), 0.0, atol=1e-6)
    assert np.all(poses[:, 0, 0] > poses[:, 3:5, 0].mean(axis=1))  # the nose is in front


def test_families_are_present():
    rng = np.random.default_rng(2)
    walking, _ = pp.sample_procedural_poses(rng, 500, family_probs=(0.0, 1.0, 0.0))
    standing, _ = pp.sample_procedural_poses(rng, 500, family_probs=(1.0, 0.0, 0.0))
    raising, _ = pp.sample_procedural_poses(rng, 500, family_probs=(0.0, 0.0, 1.0))
    step = lambda p: np.abs(p[:, 15, 0] - p[:, 16, 0])  # noqa: E731  ankle separation along x
    assert np.median(step(walking)) > 2 * np.median(step(standing))
    wrist_above_shoulder = lambda p: np.any(p[:, 9:11, 2] > p[:, 5:7, 2], axis=1)  # noqa: E731
    assert wrist_above_shoulder(raising).mean() > 0.5
    assert wrist_above_shoulder(standing).mean() == 0.0


def test_bad_input():
    with pytest.raises(pp.ProceduralPoseError, match="family_probs"):
        pp.sample_procedural_poses(np.random.default_rng(0), 3, family_probs=(0.5, 0.6, 0.0))
    with pytest.raises(pp.ProceduralPoseError, match="num_poses"):
        pp.sample_procedural_poses(np.random.default_rng(0), -1)
