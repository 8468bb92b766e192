"""Tests of vtp_jax.data.calibration: the three formats on the real files, round trips,
and a clear CalibrationError (file, camera, field) for every kind of bad input."""

import copy
import json
import warnings

import cv2
import numpy as np
import pytest

from vtp_jax.data.calibration import (
    PANOPTIC_VOXELPOSE_CAMERAS, CalibrationError, camera_to_opencv, load_calibration,
    save_calibration_opencv, save_calibration_voxelpose)


SHELF = "calibration/calibration_shelf.json"
CAMPUS = "calibration/calibration_campus.json"
PANOPTIC = "panoptic/160906_band1/calibration_160906_band1.json"
M = np.array([[1.0, 0, 0], [0, 0, -1.0], [0, 1.0, 0]])


def fields(cam):
    return {k: np.asarray(getattr(cam, k), np.float64) for k in ("R", "T", "f", "c", "k", "p",
                                                                  "image_wh")}


def assert_same_cameras(a, b, atol=1e-9):
    assert list(a) == list(b)
    for name in a:
        fa, fb = fields(a[name]), fields(b[name])
        for k in fa:
            np.testing.assert_allclose(fa[k], fb[k], atol=atol, err_msg=f"{name}.{k}")


def write_json(tmp_path, content, name="calib.json"):
    path = tmp_path / name
    path.write_text(json.dumps(content))
    return path


def test_load_shelf_and_campus(data_file):
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        shelf = load_calibration(data_file(SHELF), dtype=np.float64)
        campus = load_calibration(data_file(CAMPUS), dtype=np.float64)
    raw = json.loads(data_file(SHELF).read_text())
    assert list(shelf) == ["0", "1", "2", "3", "4"] and list(campus) == ["0", "1", "2"]
    cam0 = shelf["0"]
    np.testing.assert_allclose(np.asarray(cam0.R), raw["0"]["R"])
    np.testing.assert_allclose(np.asarray(cam0.T), np.reshape(raw["0"]["T"], 3))
    np.testing.assert_allclose(np.asarray(cam0.f), [1063.512085, 1071.863647])
    np.testing.assert_allclose(np.asarray(cam0.c), [511.738251, 350.088287])
    np.testing.assert_array_equal(np.asarray(cam0.image_wh), [1032, 776])
    np.testing.assert_array_equal(np.asarray(campus["2"].image_wh), [360, 288])
    np.testing.assert_allclose(np.asarray(campus["0"].f), [437.9852173913044] * 2)
    assert shelf["0"].R.dtype == np.float64
    assert load_calibration(data_file(SHELF))["0"].R.dtype == np.float32


def test_load_panoptic_conversion(data_file):
    path = data_file(PANOPTIC)
    cams = load_calibration(path, dtype=np.float64)
    assert list(cams) == ["00_12", "00_06", "00_23", "00_13", "00_03"]
    raw = {(c["panel"], c["node"]): c for c in json.loads(path.read_text())["cameras"]}
    for (panel, node), name in zip(PANOPTIC_VOXELPOSE_CAMERAS, cams):
        entry, cam = raw[(panel, node)], cams[name]
        R, t = np.array(entry["R"]), np.array(entry["t"]).reshape(3)
        np.testing.assert_allclose(np.asarray(cam.R), R @ M, atol=1e-12)
        np.testing.assert_allclose(np.asarray(cam.T), -(R @ M).T @ t * 10, atol=1e-9)
        dist = np.array(entry["distCoef"])
        np.testing.assert_allclose(np.asarray(cam.k), dist[[0, 1, 4]])
        np.testing.assert_allclose(np.asarray(cam.p), dist[[2, 3]])
        np.testing.assert_allclose(np.asarray(cam.f), np.diag(entry["K"])[:2])
        np.testing.assert_array_equal(np.asarray(cam.image_wh), [1920, 1080])
        # The same world point, y-down cm in Panoptic and z-up mm here, projects identically.
        X_cm = np.array([[10.0, -120.0, 30.0]])
        uv_pan, _ = cv2.projectPoints(X_cm, R, t, np.array(entry["K"]), dist)
        X_mm = (X_cm @ M) * 10
        rvec, tvec, K, d = camera_to_opencv(cam)
        uv_ours, _ = cv2.projectPoints(X_mm, np.asarray(cam.R), tvec, K, d)
        np.testing.assert_allclose(uv_ours, uv_pan, atol=1e-6)
    picked = load_calibration(path, cameras=[(0, 3), "00_06", (1, 1)])
    assert list(picked) == ["00_03", "00_06", "01_01"]
    np.testing.assert_array_equal(np.asarray(picked["01_01"].image_wh), [640, 480])


