"""Tests for the CMU Panoptic reader (vtp_jax.data.panoptic)."""

import json

import numpy as np
import pytest

from vtp_jax.data import panoptic as pn


SEQ = "panoptic/160906_band1"
FRAME = f"{SEQ}/hdPose3d_stage1_coco19/body3DScene_00000168.json"


def _reference_convert(joints19):
    """Loop reference of PROTOCOLS 1.2: (x, y, z) cm -> (x, z, -y) * 10 mm, root-visible only."""
    poses, vis = [], []
    for body in joints19:
        if not body[2, 3] > 0.1:
            continue
        poses.append([[x * 10, z * 10, -y * 10] for x, y, z, _ in body[:15]])
        vis.append([c > 0.1 for c in body[:15, 3]])
    return np.asarray(poses).reshape(-1, 15, 3), np.asarray(vis, bool).reshape(-1, 15)


def test_read_bodies_real(data_file):
    path = data_file(FRAME)
    joints19, ids = pn.read_panoptic_bodies(path)
    raw = json.loads(path.read_text())["bodies"]
    assert joints19.shape == (3, 19, 4)
    np.testing.assert_array_equal(ids, [b["id"] for b in raw])
    for i, body in enumerate(raw):
        np.testing.assert_array_equal(joints19[i].reshape(-1), body["joints19"])


def test_convert_real_against_loop_reference(data_file):
    joints19, _ = pn.read_panoptic_bodies(data_file(FRAME))
    joints_mm, vis = pn.panoptic_to_world_mm(joints19)
    expected, expected_vis = _reference_convert(joints19)
    assert joints_mm.dtype == np.float32 and vis.dtype == bool
    np.testing.assert_allclose(joints_mm, expected, rtol=1e-6, atol=1e-3)
    np.testing.assert_array_equal(vis, expected_vis)
    # Body 0 has joint 8 (l_ankle) unreconstructed (confidence -1).
    assert not vis[0, 8] and vis[0].sum() == 14
    # z is up: the (seated) musicians' noses are well above their ankles.
    ankles = np.where(vis[:, [8, 14]], joints_mm[:, [8, 14], 2], np.inf).min(1)
    assert (joints_mm[:, 1, 2] - ankles > 500).all()
    assert (np.abs(ankles) < 300).all()  # the floor is z ~ 0


def test_keep_bodies_drops_rootless():
    rng = np.random.default_rng(0)
    joints19 = np.concatenate([rng.uniform(-100, 100, (4, 19, 3)),
                               rng.uniform(0.2, 1, (4, 19, 1))], -1)
    joints19[1, 2, 3] = -1.0   # root not reconstructed
    joints19[2, 2, 3] = 0.1    # exactly at the threshold: dropped (> 0.1 keeps)
    joints19[3, 5, 3] = 0.05   # one invisible non-root joint: body kept
    np.testing.assert_array_equal(pn.keep_bodies(joints19), [True, False, False, True])
    joints_mm, vis = pn.panoptic_to_world_mm(joints19)
    expected, expected_vis = _reference_convert(joints19)
    assert joints_mm.shape == (2, 15, 3)
    np.testing.assert_allclose(joints_mm, expected, rtol=1e-6, atol=1e-3)
    np.testing.assert_array_equal(vis, expected_vis)
    assert not vis[1, 5]
    # Any joint count converts the same way (19 joints for COCO-17 pose banks).
    np.testing.assert_allclose(pn.panoptic_points_to_world_mm(joints19[..., :3])[:, :15][[0, 3]],
                               expected, rtol=1e-6, atol=1e-3)
    with pytest.raises(ValueError, match=r"expected \[P, 19, 4\]"):
        pn.panoptic_to_world_mm(joints19[:, :15])


def test_read_sequence_real(data_file):
    seq = pn.read_sequence(data_file(SEQ))
    assert len(seq) == 20 and seq.frames == list(range(168, 188))
    frames = list(seq)
    assert [f.frame for f in frames] == seq.frames
    for frame in frames:
        joints19, ids = pn.read_panoptic_bodies(frame.path)
        expected, expected_vis = _reference_convert(joints19)
        np.testing.assert_allclose(frame.joints_mm, expected, rtol=1e-6, atol=1e-3)
        np.testing.assert_array_equal(frame.vis, expected_vis)
        np.testing.assert_array_equal(frame.ids, ids[joints19[:, 2, 3] > 0.1])


