"""Tests for the generic and COCO detections formats (vtp_jax.data.detections)."""

import json
import warnings

import numpy as np
import pytest

from vtp_jax.data import detections as dl
from vtp_jax.data.shelf_campus import IMAGE_WH, read_detections


CAMERAS = ("left", "centre", "right")


def _pose(rng, w=640, h=480):
    pose = np.empty((17, 3), np.float32)
    pose[:, 0] = rng.uniform(0, w, 17)
    pose[:, 1] = rng.uniform(0, h, 17)
    pose[:, 2] = rng.uniform(0, 1, 17)
    return pose


def _doc(frames):
    return {"format": dl.FORMAT_NAME, "frames": frames}


def _write(path, data):
    path.write_text(json.dumps(data))
    return path


def _assert_same(a, b):
    assert sorted(a) == sorted(b)
    for frame in a:
        for field in dl.FrameDetections._fields:
            np.testing.assert_array_equal(getattr(a[frame], field), getattr(b[frame], field),
                                          err_msg=f"frame {frame}, {field}")


def test_read_generic_json_by_hand(tmp_path):
    rng = np.random.default_rng(0)
    p1, p2, p3 = (_pose(rng) for _ in range(3))
    path = _write(tmp_path / "d.json", _doc([
        {"frame": 4, "views": {"right": [{"keypoints": p1.tolist(), "score": 0.5}],
                               "left": [{"keypoints": p2.tolist(), "score": 0.8},
                                        {"keypoints": p3.tolist(), "score": 0.7}],
                               "centre": []}},
    ]))
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # nothing missing: no warning
        dets = dl.read_detections_json(path, cameras=CAMERAS, image_wh=(640, 480))
    det = dets[4]
    assert det.poses.shape == (3, 2, 17, 3)
    np.testing.assert_array_equal(det.count, [2, 0, 1])
    np.testing.assert_array_equal(det.missing, False)
    np.testing.assert_array_equal(det.view(0), np.stack([p2, p3]))
    np.testing.assert_array_equal(det.view(2), p1[None])
    np.testing.assert_allclose(det.scores, [[0.8, 0.7], [0, 0], [0.5, 0]], rtol=1e-7)
    assert [v.shape[0] for v in det.views()] == [2, 0, 1]


def test_write_read_roundtrip(tmp_path):
    rng = np.random.default_rng(1)
    per_frame = {}
    for frame in (0, 3, 10):
        views = [[(_pose(rng), float(rng.uniform())) for _ in range(rng.integers(0, 4))]
                 for _ in CAMERAS]
        per_frame[frame] = views
    per_frame[3][1] = None  # a missing view survives the round trip
    with pytest.warns(dl.DetectionsWarning, match=r"1 of 9"):
        original = dl.assemble_frames(per_frame, num_views=3, max_people=4, source="memory")
    path = tmp_path / "roundtrip.json"
    dl.write_detections_json(path, original, cameras=CAMERAS)
    with pytest.warns(dl.DetectionsWarning, match=r"1 of 9 .*\(3, 1\)"):
        back = dl.read_detections_json(path, cameras=CAMERAS, max_people=4)
    _assert_same(original, back)
    # Frame selection: a frame absent from the file has every view missing.
    with pytest.warns(dl.DetectionsWarning, match=r"3 of 6 .*\(11, 0\)"):
        some = dl.read_detections_json(path, cameras=CAMERAS, frames=[10, 11], max_people=4)
    assert sorted(some) == [10, 11]
    np.testing.assert_array_equal(some[11].missing, True)
    np.testing.assert_array_equal(some[10].poses, original[10].poses)


def test_real_shelf_detections_through_generic_and_coco(tmp_path, data_file):
    pkl = data_file("voxelpose_fixtures/shelf/pred_shelf_maskrcnn_hrnet_coco.pkl")
    shelf = read_detections(pkl, num_cameras=5, image_wh=IMAGE_WH["shelf"])
    names = [f"cam{v}" for v in range(5)]
    path = tmp_path / "shelf.json"
    dl.write_detections_json(path, shelf, cameras=names)
    _assert_same(shelf, dl.read_detections_json(path, cameras=names,
                                                image_wh=IMAGE_WH["shelf"]))
    # The same detections as COCO keypoint results, one image per (frame, camera).
    image_map, results = {}, []
    for frame, det in shelf.items():
        for v, name in enumerate(names):
            image_id = 1000 * frame + v
            image_map[image_id] = (frame, name)
            for i in range(det.count[v]):
                results.append({"image_id": image_id, "category_id": 1,
                                "keypoints": det.poses[v, i].reshape(-1).tolist(),
                                "score": float(det.scores[v, i])})
    coco = _write(tmp_path / "coco.json", results)
    _assert_same(shelf, dl.read_coco_keypoints(coco, image_map=image_map, cameras=names,
                                               image_wh=IMAGE_WH["shelf"]))
    # A function mapping works as well.
    from_fn = dl.read_coco_keypoints(coco, image_map=lambda i: image_map[i], cameras=names)
    _assert_same(shelf, from_fn)