def test_panoptic_default_resolution_without_field(data_file, tmp_path):
    content = json.loads(data_file(PANOPTIC).read_text())
    for cam in content["cameras"]:
        cam.pop("resolution", None)
    cams = load_calibration(write_json(tmp_path, content), cameras=[(0, 3), (0, 6), (1, 2)])
    np.testing.assert_array_equal(np.asarray(cams["00_03"].image_wh), [1920, 1080])
    np.testing.assert_array_equal(np.asarray(cams["01_02"].image_wh), [640, 480])


@pytest.mark.parametrize("relative", [SHELF, CAMPUS, PANOPTIC])
@pytest.mark.parametrize("fmt", ["opencv_json", "opencv_yaml", "voxelpose"])
def test_round_trips(data_file, tmp_path, relative, fmt):
    cams = load_calibration(data_file(relative), dtype=np.float64)
    if fmt == "voxelpose":
        path = tmp_path / "out.json"
        save_calibration_voxelpose(cams, path)
        raw = json.loads(path.read_text())
        assert np.shape(raw[next(iter(raw))]["T"]) == (3, 1)
    else:
        pytest.importorskip("yaml") if fmt == "opencv_yaml" else None
        path = tmp_path / ("out.yaml" if fmt == "opencv_yaml" else "out.json")
        save_calibration_opencv(cams, path)
    back = load_calibration(path, dtype=np.float64)
    assert_same_cameras(cams, back, atol=1e-6)


def test_opencv_rvec_units_and_dist4(tmp_path):
    R = cv2.Rodrigues(np.array([0.1, -0.2, 0.3]))[0]
    entry = {"K": [[800, 0, 320], [0, 810, 240], [0, 0, 1]], "dist": [0.1, -0.05, 0.001, 0.002],
             "rvec": [0.1, -0.2, 0.3], "t": [0.5, -0.2, 3.0], "image_size": [640, 480]}
    other = dict(entry, t=[-1.0, 0.1, 3.5])
    path = write_json(tmp_path, {"units": "m", "cameras": {"a": entry, "b": other}})
    cams = load_calibration(path, dtype=np.float64)
    np.testing.assert_allclose(np.asarray(cams["a"].R), R, atol=1e-12)
    np.testing.assert_allclose(np.asarray(cams["a"].T), -R.T @ np.array([0.5, -0.2, 3.0]) * 1000)
    np.testing.assert_allclose(np.asarray(cams["a"].k), [0.1, -0.05, 0.0])
    np.testing.assert_allclose(np.asarray(cams["a"].p), [0.001, 0.002])
    rvec, tvec, K, dist = camera_to_opencv(cams["a"])
    np.testing.assert_allclose(rvec, [0.1, -0.2, 0.3], atol=1e-12)
    np.testing.assert_allclose(tvec, [500.0, -200.0, 3000.0], atol=1e-9)
    assert all(a.dtype == np.float64 for a in (rvec, tvec, K, dist))
    assert list(load_calibration(path, cameras=["b"])) == ["b"]


