"""Reader for CMU Panoptic sequences (``hdPose3d_stage1_coco19`` body JSON).

A sequence folder ``<seq>/`` holds ``calibration_<seq>.json`` (read by
``vtp_jax.data.calibration.load_calibration``) and
``hdPose3d_stage1_coco19/body3DScene_<frame:08d>.json`` with ``bodies``: ``id``
and ``joints19``, 19 x (x, y, z, confidence) in cm, world y down.

VoxelPose keeps the first 15 joints and converts to the z-up millimetre world
of vtp_jax: row-vector product with ``M`` gives (x, z, -y), times 10; a joint
is visible iff its confidence > 0.1, and a body is kept iff its root (joint 2,
body centre) is visible.

References: PROTOCOLS.md 1.2 (VoxelPose ``panoptic.py``), 4 (joints19 -> COCO-17).
"""

import json
import os
import pathlib
import re
from collections.abc import Iterator, Sequence
from typing import NamedTuple

import numpy as np

from vtp_jax.data.calibration import PANOPTIC_AXES, PANOPTIC_VOXELPOSE_CAMERAS
from vtp_jax.skeletons import COCO17_NAMES  # noqa: F401  (re-exported)


NUM_JOINTS19 = 19
NUM_JOINTS15 = 15
ROOT_JOINT = 2
VIS_THRESHOLD = 0.1
CM_TO_MM = 10.0
# Row-vector product p @ M maps Panoptic (x, y, z) (y down) to (x, z, -y) (z up).
PANOPTIC_TO_WORLD = PANOPTIC_AXES
# (panel, node) of the five HD cameras VoxelPose uses, in its order.
PANOPTIC_DEFAULT_CAMERAS = list(PANOPTIC_VOXELPOSE_CAMERAS)
PANOPTIC_IMAGE_WH = (1920, 1080)
JOINTS19_NAMES = (
    "neck", "nose", "body_center", "l_shoulder", "l_elbow", "l_wrist", "l_hip", "l_knee",
    "l_ankle", "r_shoulder", "r_elbow", "r_wrist", "r_hip", "r_knee", "r_ankle",
    "l_eye", "l_ear", "r_eye", "r_ear",
)
# The 15-joint layout VoxelPose trains and evaluates on for Panoptic.
JOINTS15_NAMES = JOINTS19_NAMES[:NUM_JOINTS15]
# COCO-17 joint i = joints19[JOINTS19_TO_COCO17[i]]. Inferred, not verified: how
# panoptic_training_pose.pkl was made is not published (PROTOCOLS 4); this is the
# mapping implied by the joint names and panoptic.py's commented eye/ear ids.
JOINTS19_TO_COCO17 = [1, 15, 17, 16, 18, 3, 9, 4, 10, 5, 11, 6, 12, 7, 13, 8, 14]
_FRAME_RE = re.compile(r"^body3DScene_(\d+)\.json$")


class PanopticFormatError(ValueError):
    """A Panoptic file or folder does not have the expected layout."""


def read_panoptic_bodies(json_path: str | os.PathLike) -> tuple[np.ndarray, np.ndarray]:
    """Reads the bodies of one ``body3DScene_*.json`` frame, unconverted.

    Args:
      json_path: the frame file.

    Returns:
      joints19: [P, 19, 4] float64 (x, y, z cm in the Panoptic y-down world,
        confidence; -1 for an unreconstructed joint), as in the file.
      ids: [P] int64 body ids.

    Raises:
      PanopticFormatError: unreadable JSON, no ``bodies``, or a ``joints19``
        that is not 76 finite numbers.
    """
    json_path = os.fspath(json_path)
    try:
        with open(json_path, encoding="utf-8") as f:
            data = json.load(f)
    except json.JSONDecodeError as exc:
        raise PanopticFormatError(f"{json_path}: not valid JSON: {exc}") from exc
    if not isinstance(data, dict) or not isinstance(data.get("bodies"), list):
        raise PanopticFormatError(f"{json_path}: expected an object with a 'bodies' list")
    joints, ids = [], []
    for i, body in enumerate(data["bodies"]):
        where = f"{json_path}: bodies[{i}]"
        if not isinstance(body, dict) or "joints19" not in body or "id" not in body:
            raise PanopticFormatError(f"{where}: expected fields 'id' and 'joints19'")
        try:
            flat = np.asarray(body["joints19"], dtype=np.float64)
        except (TypeError, ValueError) as exc:
            raise PanopticFormatError(f"{where}, field 'joints19': expected numbers") from exc
        if flat.shape != (NUM_JOINTS19 * 4,):
            raise PanopticFormatError(
                f"{where} (id {body['id']}), field 'joints19': expected a flat list of 76 = "
                f"19 joints x (x, y, z, confidence), got shape {flat.shape}")
        if not np.isfinite(flat).all():
            raise PanopticFormatError(f"{where} (id {body['id']}), field 'joints19': "
                                      "non-finite values")
        joints.append(flat.reshape(NUM_JOINTS19, 4))
        ids.append(int(body["id"]))
    joints19 = np.stack(joints) if joints else np.zeros((0, NUM_JOINTS19, 4))
    return joints19, np.asarray(ids, np.int64)


