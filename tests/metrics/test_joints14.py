"""Tests for the COCO-17 -> 14-joint conversion and the Shelf/Campus part tables."""

import numpy as np
import pytest
import scipy.io

from vtp_jax.metrics import joints14
from vtp_jax.metrics.joints14 import MetricsInputError, coco17_to_joints14


def _head_pose():
    """A COCO-17 pose whose head points give round numbers (mm)."""
    coco = np.zeros((17, 3))
    coco[5] = (200.0, 0.0, 1500.0)  # left shoulder
    coco[6] = (-200.0, 0.0, 1500.0)  # right shoulder -> m = (0, 0, 1500)
    coco[0] = (0.0, 100.0, 1600.0)  # nose n
    coco[3] = (80.0, 0.0, 1650.0)  # left ear
    coco[4] = (-80.0, 0.0, 1650.0)  # right ear -> hc = (0, 0, 1650)
    return coco


def test_campus_head_rule_by_hand():
    out = coco17_to_joints14(_head_pose(), dataset="campus")
    # hb = (m + hc) / 2 = (0, 0, 1575); ht = 2 hc - hb = (0, 0, 1725).
    np.testing.assert_allclose(out[12], [0.0, 0.0, 1575.0])
    np.testing.assert_allclose(out[13], [0.0, 0.0, 1725.0])


def test_shelf_head_rule_by_hand():
    out = coco17_to_joints14(_head_pose(), dataset="shelf")
    # n - m = (0, 100, 100); t0 = m + (0, 75, 150) = (0, 75, 1650); b0 = m + (0, 50, 50).
    # j13 = 0.75 (0, 75, 1650) + 0.25 (0, 0, 1725) = (0, 56.25, 1668.75)
    # j12 = 0.75 (0, 50, 1550) + 0.25 (0, 0, 1575) = (0, 37.5, 1556.25)
    np.testing.assert_allclose(out[13], [0.0, 56.25, 1668.75])
    np.testing.assert_allclose(out[12], [0.0, 37.5, 1556.25])
    # alpha_head = 1 keeps only the nose estimate, 0 gives the Campus rule.
    np.testing.assert_allclose(
        coco17_to_joints14(_head_pose(), "shelf", alpha_head=1.0)[12:], [[0, 50, 1550],
                                                                         [0, 75, 1650]])
    np.testing.assert_allclose(coco17_to_joints14(_head_pose(), "shelf", alpha_head=0.0),
                               coco17_to_joints14(_head_pose(), "campus"))


def _loop_reference(coco, dataset, alpha_head=0.75):
    """A per-joint re-derivation of section 5.2 for a single [17, 3] pose."""
    out = np.zeros((14, 3))
    for j14, j17 in enumerate([16, 14, 12, 11, 13, 15, 10, 8, 6, 5, 7, 9]):
        out[j14] = coco[j17]
    m = (coco[5] + coco[6]) / 2
    hc = (coco[3] + coco[4]) / 2
    hb = (m + hc) / 2
    ht = hb + 2 * (hc - hb)
    if dataset == "campus":
        out[12], out[13] = hb, ht
    else:
        n = coco[0]
        t0 = np.array([m[d] + (n[d] - m[d]) * (0.75, 0.75, 1.5)[d] for d in range(3)])
        b0 = m + (n - m) * 0.5
        out[13] = t0 * alpha_head + ht * (1 - alpha_head)
        out[12] = b0 * alpha_head + hb * (1 - alpha_head)
    return out


@pytest.mark.parametrize("dataset", ["shelf", "campus"])
def test_matches_loop_reference_with_leading_axes(dataset):
    rng = np.random.default_rng(0)
    coco = rng.normal(scale=500.0, size=(2, 3, 17, 3))
    out = coco17_to_joints14(coco, dataset=dataset, alpha_head=0.6)
    assert out.shape == (2, 3, 14, 3)
    for i in range(2):
        for j in range(3):
            np.testing.assert_allclose(out[i, j], _loop_reference(coco[i, j], dataset, 0.6),
                                       rtol=1e-12, atol=1e-9)


def _load_actors(path):
    """actorsGT.mat actor3D -> list over actors of list over frames of [14, 3] m or None."""
    cells = scipy.io.loadmat(path)["actor3D"]  # [1, A] of [F, 1] cells
    actors = []
    for a in range(cells.shape[1]):
        frames = cells[0, a]
        actors.append([None if frames[f, 0].size == 0 else np.asarray(frames[f, 0], float)
                       for f in range(frames.shape[0])])
    return actors