def test_voxelpose_image_size_argument_and_error(data_file, tmp_path):
    content = json.loads(data_file(SHELF).read_text())
    two = {"0": content["0"], "1": content["1"]}  # unknown name and camera count
    path = write_json(tmp_path, two, name="myrig.json")
    with pytest.raises(CalibrationError, match=r"myrig\.json.*image_wh.*image_wh=\(W, H\)"):
        load_calibration(path)
    cams = load_calibration(path, image_wh=(640, 480))
    np.testing.assert_array_equal(np.asarray(cams["1"].image_wh), [640, 480])
    five = write_json(tmp_path, content, name="rig5.json")
    with pytest.warns(UserWarning, match="camera count"):
        guessed = load_calibration(five)
    np.testing.assert_array_equal(np.asarray(guessed["0"].image_wh), [1032, 776])


def shelf_content(data_file):
    return json.loads(data_file(SHELF).read_text())


def opencv_content():
    base = {"K": [[800, 0, 320], [0, 810, 240], [0, 0, 1]], "dist": [0, 0, 0, 0, 0],
            "R": np.eye(3).tolist(), "t": [0, 0, 0], "image_size": [640, 480]}
    return {"units": "mm", "cameras": {"a": base, "b": dict(base, t=[-1500.0, 0, 0])}}


def _set(content, path, value):
    node = content
    for key in path[:-1]:
        node = node[key]
    if value is KeyError:
        del node[path[-1]]
    else:
        node[path[-1]] = value


REFLECTION = np.diag([1.0, 1.0, -1.0]).tolist()
BAD_VOXELPOSE = [
    (("2", "R"), KeyError, "'R'"),
    (("2", "fx"), KeyError, "'fx'"),
    (("2", "R"), (np.eye(3) * 1.1).tolist(), "orthonormal"),
    (("2", "R"), REFLECTION, "det"),
    (("2", "fy"), -5.0, "positive focal"),
    (("2", "cx"), float("nan"), "finite"),
    (("2", "T"), [[1.0], [2.0]], "3x1"),
    (("2", "k"), [[0.0], [0.0]], "radial"),
]


@pytest.mark.parametrize("where, value, message", BAD_VOXELPOSE)
def test_bad_voxelpose_inputs(data_file, tmp_path, where, value, message):
    content = shelf_content(data_file)
    _set(content, where, value)
    path = write_json(tmp_path, content, name="calibration_shelf.json")
    with pytest.raises(CalibrationError) as info:
        load_calibration(path)
    text = str(info.value)
    assert str(path) in text and "camera '2'" in text and message in text, text
    field = where[-1] if where[-1] not in ("fy",) else "fx/fy"
    assert f"field '{field}'" in text, text


BAD_OPENCV = [
    (("cameras", "b", "K"), KeyError, "'K'", "K"),
    (("cameras", "b", "t"), [1.0, 2.0], "translation [3]", "t"),
    (("cameras", "b", "K"), [[800, 5, 320], [0, 810, 240], [0, 0, 1]], "no skew", "K"),
    (("cameras", "b", "K"), [[0, 0, 320], [0, 810, 240], [0, 0, 1]], "positive focal", "K"),
    (("cameras", "b", "dist"), [0.1, 0, 0, 0, 0, 0, 0, 0], "k1, k2, p1, p2", "dist"),
    (("cameras", "b", "R"), KeyError, "'rvec'", "R"),
    (("cameras", "b", "R"), [[1, 0, 0], [0, 1, 0], [0, 0.1, 1]], "orthonormal", "R"),
    (("cameras", "b", "image_size"), [640, -1], "positive image size", "image_size"),
    (("cameras", "b", "image_size"), KeyError, "[W, H]", "image_size"),
    (("cameras", "b", "t"), [float("inf"), 0, 0], "finite", "t"),
]


@pytest.mark.parametrize("where, value, message, field", BAD_OPENCV)
def test_bad_opencv_inputs(tmp_path, where, value, message, field):
    content = opencv_content()
    _set(content, where, value)
    path = write_json(tmp_path, content)
    with pytest.raises(CalibrationError) as info:
        load_calibration(path)
    text = str(info.value)
    assert str(path) in text and "camera 'b'" in text and f"field '{field}'" in text, text
    assert message in text, text


