"""Pose banks from real mocap / Panoptic: plausible humans, left/right, floor, subsampling."""

import pathlib

import numpy as np
import pytest

from vtp_jax.data import pose_sources
from vtp_jax.data.mocap import bvh
from vtp_jax.data.mocap import layouts
from vtp_jax.data.pose_bank import PoseBank


# One walking clip per layout: (kind, files relative to the data folder).
WALKS = {
    "cmu_asf": ("mocap/cmu_asfamc/02/02.asf", "mocap/cmu_asfamc/02/02_01.amc"),
    "cmu_cgspeed_bvh": ("mocap/cmu_bvh/cgspeed/16_11.bvh",),
    "cmu_scaled_bvh": ("mocap/cmu_bvh/scaled_131_01.bvh",),
    "iclone_rig": ("mocap/cmu_bvh/iclone_rig/007/007_04.bvh",),
    "bandai_namco": ("mocap/bandai_namco_bvh/dataset-1/data/dataset-1_walk_normal_001.bvh",),
}
FPS = {"cmu_asf": 120, "cmu_cgspeed_bvh": 120, "cmu_scaled_bvh": 120, "iclone_rig": 60,
       "bandai_namco": 30}

# "Start Walk Stop": steady forward walking in frames 555..730 (it steps backwards near 450).
STEADY_WALK = {"cmu_scaled_bvh": (555, 730)}


def _walk_bank(data_file, kind, **kwargs) -> PoseBank:
    paths = [data_file(p) for p in WALKS[kind]]
    if kind == "cmu_asf":
        return pose_sources.bank_from_asf_amc(*paths, **kwargs)
    return pose_sources.bank_from_bvh(paths[0], **kwargs)


def _length(poses, a, b):
    return np.median(np.linalg.norm(poses[:, a] - poses[:, b], axis=-1))