def test_coco_images_without_results_are_empty_not_missing(tmp_path):
    rng = np.random.default_rng(2)
    pose = _pose(rng)
    path = _write(tmp_path / "coco.json", [{"image_id": 7, "category_id": 1, "score": 0.9,
                                            "keypoints": pose.reshape(-1).tolist()}])
    image_map = {7: (0, "left"), 8: (0, "centre")}  # "right" is not mapped: missing
    with pytest.warns(dl.DetectionsWarning, match=r"1 of 3 .*\(0, 2\)"):
        det = dl.read_coco_keypoints(path, image_map=image_map, cameras=CAMERAS)[0]
    np.testing.assert_array_equal(det.count, [1, 0, 0])
    np.testing.assert_array_equal(det.missing, [False, False, True])
    np.testing.assert_array_equal(det.view(0)[0], pose)


def _one(keypoints, camera="left", score=0.9, frame=2):
    return _doc([{"frame": frame, "views": {camera: [{"keypoints": keypoints, "score": score}]}}])


@pytest.mark.parametrize("bad,match", [
    ("joints", r"frame 2, camera 'left', detection 0, field 'keypoints': expected 17 COCO"),
    ("nan", r"frame 2, camera 'left', detection 0, field 'keypoints': non-finite"),
    ("camera", r"frame 2: unknown camera 'Left' \(expected one of \['left', 'centre', 'right'\]"),
    ("normalised", r"field 'keypoints': every x, y lies in \[0, 1\]: looks normalised"),
    ("outside", r"camera 'right', detection 0, field 'keypoints': joint 0 .* far outside the "
                r"320x240 image"),
    ("score", r"field 'score': non-finite person score"),
    ("format", r"field 'format': expected 'vtp-detections-v1', got 'coco'"),
    ("duplicate", r"frame 2 appears more than once"),
    ("negative", r"negative joint scores"),
])
def test_generic_bad_input(tmp_path, bad, match):
    rng = np.random.default_rng(3)
    kp = _pose(rng, 320, 240).tolist()
    data = {
        "joints": lambda: _one(kp[:15]),
        "nan": lambda: _one([[float("nan"), 1.0, 1.0]] + kp[1:]),
        "camera": lambda: _one(kp, camera="Left"),
        "normalised": lambda: _one((np.asarray(kp) / [320, 240, 1]).tolist()),
        "outside": lambda: _one((np.asarray(kp) * [4, 4, 1] + [400, 0, 0]).tolist(),
                                camera="right"),
        "score": lambda: _one(kp, score=float("nan")),
        "format": lambda: {**_one(kp), "format": "coco"},
        "duplicate": lambda: _doc(_one(kp)["frames"] * 2),
        "negative": lambda: _one((np.asarray(kp) * [1, 1, -1]).tolist()),
    }[bad]()
    path = _write(tmp_path / "bad.json", data)
    # Per-camera image sizes: only "right" is small enough for the scaled pose to be outside.
    image_wh = {"left": (1280, 960), "centre": (1280, 960), "right": (320, 240)}
    with pytest.raises(dl.DetectionsError, match=match) as info:
        dl.read_detections_json(path, cameras=CAMERAS, image_wh=image_wh)
    assert str(path) in str(info.value)


@pytest.mark.parametrize("bad,match", [
    ("length", r"result 0 \(frame 5, camera 'centre'\), field 'keypoints': expected a flat "
               r"list of 51"),
    ("image", r"result 0: image_id 99 is not in image_map"),
    ("category", r"field 'category_id': expected 1, got 2"),
    ("camera", r"image_id 1 maps to unknown camera 'top'"),
    ("nan", r"field 'keypoints': non-finite"),
])
def test_coco_bad_input(tmp_path, bad, match):
    rng = np.random.default_rng(4)
    flat = _pose(rng).reshape(-1).tolist()
    res = {"image_id": 1, "category_id": 1, "keypoints": flat, "score": 0.8}
    image_map = {1: (5, "centre")}
    if bad == "length":
        res["keypoints"] = flat[:34]
    elif bad == "image":
        res["image_id"] = 99
    elif bad == "category":
        res["category_id"] = 2
    elif bad == "camera":
        image_map = {1: (5, "top")}
    elif bad == "nan":
        res["keypoints"][4] = None
    path = _write(tmp_path / "coco_bad.json", [res])
    with pytest.raises(dl.DetectionsError, match=match) as info:
        dl.read_coco_keypoints(path, image_map=image_map, cameras=CAMERAS)
    assert str(path) in str(info.value)


def test_not_json_and_writer_mismatch(tmp_path):
    path = tmp_path / "broken.json"
    path.write_text('{"format": ')
    with pytest.raises(dl.DetectionsError, match="broken.json: not valid JSON"):
        dl.read_detections_json(path, cameras=CAMERAS)
    det = dl.assemble_frames({0: [[], []]}, num_views=2)
    with pytest.raises(ValueError, match="2 views but 3 camera names"):
        dl.write_detections_json(tmp_path / "w.json", det, cameras=CAMERAS)