def panoptic_points_to_world_mm(points_cm: np.ndarray) -> np.ndarray:
    """Panoptic world points [..., 3] (cm, y down) -> vtp_jax world [..., 3] (mm, z up).

    Works for any joint layout (e.g. all 19 joints for COCO-17 pose banks).
    """
    points_cm = np.asarray(points_cm, np.float64)
    if points_cm.shape[-1:] != (3,):
        raise ValueError(f"panoptic_points_to_world_mm: expected [..., 3], got {points_cm.shape}")
    return (points_cm @ PANOPTIC_TO_WORLD * CM_TO_MM).astype(np.float32)  # [..., 3]


def keep_bodies(joints19: np.ndarray) -> np.ndarray:
    """[P] bool: the bodies VoxelPose keeps (root joint confidence > 0.1)."""
    return np.asarray(joints19)[:, ROOT_JOINT, 3] > VIS_THRESHOLD


def panoptic_to_world_mm(joints19: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """VoxelPose's Panoptic ground truth: 15 joints, mm, z up, root-visible bodies only.

    Args:
      joints19: [P, 19, 4] as returned by ``read_panoptic_bodies`` (cm, y down).

    Returns:
      joints15_mm: [P', 15, 3] float32 world mm, z up, for the P' bodies with
        ``keep_bodies`` true (apply the same mask to the ids).
      vis15: [P', 15] bool, confidence > 0.1.
    """
    joints19 = np.asarray(joints19, np.float64)
    if joints19.ndim != 3 or joints19.shape[1:] != (NUM_JOINTS19, 4):
        raise ValueError(f"panoptic_to_world_mm: expected [P, 19, 4], got {joints19.shape}")
    kept = joints19[keep_bodies(joints19), :NUM_JOINTS15]  # [P', 15, 4]
    return panoptic_points_to_world_mm(kept[..., :3]), kept[..., 3] > VIS_THRESHOLD


class PanopticFrame(NamedTuple):
    """One frame of a sequence (bodies already filtered by ``keep_bodies``).

    Fields:
      frame: frame number (from the file name).
      joints_mm: [P, 15, 3] float32 world mm, z up.
      vis: [P, 15] bool.
      ids: [P] int64 body ids.
      path: the body JSON file.
    """

    frame: int
    joints_mm: np.ndarray
    vis: np.ndarray
    ids: np.ndarray
    path: pathlib.Path


class PanopticSequence:
    """A Panoptic sequence folder; iterating it yields ``PanopticFrame`` in frame order."""

    def __init__(self, seq_dir: str | os.PathLike):
        self.root = pathlib.Path(seq_dir)
        self.name = self.root.name
        self.calibration_path = self.root / f"calibration_{self.name}.json"
        pose_dir = self.root / "hdPose3d_stage1_coco19"
        problems = [f"{p} (missing)" for p in (self.calibration_path, pose_dir) if not p.exists()]
        if problems:
            raise PanopticFormatError(f"Panoptic sequence {self.root}: expected "
                                      f"calibration_<seq>.json and hdPose3d_stage1_coco19/: "
                                      f"{', '.join(problems)}")
        frames = {}
        for p in pose_dir.iterdir():
            match = _FRAME_RE.match(p.name)
            if match:
                frames[int(match[1])] = p
        if not frames:
            raise PanopticFormatError(f"{pose_dir}: no body3DScene_<frame>.json files")
        self.frames = sorted(frames)
        self.frame_paths = [frames[f] for f in self.frames]

    def __len__(self) -> int:
        return len(self.frames)

    def __iter__(self) -> Iterator[PanopticFrame]:
        for frame, path in zip(self.frames, self.frame_paths):
            joints19, ids = read_panoptic_bodies(path)
            joints_mm, vis = panoptic_to_world_mm(joints19)
            yield PanopticFrame(frame, joints_mm, vis, ids[keep_bodies(joints19)], path)

    def cameras(self, cameras: Sequence[tuple[int, int]] = tuple(PANOPTIC_DEFAULT_CAMERAS)):
        """``load_calibration`` of this sequence: dict name -> Camera, in ``cameras`` order."""
        from vtp_jax.data.calibration import load_calibration  # lazy: a sibling module

        return load_calibration(self.calibration_path, cameras=list(cameras))


def read_sequence(seq_dir: str | os.PathLike) -> PanopticSequence:
    """Opens a sequence folder (``calibration_<seq>.json`` + ``hdPose3d_stage1_coco19/``)."""
    return PanopticSequence(seq_dir)
