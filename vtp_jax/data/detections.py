"""2D person detections (COCO-17 keypoints in original-image pixels) per frame and view.

Every reader in vtp_jax (the VoxelPose ``pred_*.pkl`` files in
``vtp_jax.data.shelf_campus``, the generic JSON format and COCO keypoint
results here) returns the same structure: ``dict[int, FrameDetections]``,
frame number -> fixed-shape arrays for that frame, views in a fixed order
and persons padded to one ``P`` shared by all frames of a file (so frames
stack into ``[F, V, P, 17, 3]`` without re-padding).

Generic format (``vtp-detections-v1``), for users' own camera rigs::

    {"format": "vtp-detections-v1",
     "frames": [{"frame": 0,
                 "views": {"<camera name>": [{"keypoints": [[x, y, score], ... 17 rows],
                                               "score": 0.93}, ...]}}, ...]}

``x, y`` are pixels of the original image (origin at the centre of the
top-left pixel), ``score`` per joint is the detector confidence, and the
person ``score`` is the detector's person confidence. A camera that is absent
from a frame's ``views`` is *missing*: it is read as a view with no
detections, flagged in ``FrameDetections.missing`` and counted in one
``DetectionsWarning`` per file (the reference VoxelPose code reads a
``defaultdict`` and silently gets an empty view). A camera present with an
empty list is a view where nobody was detected (not missing).

COCO keypoint results (``[{"image_id", "category_id", "keypoints": 51
numbers, "score"}]``) are read with an explicit ``image_id -> (frame, camera)``
mapping; images without results are empty views (COCO omits them).

Bad input (wrong joint count, NaN, an unknown camera, coordinates that look
normalised to [0, 1] or far outside the image) raises ``DetectionsError``
naming the file, frame, camera, detection and field.
"""

import json
import math
import os
import warnings
from collections.abc import Callable, Mapping, Sequence
from typing import NamedTuple

import numpy as np


NUM_COCO_JOINTS = 17
FORMAT_NAME = "vtp-detections-v1"
# Detectors place some joints a little outside the frame; anything beyond this
# fraction of the image size on either side means wrong units or image size.
OUTSIDE_MARGIN = 0.5


class DetectionsError(ValueError):
    """A detections file holds malformed or implausible values."""


class DetectionsWarning(UserWarning):
    """Detections were missing (read as empty views) or dropped (over ``max_people``)."""


class FrameDetections(NamedTuple):
    """The detections of one frame, fixed shape (V views, P padded persons).

    Fields:
      poses: [V, P, 17, 3] float32, x and y in original-image pixels, joint score;
        rows ``>= count[v]`` are zero padding.
      scores: [V, P] float32 person scores (0 in padding).
      count: [V] int32 number of real persons per view.
      missing: [V] bool, the view had no entry in the file (read as empty).
    """

    poses: np.ndarray
    scores: np.ndarray
    count: np.ndarray
    missing: np.ndarray

    def view(self, v: int) -> np.ndarray:
        """[count[v], 17, 3] the real (unpadded) detections of view ``v``."""
        return self.poses[v, : int(self.count[v])]

    def views(self) -> list[np.ndarray]:
        """Per-view list of [count_v, 17, 3] arrays."""
        return [self.view(v) for v in range(self.poses.shape[0])]


# One detection before padding: ([17, 3] pose, person score).
RawDetection = tuple[np.ndarray, float]