@pytest.mark.parametrize("dataset", ["shelf", "campus"])
def test_gt_consistent_coco_pose_gives_body_joints_back(data_file, dataset):
    actors = _load_actors(data_file(f"voxelpose_fixtures/{dataset}/actorsGT.mat"))
    poses = np.stack([p for frames in actors for p in frames if p is not None]) * 1000.0
    assert poses.shape[1:] == (14, 3) and len(poses) >= 3
    rng = np.random.default_rng(1)
    coco = rng.normal(scale=300.0, size=(len(poses), 17, 3))  # face points arbitrary
    coco[:, list(joints14.COCO17_TO_JOINTS14)] = poses[:, :12]
    out = coco17_to_joints14(coco, dataset=dataset)
    np.testing.assert_array_equal(out[:, :12], poses[:, :12])
    # The head joints are a heuristic: they differ from GT for the arbitrary face points.
    assert not np.allclose(out[:, 12:], poses[:, 12:])


def test_part_tables_are_consistent():
    assert len(joints14.JOINTS14_NAMES) == 14
    assert len(joints14.LIMBS) == 9 and joints14.NUM_PARTS == 10
    assert len(joints14.PART_NAMES) == 10
    parts = sorted(p for group in joints14.BONE_GROUPS.values() for p in group)
    assert parts == list(range(10))  # every part in exactly one group
    # Upper arms are elbow-shoulder, lower arms wrist-elbow (section 5.1).
    names = joints14.JOINTS14_NAMES
    for p in joints14.BONE_GROUPS["Upper arms"]:
        assert {names[j].split("_")[1] for j in joints14.LIMBS[p]} == {"elbow", "shoulder"}
    for p in joints14.BONE_GROUPS["Lower arms"]:
        assert {names[j].split("_")[1] for j in joints14.LIMBS[p]} == {"wrist", "elbow"}
    assert joints14.LIMBS[joints14.BONE_GROUPS["Head"][0]] == (12, 13)


def test_bad_inputs_raise():
    with pytest.raises(MetricsInputError, match=r"poses expected \[\.\.\., 17, 3\]"):
        coco17_to_joints14(np.zeros((15, 3)))
    with pytest.raises(MetricsInputError, match="dataset must be one of"):
        coco17_to_joints14(np.zeros((17, 3)), dataset="panoptic")


@pytest.mark.parametrize("dataset", ["shelf", "campus"])
def test_joints14_to_coco17_places_a_plausible_face_on_real_gt(data_file, dataset):
    actors = _load_actors(data_file(f"voxelpose_fixtures/{dataset}/actorsGT.mat"))
    poses = np.stack([p for frames in actors for p in frames if p is not None]) * 1000.0
    coco = joints14.joints14_to_coco17(poses[None])[0]  # leading axes are kept
    assert coco.shape == (len(poses), 17, 3) and coco.dtype == np.float32
    np.testing.assert_allclose(coco17_to_joints14(coco, dataset)[:, :12], poses[:, :12],
                               atol=1e-3)
    bottom, top = poses[:, 12], poses[:, 13]
    up = (top - bottom) / np.linalg.norm(top - bottom, axis=-1, keepdims=True)
    pivot = top - 120.0 * up
    ears = coco[:, 3:5]
    np.testing.assert_allclose(np.linalg.norm(ears[:, 0] - ears[:, 1], axis=-1), 144.0,
                               rtol=1e-4)  # head breadth of the face model
    np.testing.assert_allclose(ears.mean(axis=1), pivot + 25.0 * up, atol=1e-2)
    # The person's left ear is on the side of the left shoulder (joint 9 vs 8).
    lateral = poses[:, 9] - poses[:, 8]
    assert np.all(np.sum((ears[:, 0] - ears[:, 1]) * lateral, axis=-1) > 0)
    # The nose is in front: on the side the face points to, off the up axis.
    assert np.all(np.linalg.norm(np.cross(coco[:, 0] - pivot, up), axis=-1) > 90.0)


def test_joints14_to_coco17_bad_shape():
    with pytest.raises(MetricsInputError, match=r"\[\.\.\., 14, 3\].*\(2, 15, 3\)"):
        joints14.joints14_to_coco17(np.zeros((2, 15, 3)))
