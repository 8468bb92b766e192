"""Tests for the Shelf/Campus release readers (vtp_jax.data.shelf_campus)."""

import pickle
import shutil
import warnings

import numpy as np
import pytest
import scipy.io

from vtp_jax.data import shelf_campus as sc
from vtp_jax.data.detections import DetectionsError, DetectionsWarning
from vtp_jax.data.safe_pickle import PickleReadError, UnsafePickleError


def _mat_reference(path):
    """Independent per-cell read: list over actors of list over frames (None if empty)."""
    cells = scipy.io.loadmat(path, squeeze_me=True)["actor3D"]
    return [[None if np.size(c) == 0 else np.asarray(c, float) for c in actor]
            for actor in cells]


@pytest.mark.parametrize("dataset,num_actors", [("shelf", 4), ("campus", 3)])
def test_read_actors_gt_real(data_file, dataset, num_actors):
    path = data_file(f"voxelpose_fixtures/{dataset}/actorsGT.mat")
    gt = sc.read_actors_gt(path)
    reference = _mat_reference(path)
    assert gt.joints_mm.dtype == np.float32 and gt.present.dtype == bool
    assert gt.joints_mm.shape == (3, num_actors, 14, 3)
    assert gt.present.shape == (3, num_actors)
    for a, frames in enumerate(reference):
        for f, cell in enumerate(frames):
            assert gt.present[f, a] == (cell is not None)
            if cell is None:
                np.testing.assert_array_equal(gt.joints_mm[f, a], 0.0)
            else:
                np.testing.assert_allclose(gt.joints_mm[f, a], cell * 1000.0, rtol=1e-6)
    # Plausible people: mm, z up, head above ankles by more than a metre.
    people = gt.joints_mm[gt.present]
    assert (people[:, 13, 2] - people[:, [0, 5], 2].mean(1) > 1000).all()


def test_shelf_gt_known_values(data_file):
    gt = sc.read_actors_gt(data_file("voxelpose_fixtures/shelf/actorsGT.mat"))
    np.testing.assert_array_equal(gt.present, [[True, False, True, False]] * 3)
    np.testing.assert_allclose(gt.joints_mm[0, 0, 0], [-143.04384, -92.28449, -41.18636],
                               atol=1e-3)


def _write_mat(path, actors):
    cells = np.empty((1, len(actors)), dtype=object)
    for a, frames in enumerate(actors):
        col = np.empty((len(frames), 1), dtype=object)
        for f, value in enumerate(frames):
            col[f, 0] = np.zeros((1, 0)) if value is None else np.asarray(value, float)
        cells[0, a] = col
    scipy.io.savemat(path, {"actor3D": cells})
    return path


def test_actors_gt_written_roundtrip(tmp_path):
    rng = np.random.default_rng(0)
    poses = rng.uniform(-2, 2, (2, 4, 14, 3))
    path = _write_mat(tmp_path / "actorsGT.mat",
                      [[poses[0, 0], None, poses[0, 2], poses[0, 3]],
                       [None, poses[1, 1], poses[1, 2], None]])
    gt = sc.read_actors_gt(path)
    np.testing.assert_array_equal(gt.present.T, [[1, 0, 1, 1], [0, 1, 1, 0]])
    np.testing.assert_allclose(gt.joints_mm[2, 1], poses[1, 2] * 1000, rtol=1e-6)
    np.testing.assert_array_equal(gt.joints_mm[1, 0], 0.0)


@pytest.mark.parametrize("bad,match", [
    ("wrong_joints", r"actor 0, frame 1\): expected a 14 x 3"),
    ("nan", r"actor 0, frame 0\): non-finite"),
    ("millimetres", r"expected metres \(already millimetres\?\)"),
    ("frame_counts", r"different frame counts"),
])
def test_actors_gt_bad_input(tmp_path, bad, match):
    good = np.ones((14, 3))
    actors = {
        "wrong_joints": [[good, np.ones((15, 3))]],
        "nan": [[np.full((14, 3), np.nan), good]],
        "millimetres": [[good * 1500.0, good]],
        "frame_counts": [[good, good], [good]],
    }[bad]
    path = _write_mat(tmp_path / "actorsGT.mat", actors)
    with pytest.raises(sc.ReleaseFormatError, match=match) as info:
        sc.read_actors_gt(path)
    assert str(path) in str(info.value)


def test_actors_gt_missing_key_and_corrupt(tmp_path):
    path = tmp_path / "other.mat"
    scipy.io.savemat(path, {"actor2D": np.zeros(3)})
    with pytest.raises(sc.ReleaseFormatError, match=r"no variable 'actor3D' \(has \['actor2D'\]\)"):
        sc.read_actors_gt(path)
    corrupt = tmp_path / "corrupt.mat"
    corrupt.write_bytes(b"MATLAB 5.0 MAT-file" + b"\x00" * 50)
    with pytest.raises(sc.ReleaseFormatError, match="corrupt.mat: cannot read MATLAB"):
        sc.read_actors_gt(corrupt)