def check_pose(pose, *, where: str, image_wh=None) -> np.ndarray:
    """Validates one detection and returns it as a [17, 3] float32 array.

    Args:
      pose: array-like [17, 3] (x px, y px, score).
      where: description for error messages (file, frame, camera, detection, field).
      image_wh: optional (width, height) of the original image in pixels; when
        given, coordinates far outside the image raise.

    Raises:
      DetectionsError: wrong shape, non-finite values, negative scores,
        coordinates that look normalised to [0, 1] or scaled / outside the image.
    """
    try:
        arr = np.asarray(pose, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise DetectionsError(f"{where}: expected a [17, 3] array of numbers: {exc}") from exc
    if arr.shape != (NUM_COCO_JOINTS, 3):
        raise DetectionsError(
            f"{where}: expected {NUM_COCO_JOINTS} COCO joints x (x, y, score) = shape (17, 3), "
            f"got shape {arr.shape}")
    bad = ~np.isfinite(arr).all(axis=1)
    if bad.any():
        raise DetectionsError(
            f"{where}: non-finite (NaN/inf) values at joints {np.flatnonzero(bad).tolist()}")
    if (arr[:, 2] < 0).any():
        raise DetectionsError(f"{where}: negative joint scores {arr[arr[:, 2] < 0, 2].tolist()}")
    xy = arr[:, :2]
    if xy.min() >= 0.0 and xy.max() <= 1.0:
        raise DetectionsError(
            f"{where}: every x, y lies in [0, 1]: looks normalised; expected pixels of the "
            "original image")
    if image_wh is not None:
        wh = np.asarray(image_wh, np.float64).reshape(2)
        lo, hi = -OUTSIDE_MARGIN * wh, (1.0 + OUTSIDE_MARGIN) * wh
        outside = ((xy < lo) | (xy > hi)).any(axis=1)
        if outside.any():
            j = int(np.flatnonzero(outside)[0])
            raise DetectionsError(
                f"{where}: joint {j} at (x, y) = ({xy[j, 0]:.1f}, {xy[j, 1]:.1f}) px is far "
                f"outside the {wh[0]:g}x{wh[1]:g} image: wrong units/scale or wrong image size?")
    return arr.astype(np.float32)


def assemble_frames(per_frame: Mapping[int, Sequence[Sequence[RawDetection] | None]], *,
                    num_views: int, max_people: int | None = None,
                    source: str = "") -> dict[int, FrameDetections]:
    """Pads validated detections into ``FrameDetections`` (one shared ``P``).

    Args:
      per_frame: frame -> per-view list (length ``num_views``) of detections, or
        ``None`` for a view missing from the file.
      num_views: V.
      max_people: P; default the largest per-view count in the file (at least 1).
        Views with more persons keep the ``max_people`` highest-scored ones.
      source: the file, for warnings.

    Returns:
      dict frame -> FrameDetections, frames in ascending order.

    Warns:
      DetectionsWarning: once per file if views were missing (read as empty) and
        once if persons were dropped over ``max_people``, with counts.
    """
    largest = max((len(dets) for views in per_frame.values() for dets in views if dets),
                  default=0)
    p = max(1, largest) if max_people is None else int(max_people)
    if p < 1:
        raise ValueError(f"assemble_frames: max_people must be >= 1, got {max_people}")
    out, missing_pairs, dropped = {}, [], 0
    for frame in sorted(per_frame):
        views = per_frame[frame]
        if len(views) != num_views:
            raise ValueError(f"assemble_frames: frame {frame} has {len(views)} views, "
                             f"expected {num_views}")
        poses = np.zeros((num_views, p, NUM_COCO_JOINTS, 3), np.float32)  # [V, P, 17, 3]
        scores = np.zeros((num_views, p), np.float32)  # [V, P]
        count = np.zeros((num_views,), np.int32)
        missing = np.zeros((num_views,), bool)
        for v, dets in enumerate(views):
            if dets is None:
                missing[v] = True
                missing_pairs.append((frame, v))
                continue
            # Keep the p highest-scored (stable), in the file's order.
            order = sorted(sorted(range(len(dets)), key=lambda i: -dets[i][1])[:p])
            dropped += len(dets) - len(order)
            for slot, i in enumerate(order):
                poses[v, slot], scores[v, slot] = dets[i]
            count[v] = len(order)
        out[int(frame)] = FrameDetections(poses, scores, count, missing)
    if missing_pairs:
        warnings.warn(
            f"{source}: {len(missing_pairs)} of {len(per_frame) * num_views} (frame, view) "
            f"entries missing, read as views with no detections; first: {missing_pairs[:5]}",
            DetectionsWarning, stacklevel=3)
    if dropped:
        warnings.warn(f"{source}: dropped {dropped} lowest-scored detections over "
                      f"max_people={p}", DetectionsWarning, stacklevel=3)
    return out


def _image_wh_for(image_wh, camera: str):
    if image_wh is None or not isinstance(image_wh, Mapping):
        return image_wh
    if camera not in image_wh:
        raise ValueError(f"image_wh has no entry for camera '{camera}' (has {sorted(image_wh)})")
    return image_wh[camera]


def _person_score(value, where: str) -> float:
    try:
        score = float(value)
    except (TypeError, ValueError) as exc:
        raise DetectionsError(f"{where}: expected a number, got {value!r}") from exc
    if not math.isfinite(score):
        raise DetectionsError(f"{where}: non-finite person score {score}")
    return score


def _load_json(path):
    try:
        with open(path, encoding="utf-8") as f:
            return json.load(f)
    except json.JSONDecodeError as exc:
        raise DetectionsError(f"{path}: not valid JSON: {exc}") from exc


def read_detections_json(path: str | os.PathLike, *, cameras: Sequence[str],
                         frames: Sequence[int] | None = None, image_wh=None,
                         max_people: int | None = None) -> dict[int, FrameDetections]:
    """Reads the generic ``vtp-detections-v1`` JSON format (module docstring).

    Args:
      path: the JSON file.
      cameras: camera names, in view order (e.g. the keys of ``load_calibration``).
      frames: frames to return (default: every frame in the file); a requested
        frame absent from the file comes back with every view missing.
      image_wh: optional (width, height) px for all cameras, or a mapping camera
        name -> (width, height), to reject coordinates far outside the image.
      max_people: P (see ``assemble_frames``).

    Returns:
      dict frame -> FrameDetections with V = len(cameras).

    Raises:
      DetectionsError: wrong format name, unknown camera, duplicate frame, bad
        keypoints or score (the message names file, frame, camera, field).
    """
    path = os.fspath(path)
    data = _load_json(path)
    if not isinstance(data, dict) or data.get("format") != FORMAT_NAME:
        got = data.get("format") if isinstance(data, dict) else type(data).__name__
        raise DetectionsError(f"{path}: field 'format': expected '{FORMAT_NAME}', got {got!r}")
    if not isinstance(data.get("frames"), list):
        raise DetectionsError(f"{path}: field 'frames': expected a list")
    view_of = {name: v for v, name in enumerate(cameras)}
    parsed = {}
    for i, entry in enumerate(data["frames"]):
        if not isinstance(entry, dict) or not isinstance(entry.get("frame"), int):
            raise DetectionsError(f"{path}: frames[{i}], field 'frame': expected an integer")
        frame = entry["frame"]
        if frame in parsed:
            raise DetectionsError(f"{path}: frame {frame} appears more than once")
        views = entry.get("views")
        if not isinstance(views, dict):
            raise DetectionsError(f"{path}: frame {frame}, field 'views': expected an object "
                                  "camera name -> list of detections")
        per_view = [None] * len(cameras)
        for camera, dets in views.items():
            if camera not in view_of:
                raise DetectionsError(f"{path}: frame {frame}: unknown camera '{camera}' "
                                      f"(expected one of {list(cameras)})")
            if not isinstance(dets, list):
                raise DetectionsError(f"{path}: frame {frame}, camera '{camera}': expected a "
                                      "list of detections")
            wh = _image_wh_for(image_wh, camera)
            raw = []
            for d, det in enumerate(dets):
                where = f"{path}: frame {frame}, camera '{camera}', detection {d}"
                if not isinstance(det, dict) or "keypoints" not in det or "score" not in det:
                    raise DetectionsError(f"{where}: expected fields 'keypoints' and 'score'")
                pose = check_pose(det["keypoints"], where=f"{where}, field 'keypoints'",
                                  image_wh=wh)
                raw.append((pose, _person_score(det["score"], f"{where}, field 'score'")))
            per_view[view_of[camera]] = raw
        parsed[frame] = per_view
    if frames is not None:
        parsed = {int(f): parsed.get(int(f), [None] * len(cameras)) for f in frames}
    return assemble_frames(parsed, num_views=len(cameras), max_people=max_people, source=path)


def read_coco_keypoints(path: str | os.PathLike, *,
                        image_map: Mapping[int, tuple[int, str]] | Callable[[int], tuple[int, str]],
                        cameras: Sequence[str], image_wh=None, max_people: int | None = None,
                        category_id: int = 1) -> dict[int, FrameDetections]:
    """Reads COCO keypoint detection results into per-frame detections.

    Args:
      path: JSON list of ``{"image_id", "category_id", "keypoints": [51], "score"}``.
      image_map: image_id -> (frame, camera name), a mapping or a function. With a
        mapping, every listed image is a view of its frame (empty if it has no
        results); views of those frames not listed are missing.
      cameras: camera names in view order.
      image_wh: optional (width, height), or camera name -> (width, height).
      max_people: P (see ``assemble_frames``).
      category_id: the person category (results of other categories raise).

    Returns:
      dict frame -> FrameDetections with V = len(cameras).
    """
    path = os.fspath(path)
    data = _load_json(path)
    if not isinstance(data, list):
        raise DetectionsError(f"{path}: expected a JSON list of COCO keypoint results")
    view_of = {name: v for v, name in enumerate(cameras)}
    per_frame: dict[int, list] = {}

    def slot(image_id, where):
        try:
            frame, camera = image_map[image_id] if isinstance(image_map, Mapping) \
                else image_map(image_id)
        except (KeyError, IndexError) as exc:
            raise DetectionsError(f"{where}: image_id {image_id} is not in image_map") from exc
        if camera not in view_of:
            raise DetectionsError(f"{where}: image_id {image_id} maps to unknown camera "
                                  f"'{camera}' (expected one of {list(cameras)})")
        views = per_frame.setdefault(int(frame), [None] * len(cameras))
        if views[view_of[camera]] is None:
            views[view_of[camera]] = []
        return views[view_of[camera]], int(frame), camera

    if isinstance(image_map, Mapping):
        for image_id in image_map:
            slot(image_id, f"{path}: image_map")
    for i, res in enumerate(data):
        if not isinstance(res, dict) or not {"image_id", "keypoints", "score"} <= res.keys():
            raise DetectionsError(f"{path}: result {i}: expected fields 'image_id', "
                                  "'keypoints', 'score'")
        dets, frame, camera = slot(res["image_id"], f"{path}: result {i}")
        where = f"{path}: result {i} (frame {frame}, camera '{camera}')"
        if res.get("category_id", category_id) != category_id:
            raise DetectionsError(f"{where}, field 'category_id': expected {category_id}, got "
                                  f"{res['category_id']!r}")
        kp = res["keypoints"]
        if not isinstance(kp, list) or len(kp) != 3 * NUM_COCO_JOINTS:
            n = len(kp) if isinstance(kp, list) else type(kp).__name__
            raise DetectionsError(f"{where}, field 'keypoints': expected a flat list of 51 = "
                                  f"17 x (x, y, score) numbers, got {n}")
        pose = check_pose(np.asarray(kp, dtype=object).reshape(NUM_COCO_JOINTS, 3),
                          where=f"{where}, field 'keypoints'",
                          image_wh=_image_wh_for(image_wh, camera))
        dets.append((pose, _person_score(res["score"], f"{where}, field 'score'")))
    return assemble_frames(per_frame, num_views=len(cameras), max_people=max_people,
                           source=path)


def write_detections_json(path: str | os.PathLike, detections: Mapping[int, FrameDetections],
                          *, cameras: Sequence[str]) -> None:
    """Writes detections in the generic ``vtp-detections-v1`` format.

    Missing views (``FrameDetections.missing``) are left out of ``views`` so that
    reading the file back reproduces them; padding rows are not written.

    Args:
      path: output JSON file.
      detections: frame -> FrameDetections (V = len(cameras)).
      cameras: camera names in view order.
    """
    frames = []
    for frame in sorted(detections):
        det = detections[frame]
        if det.poses.shape[0] != len(cameras):
            raise ValueError(f"write_detections_json: frame {frame} has {det.poses.shape[0]} "
                             f"views but {len(cameras)} camera names")
        views = {}
        for v, camera in enumerate(cameras):
            if det.missing[v]:
                continue
            views[camera] = [
                {"keypoints": det.poses[v, i].astype(float).tolist(),
                 "score": float(det.scores[v, i])}
                for i in range(int(det.count[v]))]
        frames.append({"frame": int(frame), "views": views})
    with open(path, "w", encoding="utf-8") as f:
        json.dump({"format": FORMAT_NAME, "frames": frames}, f)