def test_bad_units_and_scale(tmp_path):
    content = opencv_content()
    content["units"] = "inch"
    with pytest.raises(CalibrationError, match="field 'units'.*'mm', 'cm', 'm'"):
        load_calibration(write_json(tmp_path, content))
    # A rig given in metres but labelled mm: every centre within 20 of the origin.
    content = opencv_content()
    content["cameras"]["b"]["t"] = [-1.5, 0.0, 0.0]
    with pytest.raises(CalibrationError, match="looks like metres"):
        load_calibration(write_json(tmp_path, content))
    # A 60 mm rig spread (cm or m typed as mm, far from the origin).
    content["cameras"]["a"]["t"] = [3000.0, 0.0, 0.0]
    content["cameras"]["b"]["t"] = [3060.0, 0.0, 0.0]
    with pytest.raises(CalibrationError, match="metres or cm"):
        load_calibration(write_json(tmp_path, content))
    assert len(load_calibration(write_json(tmp_path, content), check_units=False)) == 2
    content["cameras"]["b"]["t"] = [3300.0, 0.0, 0.0]
    with pytest.warns(UserWarning, match="units"):
        load_calibration(write_json(tmp_path, content))
    # VoxelPose centres in metres.
    vp = {str(i): {"R": np.eye(3).tolist(), "T": [[i * 1.0], [0.5], [2.0]], "fx": 500.0,
                   "fy": 500.0, "cx": 320.0, "cy": 240.0, "k": [[0.0]] * 3, "p": [[0.0]] * 2}
          for i in range(3)}
    with pytest.raises(CalibrationError, match=r"field 'T'.*metres"):
        load_calibration(write_json(tmp_path, vp), image_wh=(640, 480))


def test_unknown_format_and_bad_files(tmp_path, data_file):
    with pytest.raises(CalibrationError, match="unknown calibration format"):
        load_calibration(write_json(tmp_path, {"foo": 1}))
    with pytest.raises(CalibrationError, match="unknown calibration format.*list"):
        load_calibration(write_json(tmp_path, [1, 2]))
    bad = tmp_path / "broken.json"
    bad.write_text("{not json")
    with pytest.raises(CalibrationError, match=r"broken\.json.*valid JSON"):
        load_calibration(bad)
    with pytest.raises(CalibrationError, match="not found"):
        load_calibration(tmp_path / "missing.json")
    # The campus_seq1 calibration (normalised K, Tw) is a different format: named clearly.
    other = data_file("campus_seq1/calibration.json")
    with pytest.raises(CalibrationError, match=r"calibration\.json: camera 'Camera1'.*'R'"):
        load_calibration(other)


def test_bad_camera_selection(data_file):
    with pytest.raises(CalibrationError, match=r"field 'cameras'.*\(0, 99\)"):
        load_calibration(data_file(PANOPTIC), cameras=[(0, 3), (0, 99)])
    with pytest.raises(CalibrationError, match=r"field 'cameras'.*'7'"):
        load_calibration(data_file(SHELF), cameras=["0", "7"])


def test_bad_panoptic_entry(data_file, tmp_path):
    content = json.loads(data_file(PANOPTIC).read_text())
    bad = copy.deepcopy(content)
    target = next(c for c in bad["cameras"] if (c["panel"], c["node"]) == (0, 6))
    target["distCoef"] = target["distCoef"][:4]
    path = write_json(tmp_path, bad)
    with pytest.raises(CalibrationError, match=r"camera '00_06'.*field 'distCoef'.*5 coeff"):
        load_calibration(path)


def test_yaml_without_pyyaml(tmp_path, monkeypatch):
    import builtins

    real_import = builtins.__import__

    def fake_import(name, *args, **kwargs):
        if name == "yaml":
            raise ImportError("no yaml")
        return real_import(name, *args, **kwargs)

    monkeypatch.setattr(builtins, "__import__", fake_import)
    path = tmp_path / "calib.yaml"
    path.write_text("cameras: {}\n")
    with pytest.raises(CalibrationError, match="PyYAML"):
        load_calibration(path)
