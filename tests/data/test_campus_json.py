"""Tests for the Campus sequence JSON readers (vtp_jax.data.campus_json)."""

import json

import jax
import numpy as np
import pytest

from vtp_jax.data import campus_json as cj
from vtp_jax.data.shelf_campus import read_actors_gt
from vtp_jax.geometry.cameras import Camera, project_points


def _real(relative):
    """Like the data_file fixture, for module-scoped fixtures (read the big files once)."""
    from conftest import data_dir_path, require_data

    path = data_dir_path() / relative
    if not path.exists():
        (pytest.fail if require_data() else pytest.skip)(f"real data file missing: {path}")
    return path


@pytest.fixture(scope="module")
def campus3d():
    return cj.read_campus_3d(_real("campus_seq1/annotation_3d.json"))


def test_read_campus_3d_real(data_file, campus3d):
    path = data_file("campus_seq1/annotation_3d.json")
    joints_mm, present, timestamps = campus3d
    assert joints_mm.shape == (2000, 3, 14, 3) and joints_mm.dtype == np.float32
    np.testing.assert_allclose(timestamps, np.arange(2000) * 0.04, atol=1e-9)
    raw = json.loads(path.read_text())
    # Independent per-entry check on a few frames (cm -> mm).
    for f in (169, 500, 1999):
        ids = {p["id"]: np.asarray(p["points_3d"]) for p in raw[f]["poses"]}
        assert set(np.flatnonzero(present[f])) == set(ids)
        for a, pts in ids.items():
            np.testing.assert_allclose(joints_mm[f, a], pts * 10.0, rtol=1e-6)
    np.testing.assert_array_equal(present.sum(0), [816, 694, 665])


def test_campus_3d_agrees_with_actors_gt_fixture(data_file, campus3d):
    joints_mm, present, _ = campus3d
    gt = read_actors_gt(data_file("voxelpose_fixtures/campus/actorsGT.mat"))
    n = gt.present.shape[0]
    matches = []
    for offset in range(joints_mm.shape[0] - n + 1):
        window_present = present[offset: offset + n]
        if not np.array_equal(window_present, gt.present):
            continue
        err = np.abs(joints_mm[offset: offset + n][gt.present] - gt.joints_mm[gt.present]).max()
        if err < 5.0:  # mm
            matches.append((offset, err))
    # The fixture's frames 0..2 are sequence frames 169..171, and nowhere else.
    assert [m[0] for m in matches] == [169]
    assert matches[0][1] < 0.01


@pytest.fixture(scope="module")
def campus2d(campus3d):
    return cj.read_campus_2d(_real("campus_seq1/annotation_2d.json"), timestamps=campus3d[2])


def _campus_cameras(path):
    calib = json.loads(path.read_text())
    return [Camera.create(R=c["R"], T=c["T"], fx=c["fx"], fy=c["fy"], cx=c["cx"], cy=c["cy"],
                          k=c["k"], p=c["p"], image_wh=(360, 288))
            for _, c in sorted(calib.items(), key=lambda kv: int(kv[0]))]


def test_read_campus_2d_real(data_file, campus3d, campus2d):
    path = data_file("campus_seq1/annotation_2d.json")
    assert campus2d.cameras == ("Camera0", "Camera1", "Camera2")
    assert campus2d.image_wh == (360, 288)
    assert campus2d.points_px.shape == (3, 2000, 3, 14, 2)
    np.testing.assert_allclose(campus2d.timestamps, campus3d[2])
    # Every camera annotates exactly the actors of the 3D ground truth.
    np.testing.assert_array_equal(campus2d.present, np.broadcast_to(campus3d[1], (3, 2000, 3)))
    raw = json.loads(path.read_text())["frames"]["Camera1/0006.760.jpg"]
    pose = raw["poses"][0]
    np.testing.assert_array_equal(campus2d.points_px[1, 169, pose["id"]], pose["points_2d"])
    np.testing.assert_array_equal(campus2d.scores[1, 169, pose["id"]], pose["scores"])
    # Without explicit timestamps the frame axis is the same.
    np.testing.assert_allclose(cj.read_campus_2d(path).timestamps, campus2d.timestamps)