def test_read_detections_shelf_real(data_file):
    path = data_file("voxelpose_fixtures/shelf/pred_shelf_maskrcnn_hrnet_coco.pkl")
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # the real file is complete: no fallback warning
        dets = sc.read_detections(path, num_cameras=5, image_wh=sc.IMAGE_WH["shelf"])
    with open(path, "rb") as f:
        reference = pickle.load(f)  # trusted fixture, independent reference read
    assert sorted(dets) == [0, 1, 2]
    p = max(len(v) for v in reference.values())
    for frame, det in dets.items():
        assert det.poses.shape == (5, p, 17, 3) and det.poses.dtype == np.float32
        assert not det.missing.any()
        for cam in range(5):
            expected = np.stack([d["pred"] for d in reference[f"{cam}_{frame}"]])
            assert det.count[cam] == len(expected)
            np.testing.assert_allclose(det.view(cam), expected, rtol=1e-6)
            np.testing.assert_array_equal(det.poses[cam, len(expected):], 0.0)
            np.testing.assert_allclose(det.scores[cam, : len(expected)],
                                       expected[:, :, 2].mean(1), rtol=1e-6)


def test_read_detections_campus_real_extra_cameras_and_frames(data_file):
    path = data_file("voxelpose_fixtures/campus/pred_campus_maskrcnn_hrnet_coco.pkl")
    dets = sc.read_detections(path, num_cameras=3)  # keys of cameras 3, 4 are ignored
    assert sorted(dets) == [0, 1, 2]
    for det in dets.values():
        assert det.poses.shape == (3, 1, 17, 3)
        np.testing.assert_array_equal(det.count, 0)
        assert not det.missing.any()
    with pytest.warns(DetectionsWarning, match=r"3 of 6 \(frame, view\) entries missing"):
        dets = sc.read_detections(path, num_cameras=3, frames=[2, 7])
    assert sorted(dets) == [2, 7]
    np.testing.assert_array_equal(dets[7].missing, True)
    np.testing.assert_array_equal(dets[2].missing, False)


def _write_pkl(path, table):
    with open(path, "wb") as f:
        pickle.dump(table, f)
    return path


def _pose(x=500.0, y=300.0, score=0.9):
    rng = np.random.default_rng(int(x))
    pose = np.empty((17, 3))
    pose[:, 0] = x + rng.uniform(-50, 50, 17)
    pose[:, 1] = y + rng.uniform(-150, 150, 17)
    pose[:, 2] = score
    return pose


def test_frame_missing_in_one_camera_is_empty_view(tmp_path):
    table = {f"{c}_{f}": [{"pred": _pose(100 + 50 * c + f)}] for c in range(3) for f in (5, 6)}
    del table["1_6"]
    path = _write_pkl(tmp_path / "pred.pkl", table)
    with pytest.warns(DetectionsWarning, match=r"1 of 6 \(frame, view\) entries missing.*\(6, 1\)"):
        dets = sc.read_detections(path, num_cameras=3)
    np.testing.assert_array_equal(dets[6].missing, [False, True, False])
    np.testing.assert_array_equal(dets[6].count, [1, 0, 1])
    np.testing.assert_array_equal(dets[6].poses[1], 0.0)
    np.testing.assert_allclose(dets[6].view(2)[0], table["2_6"][0]["pred"], rtol=1e-6)


def test_max_people_keeps_highest_scores(tmp_path):
    table = {"0_0": [{"pred": _pose(100 * (i + 1), score=s)} for i, s in enumerate([.2, .9, .5])]}
    path = _write_pkl(tmp_path / "pred.pkl", table)
    with pytest.warns(DetectionsWarning, match="dropped 1"):
        det = sc.read_detections(path, num_cameras=1, max_people=2)[0]
    assert det.poses.shape == (1, 2, 17, 3)
    np.testing.assert_allclose(det.scores[0], [0.9, 0.5], rtol=1e-6)  # file order kept


@pytest.mark.parametrize("bad,match", [
    ("joints", r"key '0_3' \(camera 0, frame 3\), detection 0, field 'pred': expected 17 COCO"),
    ("nan", r"detection 0, field 'pred': non-finite .* joints \[4\]"),
    ("normalised", r"looks normalised"),
    ("scaled", r"far outside the 1032x776 image"),
    ("key", r"key 'cam0_3': expected"),
    ("entry", r"expected a dict with field 'pred'"),
])
def test_read_detections_bad_input(tmp_path, bad, match):
    pose = _pose()
    value = {
        "joints": [{"pred": pose[:14]}],
        "nan": [{"pred": np.where(np.arange(17)[:, None] == 4, np.nan, pose)}],
        "normalised": [{"pred": np.concatenate([pose[:, :2] / [1032, 776], pose[:, 2:]], 1)}],
        "scaled": [{"pred": np.concatenate([pose[:, :2] * 4, pose[:, 2:]], 1)}],
        "key": [{"pred": pose}],
        "entry": [pose],
    }[bad]
    path = _write_pkl(tmp_path / "pred.pkl", {("cam0_3" if bad == "key" else "0_3"): value})
    with pytest.raises(DetectionsError, match=match) as info:
        sc.read_detections(path, num_cameras=1, image_wh=sc.IMAGE_WH["shelf"])
    assert str(path) in str(info.value)