def test_sequence_cameras_match_raw_panoptic_projection(data_file):
    """Converted joints through the converted cameras == raw cm joints through raw cameras."""
    pytest.importorskip("vtp_jax.data.calibration", reason="written by another helper")
    import cv2
    import jax

    from vtp_jax.geometry.cameras import project_points

    seq = pn.read_sequence(data_file(SEQ))
    cameras = seq.cameras()
    assert len(cameras) == 5
    raw = {(c["panel"], c["node"]): c
           for c in json.loads(seq.calibration_path.read_text())["cameras"]}
    frame = next(iter(seq))
    joints19, _ = pn.read_panoptic_bodies(frame.path)
    raw_cm = joints19[pn.keep_bodies(joints19), :15, :3].reshape(-1, 3)
    project = jax.vmap(project_points, in_axes=(None, 0))
    for (panel, node), camera in zip(pn.PANOPTIC_DEFAULT_CAMERAS, cameras.values()):
        c = raw[(panel, node)]
        expected, _ = cv2.projectPoints(raw_cm, cv2.Rodrigues(np.asarray(c["R"]))[0],
                                        np.asarray(c["t"], float), np.asarray(c["K"], float),
                                        np.asarray(c["distCoef"], float))
        uv, in_front = project(camera, frame.joints_mm.reshape(-1, 3))
        assert bool(in_front.all())
        np.testing.assert_allclose(np.asarray(uv), expected[:, 0], atol=0.05)


def test_coco17_mapping_names_and_anatomy(data_file):
    assert len(pn.JOINTS19_TO_COCO17) == 17 and len(set(pn.JOINTS19_TO_COCO17)) == 17
    assert tuple(pn.JOINTS19_NAMES[i] for i in pn.JOINTS19_TO_COCO17) == pn.COCO17_NAMES
    assert pn.JOINTS15_NAMES[pn.ROOT_JOINT] == "body_center"
    assert pn.PANOPTIC_DEFAULT_CAMERAS == [(0, 12), (0, 6), (0, 23), (0, 13), (0, 3)]
    # Evidence for the inferred face ids on real data: COCO left is the person's left.
    checked = 0
    for seq_name in ("160906_band1", "160906_band2"):
        for frame in [next(iter(pn.read_sequence(data_file(f"panoptic/{seq_name}"))))]:
            joints19, _ = pn.read_panoptic_bodies(frame.path)
            for body in joints19:
                if (body[:, 3] <= 0.1).any():
                    continue
                coco = pn.panoptic_points_to_world_mm(body[pn.JOINTS19_TO_COCO17, :3])
                left = coco[5] - coco[6]  # right shoulder -> left shoulder
                assert np.dot(coco[1] - coco[2], left) > 0  # l_eye is on the left
                assert np.dot(coco[3] - coco[4], left) > 0  # l_ear is on the left
                assert np.linalg.norm(coco[1:5] - coco[0], axis=-1).max() < 200  # mm
                assert coco[0, 2] > coco[[11, 12], 2].max()  # nose above the hips (some lean)
                checked += 1
    assert checked >= 2


def _write_frame(path, bodies):
    path.write_text(json.dumps({"version": 0.7, "bodies": bodies}))
    return path


@pytest.mark.parametrize("bad,match", [
    ("short", r"bodies\[0\] \(id 4\), field 'joints19': expected a flat list of 76"),
    ("nan", r"bodies\[0\] \(id 4\), field 'joints19': non-finite"),
    ("no_id", r"bodies\[0\]: expected fields 'id' and 'joints19'"),
])
def test_read_bodies_bad_input(tmp_path, bad, match):
    joints = np.ones(76).tolist()
    body = {"id": 4, "joints19": joints}
    if bad == "short":
        body["joints19"] = joints[:60]  # 15 joints, as in other Panoptic releases
    elif bad == "nan":
        body["joints19"][7] = float("nan")
    elif bad == "no_id":
        del body["id"]
    path = _write_frame(tmp_path / "body3DScene_00000001.json", [body])
    with pytest.raises(pn.PanopticFormatError, match=match) as info:
        pn.read_panoptic_bodies(path)
    assert str(path) in str(info.value)
    bad_file = tmp_path / "x.json"
    bad_file.write_text("{not json")
    with pytest.raises(pn.PanopticFormatError, match="x.json: not valid JSON"):
        pn.read_panoptic_bodies(bad_file)


def test_read_sequence_bad_folders(tmp_path):
    seq = tmp_path / "160101_test"
    seq.mkdir()
    with pytest.raises(pn.PanopticFormatError, match="calibration_160101_test.json.*missing"):
        pn.read_sequence(seq)
    (seq / "calibration_160101_test.json").write_text("{}")
    (seq / "hdPose3d_stage1_coco19").mkdir()
    with pytest.raises(pn.PanopticFormatError, match="no body3DScene"):
        pn.read_sequence(seq)
    _write_frame(seq / "hdPose3d_stage1_coco19/body3DScene_00000007.json", [])
    frames = list(pn.read_sequence(seq))
    assert len(frames) == 1 and frames[0].frame == 7 and frames[0].joints_mm.shape == (0, 15, 3)