def test_projected_3d_reproduces_2d(data_file, campus3d, campus2d):
    joints_mm, present, _ = campus3d
    cameras = _campus_cameras(data_file("calibration/calibration_campus.json"))
    points = jax.numpy.asarray(joints_mm[present].reshape(-1, 3))  # [N * 14, 3]
    # vmap over single points keeps ranks equal under jax_numpy_rank_promotion="raise".
    project = jax.jit(jax.vmap(project_points, in_axes=(None, 0)))
    errors = []
    for v, camera in enumerate(cameras):
        uv, in_front = project(camera, points)
        assert bool(in_front.all())
        errors.append(np.linalg.norm(np.asarray(uv) - campus2d.points_px[v][present].reshape(-1, 2),
                                     axis=-1))
    # Cameras 0, 1: annotated pixels (integers), about 1 px from the projection.
    for v in (0, 1):
        assert errors[v].mean() < 1.5 and np.median(errors[v]) < 1.5, (v, errors[v].mean())
    # Camera 2: its 2D ground truth is itself a projection.
    assert errors[2].max() < 1e-3
    # A wrong unit (cm fed as mm) is far off: the check can fail.
    uv_cm, _ = project(cameras[0], points / 10.0)
    wrong = np.linalg.norm(np.asarray(uv_cm) - campus2d.points_px[0][present].reshape(-1, 2),
                           axis=-1)
    assert wrong.mean() > 20.0


def _write(path, data):
    path.write_text(json.dumps(data))
    return path


def _pose3d(actor=0, scale=1.0):
    rng = np.random.default_rng(actor)
    return {"id": actor, "points_3d": (rng.uniform(100, 300, (14, 3)) * scale).tolist()}


@pytest.mark.parametrize("bad,match", [
    ("joints", r"frame 1, pose 0, field 'points_3d': expected shape \(14, 3\)"),
    ("nan", r"frame 1, pose 0, field 'points_3d': non-finite"),
    ("metres", r"expected centimetres .* metres or millimetres\?"),
    ("millimetres", r"expected centimetres"),
    ("duplicate", r"frame 1, pose 1: actor id 0 appears twice"),
    ("timestamps", r"frame 1: timestamps must increase"),
    ("id", r"field 'id': expected a non-negative integer"),
])
def test_read_campus_3d_bad_input(tmp_path, bad, match):
    frames = [{"timestamp": 0.0, "poses": [_pose3d(0)]},
              {"timestamp": 0.04, "poses": [_pose3d(1)]}]
    pose = frames[1]["poses"][0]
    if bad == "joints":
        pose["points_3d"] = pose["points_3d"][:13]
    elif bad == "nan":
        pose["points_3d"][3][1] = float("nan")
    elif bad in ("metres", "millimetres"):
        factor = 0.01 if bad == "metres" else 100.0
        for fr in frames:
            for p in fr["poses"]:
                p["points_3d"] = (np.asarray(p["points_3d"]) * factor).tolist()
    elif bad == "duplicate":
        frames[1]["poses"] = [_pose3d(0), _pose3d(0)]
    elif bad == "timestamps":
        frames[1]["timestamp"] = 0.0
    elif bad == "id":
        pose["id"] = "a"
    path = _write(tmp_path / "annotation_3d.json", frames)
    with pytest.raises(cj.CampusFormatError, match=match) as info:
        cj.read_campus_3d(path)
    assert str(path) in str(info.value)


def _frames2d(points=None):
    pts = np.full((14, 2), 100.0).tolist() if points is None else points
    return {"image_wh": [360, 288], "frames": {
        "Camera0/0000.000.jpg": {"camera": "Camera0", "timestamp": 0.0,
                                 "poses": [{"id": 1, "points_2d": pts, "scores": [1] * 14}]},
        "Camera1/0000.040.jpg": {"camera": "Camera1", "timestamp": 0.04, "poses": []},
    }}


def test_read_campus_2d_small_and_bad(tmp_path):
    out = cj.read_campus_2d(_write(tmp_path / "a.json", _frames2d()))
    assert out.points_px.shape == (2, 2, 2, 14, 2)
    np.testing.assert_array_equal(out.present, [[[False, True], [False, False]],
                                                [[False, False], [False, False]]])
    with pytest.raises(cj.CampusFormatError, match=r"field 'points_2d': expected shape \(14, 2\)"):
        cj.read_campus_2d(_write(tmp_path / "b.json", _frames2d(np.ones((17, 2)).tolist())))
    with pytest.raises(cj.CampusFormatError, match="0.04 s is not a frame"):
        cj.read_campus_2d(tmp_path / "a.json", timestamps=[0.0])
    bad = _frames2d()
    bad["frames"]["Camera0/0000.000.jpg"]["poses"][0]["points_2d"][0][0] = None
    with pytest.raises(cj.CampusFormatError, match="b.json.*non-finite"):
        cj.read_campus_2d(_write(tmp_path / "b.json", bad))
