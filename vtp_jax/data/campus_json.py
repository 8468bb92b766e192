"""Readers for the Campus sequence ground truth in the cross-view tracking JSON layout.

``annotation_3d.json``: a list of frames ``{"timestamp": s, "poses": [{"id": int,
"points_3d": 14 x 3 cm}]}`` (same 14-joint order as ``actorsGT.mat``, see
``vtp_jax.data.shelf_campus.JOINTS14_NAMES``). ``annotation_2d.json``:
``{"image_wh": [360, 288], "frames": {"CameraK/SSSS.sss.jpg": {"camera",
"timestamp", "poses": [{"id", "points_2d": 14 x 2 px, "scores": 14}]}}}``.

Frames are indexed by position in the sequence (25 fps, timestamp = frame / 25);
the frames of the VoxelPose ``actorsGT.mat`` are these indices. Actor ``id`` is
the actor axis. Do not mix this release's ``calibration.json`` (a different
calibration) with ``calibration_campus.json``.
"""

import json
import os
import re
from typing import NamedTuple

import numpy as np


NUM_JOINTS = 14
CM_TO_MM = 10.0
# A Campus frame in cm has coordinates of hundreds; this max means metres or mm.
_MIN_MAX_ABS_CM, _MAX_ABS_CM = 30.0, 5000.0


class CampusFormatError(ValueError):
    """A Campus annotation file does not have the expected layout or values."""


class Campus2D(NamedTuple):
    """Campus 2D ground truth, per camera and frame.

    Fields:
      points_px: [V, F, A, 14, 2] float32 original-image pixels; zeros where absent.
      scores: [V, F, A, 14] float32 per-joint scores from the file.
      present: [V, F, A] bool, the actor is annotated in that camera and frame.
      timestamps: [F] float64 seconds.
      cameras: the V camera names (``"Camera0"``, ...), in order of their number.
      image_wh: (width, height) px.
    """

    points_px: np.ndarray
    scores: np.ndarray
    present: np.ndarray
    timestamps: np.ndarray
    cameras: tuple[str, ...]
    image_wh: tuple[int, int]


def _load(path):
    try:
        with open(path, encoding="utf-8") as f:
            return json.load(f)
    except json.JSONDecodeError as exc:
        raise CampusFormatError(f"{path}: not valid JSON: {exc}") from exc


def _array(value, shape, where, field):
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise CampusFormatError(f"{where}, field '{field}': expected numbers: {exc}") from exc
    if arr.shape != shape:
        raise CampusFormatError(f"{where}, field '{field}': expected shape {shape} "
                                f"({NUM_JOINTS} joints), got {arr.shape}")
    if not np.isfinite(arr).all():
        raise CampusFormatError(f"{where}, field '{field}': non-finite values")
    return arr


def _actor_id(pose, where, seen):
    actor = pose.get("id") if isinstance(pose, dict) else None
    if not isinstance(actor, int) or actor < 0:
        raise CampusFormatError(f"{where}: field 'id': expected a non-negative integer, "
                                f"got {actor!r}")
    if actor in seen:
        raise CampusFormatError(f"{where}: actor id {actor} appears twice")
    seen.add(actor)
    return actor


def _ms(t) -> int:
    return int(round(float(t) * 1000.0))