def test_read_detections_unsafe_and_truncated(tmp_path, data_file):
    evil = tmp_path / "evil.pkl"
    evil.write_bytes(b"cos\nsystem\n(S'true'\ntR.")
    with pytest.raises(UnsafePickleError, match="evil.pkl"):
        sc.read_detections(evil, num_cameras=5)
    raw = data_file("voxelpose_fixtures/shelf/pred_shelf_maskrcnn_hrnet_coco.pkl").read_bytes()
    cut = tmp_path / "cut.pkl"
    cut.write_bytes(raw[: len(raw) // 3])
    with pytest.raises(PickleReadError, match="cut.pkl"):
        sc.read_detections(cut, num_cameras=5)


def test_constants():
    assert len(sc.TEST_FRAMES["shelf"]) == 301 and sc.TEST_FRAMES["shelf"][0] == 300
    assert len(sc.TEST_FRAMES["campus"]) == 222
    assert sc.TEST_FRAMES["campus"][120] == 470 and sc.TEST_FRAMES["campus"][121] == 650
    assert sc.IMAGE_WH == {"shelf": (1032, 776), "campus": (360, 288)}


@pytest.mark.parametrize("dataset", ["shelf", "campus"])
def test_release_dir_as_is_and_overridden(data_file, dataset, tmp_path):
    root = data_file(f"voxelpose_fixtures/{dataset}")
    release = sc.ReleaseDir(root, dataset)
    assert release.missing() == []
    gt = release.read_actors_gt()
    np.testing.assert_array_equal(gt.joints_mm, sc.read_actors_gt(root / "actorsGT.mat").joints_mm)
    direct = sc.read_detections(root / f"pred_{dataset}_maskrcnn_hrnet_coco.pkl",
                                num_cameras=sc.NUM_CAMERAS[dataset])
    via_release = release.read_detections()
    assert sorted(via_release) == sorted(direct) == [0, 1, 2]
    for frame in direct:
        np.testing.assert_array_equal(via_release[frame].poses, direct[frame].poses)
    # The fixture holds frames 0-2 only: the test frames come back as missing views.
    with pytest.warns(DetectionsWarning, match="entries missing"):
        test_dets = release.read_detections(release.test_frames[:2])
    assert sorted(test_dets) == list(release.test_frames[:2])
    assert all(d.missing.all() for d in test_dets.values())
    # A folder without the calibration (as users often have it) + overrides.
    copy = tmp_path / dataset
    copy.mkdir()
    shutil.copy(root / "actorsGT.mat", copy)  # tmp_path only, never into the repo
    calibration_dir = data_file("calibration")
    release = sc.ReleaseDir(copy, dataset, calibration=calibration_dir,
                            detections=root / f"pred_{dataset}_maskrcnn_hrnet_coco.pkl")
    assert release.path("calibration") == calibration_dir / f"calibration_{dataset}.json"
    assert release.missing() == []
    assert sorted(release.read_detections()) == [0, 1, 2]


def test_release_dir_cameras(data_file):
    pytest.importorskip("vtp_jax.data.calibration", reason="written by another helper")
    root = data_file("voxelpose_fixtures/shelf")
    cameras = sc.ReleaseDir(root, "shelf", calibration=data_file("calibration")).cameras()
    assert len(cameras) == 5
    first = next(iter(cameras.values()))
    np.testing.assert_allclose(np.asarray(first.f), [1063.5, 1071.9], atol=0.1)


def test_release_dir_missing_files_listed(tmp_path):
    release = sc.ReleaseDir(tmp_path, "campus", detections=tmp_path / "nowhere.pkl")
    assert release.missing() == ["actors_gt", "calibration", "detections"]
    with pytest.raises(sc.ReleaseFileNotFoundError) as info:
        release.read_actors_gt()
    message = str(info.value)
    for expected in ["actorsGT.mat", "calibration_campus.json", "nowhere.pkl", "MISSING",
                     "actors_gt=<path>"]:
        assert expected in message
    with pytest.raises(sc.ReleaseFileNotFoundError, match="detections file not found"):
        release.read_detections()
    with pytest.raises(sc.ReleaseFileNotFoundError, match="calibration file not found"):
        release.cameras()
    with pytest.raises(ValueError, match="dataset must be one of"):
        sc.ReleaseDir(tmp_path, "panoptic")