@pytest.mark.parametrize("kind", sorted(WALKS))
def test_walking_clip_is_a_plausible_upright_human(data_file, kind):
    bank = _walk_bank(data_file, kind, min_dist_mm=0.0)
    poses = bank.poses_mm.astype(np.float64)  # [F, 17, 3] every frame
    assert bank.vis.all() and bank.licences == (layouts.LAYOUTS[kind].licence,)
    # Standing height: head top ~ nose + 110 mm (layouts docstring); allow for it.
    height = np.median(poses[:, 0, 2]) + 110.0
    assert 1400.0 < height < 2000.0, height
    # The nose is the highest keypoint band; ankles the lowest; hips in between.
    assert np.median(poses[:, 0, 2] - poses[:, 11:13, 2].mean(axis=1)) > 400.0
    # Left/right symmetric limbs within 5 %.
    for left, right in (((5, 7), (6, 8)), ((7, 9), (8, 10)), ((11, 13), (12, 14)),
                        ((13, 15), (14, 16))):
        ratio = _length(poses, *left) / _length(poses, *right)
        assert abs(ratio - 1.0) < 0.05, (left, right, ratio)
    # Feet on the floor: the lower ankle is at ankle height (80 mm) in most frames.
    lower = poses[:, 15:17, 2].min(axis=1)
    assert np.median(np.abs(lower - pose_sources.ANKLE_HEIGHT_MM)) < 25.0
    assert lower.min() > 0.0
    # Left is the person's left: on walking frames (mid-hip speed > 0.5 m/s over +-0.25 s) the
    # left hip/shoulder/eye/ear lie on the side of z x v, v = horizontal walking direction.
    fps = FPS[kind]
    k = int(fps // 4)
    mid_hip = poses[:, 11:13].mean(axis=1)
    vel = (mid_hip[2 * k:] - mid_hip[:-2 * k]) * (fps / (2 * k))  # [F - 2k, 3] mm/s
    vel[:, 2] = 0.0
    walking = np.linalg.norm(vel, axis=-1) > 500.0
    if kind in STEADY_WALK:  # the clip also steps backwards while turning: use the walk only
        walking[np.arange(len(walking)) + k < STEADY_WALK[kind][0]] = False
        walking[np.arange(len(walking)) + k >= STEADY_WALK[kind][1]] = False
    assert walking.sum() > fps, walking.sum()  # at least a second of walking
    left_dir = np.cross([0.0, 0.0, 1.0], vel[walking])
    frames = poses[k:-k][walking]
    for l_id, r_id in ((11, 12), (5, 6), (1, 2), (3, 4)):
        side = np.einsum("fd,fd->f", frames[:, l_id] - frames[:, r_id], left_dir)
        assert (side > 0).mean() > 0.95, (kind, l_id, (side > 0).mean())
    # The face looks where the person walks: nose ahead of the ears.
    ahead = np.einsum("fd,fd->f", frames[:, 0] - frames[:, 3:5].mean(axis=1), vel[walking])
    assert (ahead > 0).mean() > 0.95


def test_face_rule_matches_iclone_eye_joints(data_file):
    path = data_file(WALKS["iclone_rig"][0])
    clip = bvh.load_bvh(path)
    lay = layouts.ICLONE_RIG
    names = lay.required + ("CC_Base_L_Eye", "CC_Base_R_Eye")
    pos = pose_sources.forward_kinematics_zup_mm(clip, names, 10.0)  # [F, J, 3]
    joints = dict(zip(names, np.moveaxis(pos, 1, 0)))
    coco = layouts.coco17_from_joints(joints, lay)
    rig_eyes = (joints["CC_Base_L_Eye"] + joints["CC_Base_R_Eye"]) / 2
    err = np.linalg.norm(coco[:, 1:3].mean(axis=1) - rig_eyes, axis=-1)
    assert np.median(err) < 50.0, np.median(err)


def test_face_keypoints_in_a_known_frame():
    # Person at the origin facing +y (z up): their left is -x.
    head = np.array([[0.0, 0.0, 1600.0]])
    neck = head - [0.0, 0.0, 100.0]
    l_sho, r_sho = np.array([[-200.0, 0, 1400]]), np.array([[200.0, 0, 1400]])
    l_hip, r_hip = np.array([[-100.0, 0, 900]]), np.array([[100.0, 0, 900]])
    face = layouts.face_keypoints(head, neck, l_sho, r_sho, l_hip, r_hip)[0]
    fwd, up, left = np.array([0, 1.0, 0]), np.array([0, 0, 1.0]), np.array([-1.0, 0, 0])
    expected = head[0] + layouts.FACE_OFFSETS_MM @ np.stack([fwd, up, left])
    np.testing.assert_allclose(face, expected, atol=1e-9)
    assert face[1, 0] < 0 < face[2, 0]  # left eye on the person's left (-x)


def test_subsample_matches_a_plain_loop():
    rng = np.random.default_rng(0)
    poses = np.cumsum(rng.normal(0, 8, (700, 17, 3)), axis=0)  # a random walk in mm
    vis = rng.random((700, 17)) > 0.1
    for min_dist in (0.0, 20.0, 50.0, 120.0):
        kept, last = [0], 0
        centred = poses - poses[:, 11:13].mean(axis=1, keepdims=True)
        for f in range(1, len(poses)):
            both = vis[f] & vis[last]
            d = np.linalg.norm(centred[f] - centred[last], axis=-1)
            if min_dist <= 0 or (both.any() and d[both].max() >= min_dist):
                kept.append(f)
                last = f
        got = pose_sources.subsample_indices(poses, vis, min_dist, chunk=64)
        np.testing.assert_array_equal(got, kept)


def test_floor_keeps_jumps_and_follows_terrain():
    fps = 30.0
    t = np.arange(300) / fps
    poses = np.zeros((300, 17, 3))
    poses[..., 2] = 1000.0  # the body
    ankle = 80.0 + 400.0 * ((t % 2.0) > 1.6) + 300.0 * (t > 5.0)  # 0.4 s jumps, a 300 mm step
    poses[:, 15:17, 2] = ankle[:, None] + 500.0  # the file's floor is 500 mm off
    out = pose_sources.normalise_floor(poses, np.ones((300, 17), bool), fps)
    # Flight phases keep their 400 mm; the 300 mm terrain step is followed within 1 s.
    lower = out[:, 15, 2]
    flight = (t % 2.0) > 1.6
    np.testing.assert_allclose(lower[~flight & ((t < 5.0) | (t > 6.1))], 80.0, atol=1e-9)
    np.testing.assert_allclose(lower[flight & ((t < 5.0) | (t > 6.1))], 480.0, atol=1e-9)
    np.testing.assert_allclose(out[:, 0, 2] - out[:, 15, 2], poses[:, 0, 2] - poses[:, 15, 2])


def test_yup_to_zup_is_a_proper_rotation():
    rot = pose_sources.yup_to_zup(np.eye(3)).T  # columns = images of the basis
    np.testing.assert_allclose(rot, [[1, 0, 0], [0, 0, -1], [0, 1, 0]])
    assert np.isclose(np.linalg.det(rot), 1.0)
    np.testing.assert_allclose(pose_sources.yup_to_zup(np.array([0.0, 1.0, 0.0])), [0, 0, 1])


def test_bank_round_trip(data_file, tmp_path):
    bank = _walk_bank(data_file, "bandai_namco")
    assert 20 < len(bank) < 195  # subsampled from 195 frames
    poses = bank.poses_mm
    step = np.linalg.norm(np.diff(poses - poses[:, 11:13].mean(1, keepdims=True), axis=0), axis=-1)
    assert (step.max(axis=1) >= 50.0 - 1e-3).all()
    path = tmp_path / "bank.npz"
    bank.save(path)
    back = PoseBank.load(path)
    np.testing.assert_array_equal(back.poses_mm, bank.poses_mm)
    np.testing.assert_array_equal(back.vis, bank.vis)
    assert back.sources == bank.sources and back.licences == (layouts.BANDAI_LICENCE,)


def test_wrong_unit_is_refused(data_file):
    path = data_file(WALKS["cmu_scaled_bvh"][0])
    with pytest.raises(pose_sources.PoseSourceError, match="scaled_131_01.*thigh length"):
        pose_sources.bank_from_bvh(path, metres_per_unit=0.01)
    with pytest.raises(pose_sources.PoseSourceError, match="unknown layout"):
        pose_sources.bank_from_bvh(path, layout="nope")


def test_voxelpose_pkl(data_file):
    from vtp_jax.data.safe_pickle import load_pickle

    path = data_file("voxelpose_fixtures/shelf/panoptic_training_pose.pkl")
    bank = pose_sources.bank_from_voxelpose_pkl(path)
    raw = load_pickle(path)
    np.testing.assert_allclose(bank.poses_mm, np.stack([r["pose"] for r in raw]), rtol=1e-6)
    assert bank.vis.all() and len(bank.sources) == 1


def test_panoptic_sequence(data_file):
    panoptic = pytest.importorskip("vtp_jax.data.panoptic")
    seq = data_file("panoptic/160906_band2")
    bank = pose_sources.bank_from_panoptic(seq, min_dist_mm=0.0, floor=False)
    assert len(bank) > 0 and all(s.startswith(str(seq)) for s in bank.sources)
    # Independent check against the reader's 15-joint conversion of the body joints.
    files = sorted(pathlib.Path(seq, "hdPose3d_stage1_coco19").glob("*.json"))
    joints19, _ = panoptic.read_panoptic_bodies(files[0])
    joints15, _ = panoptic.panoptic_to_world_mm(np.asarray(joints19))
    coco_body = np.asarray(panoptic.JOINTS19_TO_COCO17)[5:]
    first = bank.poses_mm[bank.source_id == 0][0]
    assert any(np.allclose(first[5:], j15[coco_body], atol=1e-3) for j15 in joints15)
    # z up and upright: nose above hips above ankles.
    p = bank.poses_mm
    assert (p[:, 0, 2] > p[:, 11, 2]).all() and (p[:, 11, 2] > p[:, 15, 2]).all()
    floored = pose_sources.bank_from_panoptic(seq, min_dist_mm=0.0)
    np.testing.assert_allclose(floored.poses_mm[:, 15:, 2].min(axis=1).min(),
                               pose_sources.ANKLE_HEIGHT_MM, atol=1.0)


@pytest.mark.slow
def test_full_walk_detects_every_file_and_builds(data_dir, tmp_path):
    from vtp_jax.data import pose_bank_cli

    mocap = data_dir / "mocap"
    for path in sorted(mocap.rglob("*.bvh")):
        kind = layouts.detect_layout(bvh.load_bvh(path).names, source=str(path)).name
        assert kind in layouts.BVH_LAYOUTS
    out, plot = tmp_path / "bank.npz", tmp_path / "summary.png"
    pose_bank_cli.main(["build", "--mocap-dir", str(mocap), "--out", str(out),
                        "--plot", str(plot)] + (["--panoptic", str(data_dir / "panoptic")]
                                                if (data_dir / "panoptic").is_dir() else []))
    bank = PoseBank.load(out)
    assert len(bank) > 10000 and plot.stat().st_size > 1000
    kinds = {s.split("/")[0] for s in bank.sources}
    assert {"cmu_bvh", "cmu_asfamc", "bandai_namco_bvh"} <= kinds
    heights = bank.poses_mm[:, 0, 2] + 110.0
    assert 1300 < np.median(heights) < 1900