def read_campus_3d(path: str | os.PathLike) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Reads ``annotation_3d.json`` (cm -> mm).

    Args:
      path: the JSON file.

    Returns:
      joints_mm: [F, A, 14, 3] float32 world mm, z up (zeros where absent);
        A = largest actor id + 1.
      present: [F, A] bool.
      timestamps: [F] float64 seconds, increasing.

    Raises:
      CampusFormatError: bad layout, joint count, NaN, duplicate ids,
        non-increasing timestamps, or coordinates that are not centimetres.
    """
    path = os.fspath(path)
    data = _load(path)
    if not isinstance(data, list):
        raise CampusFormatError(f"{path}: expected a list of frames")
    timestamps, poses = [], []
    for f, frame in enumerate(data):
        where = f"{path}: frame {f}"
        if not isinstance(frame, dict) or "timestamp" not in frame or \
                not isinstance(frame.get("poses"), list):
            raise CampusFormatError(f"{where}: expected fields 'timestamp' and 'poses' (list)")
        timestamps.append(float(frame["timestamp"]))
        seen = set()
        for i, pose in enumerate(frame["poses"]):
            w = f"{where}, pose {i}"
            actor = _actor_id(pose, w, seen)
            poses.append((f, actor, _array(pose.get("points_3d"), (NUM_JOINTS, 3), w,
                                           "points_3d")))
    timestamps = np.asarray(timestamps, np.float64)
    if (np.diff(timestamps) <= 0).any():
        f = int(np.flatnonzero(np.diff(timestamps) <= 0)[0]) + 1
        raise CampusFormatError(f"{path}: frame {f}: timestamps must increase "
                                f"({timestamps[f - 1]} then {timestamps[f]})")
    num_actors = max((a for _, a, _ in poses), default=-1) + 1
    joints = np.zeros((len(data), num_actors, NUM_JOINTS, 3), np.float64)  # [F, A, 14, 3]
    present = np.zeros((len(data), num_actors), bool)
    for f, a, pts in poses:
        joints[f, a], present[f, a] = pts, True
    if poses:
        max_abs = np.abs(joints).max()
        if not _MIN_MAX_ABS_CM <= max_abs <= _MAX_ABS_CM:
            raise CampusFormatError(
                f"{path}: field 'points_3d': largest |coordinate| is {max_abs:g}; expected "
                f"centimetres (between {_MIN_MAX_ABS_CM:g} and {_MAX_ABS_CM:g} for Campus): "
                "metres or millimetres?")
    return (joints * CM_TO_MM).astype(np.float32), present, timestamps


def _camera_number(name):
    match = re.fullmatch(r"\D*(\d+)", name)
    return (int(match[1]) if match else float("inf"), name)


def read_campus_2d(path: str | os.PathLike, *, timestamps=None) -> Campus2D:
    """Reads ``annotation_2d.json``.

    Args:
      path: the JSON file.
      timestamps: optional [F] seconds defining the frame axis (e.g. from
        ``read_campus_3d``); an entry at another timestamp raises. Default: the
        sorted timestamps of the file. A camera without an entry for a frame has
        nobody present there.

    Returns:
      Campus2D (points_px [V, F, A, 14, 2], scores [V, F, A, 14], present [V, F, A]).

    Raises:
      CampusFormatError: bad layout, joint count, NaN, duplicate entries or ids.
    """
    path = os.fspath(path)
    data = _load(path)
    if not isinstance(data, dict) or not isinstance(data.get("frames"), dict):
        raise CampusFormatError(f"{path}: expected an object with field 'frames' (object)")
    wh = data.get("image_wh")
    if not (isinstance(wh, list) and len(wh) == 2):
        raise CampusFormatError(f"{path}: field 'image_wh': expected [width, height], got {wh!r}")
    entries = []
    for name, entry in data["frames"].items():
        where = f"{path}: frames['{name}']"
        if not isinstance(entry, dict) or not {"camera", "timestamp", "poses"} <= entry.keys():
            raise CampusFormatError(f"{where}: expected fields 'camera', 'timestamp', 'poses'")
        entries.append((where, str(entry["camera"]), _ms(entry["timestamp"]), entry["poses"]))
    cameras = tuple(sorted({c for _, c, _, _ in entries}, key=_camera_number))
    if timestamps is None:
        frame_ms = sorted({t for _, _, t, _ in entries})
    else:
        frame_ms = [_ms(t) for t in np.asarray(timestamps).reshape(-1)]
    frame_of = {t: f for f, t in enumerate(frame_ms)}
    view_of = {c: v for v, c in enumerate(cameras)}
    parsed, seen_slots = [], set()
    for where, camera, t, poses in entries:
        if t not in frame_of:
            raise CampusFormatError(f"{where}: timestamp {t / 1000:g} s is not a frame of the "
                                    "given timestamps")
        v, f = view_of[camera], frame_of[t]
        if (v, f) in seen_slots:
            raise CampusFormatError(f"{where}: second entry for camera '{camera}' at "
                                    f"{t / 1000:g} s")
        seen_slots.add((v, f))
        seen = set()
        for i, pose in enumerate(poses):
            w = f"{where}, pose {i}"
            actor = _actor_id(pose, w, seen)
            pts = _array(pose.get("points_2d"), (NUM_JOINTS, 2), w, "points_2d")
            scores = _array(pose.get("scores"), (NUM_JOINTS,), w, "scores")
            parsed.append((v, f, actor, pts, scores))
    num_actors = max((a for _, _, a, _, _ in parsed), default=-1) + 1
    shape = (len(cameras), len(frame_ms), num_actors)
    points = np.zeros(shape + (NUM_JOINTS, 2), np.float32)  # [V, F, A, 14, 2]
    scores = np.zeros(shape + (NUM_JOINTS,), np.float32)  # [V, F, A, 14]
    present = np.zeros(shape, bool)
    for v, f, a, pts, sc in parsed:
        points[v, f, a], scores[v, f, a], present[v, f, a] = pts, sc, True
    return Campus2D(points, scores, present, np.asarray(frame_ms, np.float64) / 1000.0,
                    cameras, (int(wh[0]), int(wh[1])))
