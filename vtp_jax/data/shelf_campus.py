"""Readers for the Shelf and Campus releases in the VoxelPose data layout.

A release folder (``data/Shelf`` or ``data/CampusSeq1`` in VoxelPose) holds:
  * ``actorsGT.mat``: 3D ground truth, MATLAB key ``actor3D``, a 1 x A cell of
    F x 1 cells of 14 x 3 arrays in metres (empty = actor absent that frame).
    14-joint order: R-ankle, R-knee, R-hip, L-hip, L-knee, L-ankle, R-wrist,
    R-elbow, R-shoulder, L-shoulder, L-elbow, L-wrist, bottom-head, top-head.
  * ``calibration_{shelf,campus}.json``: cameras (``vtp_jax.data.calibration``).
  * ``pred_{shelf,campus}_maskrcnn_hrnet_coco.pkl``: 2D detections, a dict keyed
    ``"{camera}_{frame}"`` of lists of ``{"pred": (17, 3) x px, y px, score}``.

Frames are indices into the full sequence (the evaluation uses ``TEST_FRAMES``).
Detections come back in the structure shared by every detections reader:
``dict[int, FrameDetections]`` (``vtp_jax.data.detections``).

References: PROTOCOLS.md 1.1, 1.7, 5.1 (VoxelPose ``shelf.py``/``campus.py``).
"""

import os
import pathlib
import re
from collections.abc import Iterable
from typing import NamedTuple

import numpy as np
import scipy.io

from vtp_jax.data import detections as det_lib
from vtp_jax.data.safe_pickle import load_pickle
from vtp_jax.skeletons import JOINTS14_NAMES  # noqa: F401  (re-exported)


NUM_GT_JOINTS = 14
DATASETS = ("shelf", "campus")
# Evaluation frames, inclusive ranges of PROTOCOLS 5.1: Shelf 301, Campus 222 frames.
TEST_FRAMES = {
    "shelf": range(300, 601),
    "campus": list(range(350, 471)) + list(range(650, 751)),
}
IMAGE_WH = {"shelf": (1032, 776), "campus": (360, 288)}  # original image px
NUM_CAMERAS = {"shelf": 5, "campus": 3}
# Above this many metres a coordinate is not a metre value of an indoor scene.
_MAX_ABS_METRES = 50.0
_KEY_RE = re.compile(r"^(\d+)_(\d+)$")


class ReleaseFormatError(ValueError):
    """A release file does not have the expected layout or values."""


class ReleaseFileNotFoundError(FileNotFoundError):
    """A release file is missing; the message lists every path looked for."""


class ActorsGT(NamedTuple):
    """Shelf/Campus 3D ground truth.

    Fields:
      joints_mm: [F, A, 14, 3] float32 world millimetres, z up; zeros where absent.
      present: [F, A] bool, the actor is annotated in that frame.
    """

    joints_mm: np.ndarray
    present: np.ndarray


def read_actors_gt(path: str | os.PathLike) -> ActorsGT:
    """Reads ``actorsGT.mat`` (key ``actor3D``; metres -> mm).

    Args:
      path: the ``.mat`` file.

    Returns:
      ActorsGT with joints_mm [F, A, 14, 3] (metres * 1000) and present [F, A].

    Raises:
      ReleaseFormatError: unreadable file, no ``actor3D``, a cell that is neither
        empty nor 14 x 3, actors with different frame counts, non-finite values,
        or values that are not metres.
    """
    path = os.fspath(path)
    try:
        mat = scipy.io.loadmat(path)
    except FileNotFoundError:
        raise
    except Exception as exc:  # scipy raises several types for corrupt files
        raise ReleaseFormatError(f"{path}: cannot read MATLAB file: {exc}") from exc
    if "actor3D" not in mat:
        keys = sorted(k for k in mat if not k.startswith("__"))
        raise ReleaseFormatError(f"{path}: no variable 'actor3D' (has {keys})")
    cells = mat["actor3D"]
    if cells.dtype != object or cells.ndim != 2 or cells.shape[0] != 1:
        raise ReleaseFormatError(f"{path}: 'actor3D' must be a 1 x actors cell array, got "
                                 f"{cells.dtype} {cells.shape}")
    per_actor = []
    for a in range(cells.shape[1]):
        frames = cells[0, a]
        if frames.dtype != object or frames.ndim != 2 or frames.shape[1] != 1:
            raise ReleaseFormatError(f"{path}: actor3D{{{a}}} must be a frames x 1 cell array, "
                                     f"got {frames.dtype} {frames.shape}")
        per_actor.append(frames[:, 0])
    num_frames = {len(f) for f in per_actor}
    if len(num_frames) > 1:
        raise ReleaseFormatError(f"{path}: actors have different frame counts "
                                 f"{[len(f) for f in per_actor]}")
    f_count, a_count = (num_frames.pop() if per_actor else 0), len(per_actor)
    joints = np.zeros((f_count, a_count, NUM_GT_JOINTS, 3), np.float64)  # [F, A, 14, 3]
    present = np.zeros((f_count, a_count), bool)
    for a, frames in enumerate(per_actor):
        for f, cell in enumerate(frames):
            cell = np.asarray(cell)
            if cell.size == 0:
                continue
            where = f"{path}: actor3D{{{a}}}{{{f}}} (actor {a}, frame {f})"
            if cell.shape != (NUM_GT_JOINTS, 3) or not np.issubdtype(cell.dtype, np.number):
                raise ReleaseFormatError(f"{where}: expected a 14 x 3 array of metres or an "
                                         f"empty cell, got {cell.dtype} {cell.shape}")
            if not np.isfinite(cell).all():
                raise ReleaseFormatError(f"{where}: non-finite coordinates")
            if np.abs(cell).max() > _MAX_ABS_METRES:
                raise ReleaseFormatError(
                    f"{where}: |coordinate| up to {np.abs(cell).max():.1f}: expected metres "
                    "(already millimetres?)")
            joints[f, a], present[f, a] = cell, True
    return ActorsGT((joints * 1000.0).astype(np.float32), present)


def read_detections(path: str | os.PathLike, *, num_cameras: int,
                    frames: Iterable[int] | None = None,
                    image_wh: tuple[float, float] | None = None,
                    max_people: int | None = None) -> dict[int, det_lib.FrameDetections]:
    """Reads ``pred_*_maskrcnn_hrnet_coco.pkl`` (through the restricted unpickler).

    Args:
      path: the pickle.
      num_cameras: V; keys of cameras ``>= num_cameras`` are ignored (the Campus
        fixture carries 5 camera keys for its 3 cameras).
      frames: frames to return (default: every frame with a key); a (frame,
        camera) without a key is read as a view with no detections, flagged in
        ``missing`` and counted in one ``DetectionsWarning`` (the reference reads
        a ``defaultdict`` and gets the same empty list).
      image_wh: optional (width, height) px (``IMAGE_WH``) to reject coordinates
        far outside the image.
      max_people: P (default: the largest count in the file).

    Returns:
      dict frame -> FrameDetections: poses [V, P, 17, 3] (x px, y px, score),
      scores [V, P] (person score = mean joint score; the file has none),
      count [V], missing [V].

    Raises:
      UnsafePickleError / PickleReadError: see ``load_pickle``.
      DetectionsError: a malformed key, entry, joint count, NaN, coordinates that
        look normalised or far outside the image.
    """
    path = os.fspath(path)
    data = load_pickle(path)
    if not isinstance(data, dict):
        raise det_lib.DetectionsError(f"{path}: expected a dict keyed '{{camera}}_{{frame}}', "
                                      f"got {type(data).__name__}")
    table: dict[int, list] = {}
    for key, value in data.items():
        match = _KEY_RE.match(key) if isinstance(key, str) else None
        if match is None:
            raise det_lib.DetectionsError(f"{path}: key {key!r}: expected '{{camera}}_{{frame}}'")
        cam, frame = int(match[1]), int(match[2])
        if cam >= num_cameras:
            continue
        if not isinstance(value, list):
            raise det_lib.DetectionsError(f"{path}: key '{key}': expected a list of detections, "
                                          f"got {type(value).__name__}")
        raw = []
        for i, entry in enumerate(value):
            where = f"{path}: key '{key}' (camera {cam}, frame {frame}), detection {i}"
            if not isinstance(entry, dict) or "pred" not in entry:
                raise det_lib.DetectionsError(f"{where}: expected a dict with field 'pred'")
            pose = det_lib.check_pose(entry["pred"], where=f"{where}, field 'pred'",
                                      image_wh=image_wh)
            raw.append((pose, float(pose[:, 2].mean())))
        table.setdefault(frame, [None] * num_cameras)[cam] = raw
    wanted = sorted(table) if frames is None else [int(f) for f in frames]
    per_frame = {f: table.get(f, [None] * num_cameras) for f in wanted}
    return det_lib.assemble_frames(per_frame, num_views=num_cameras, max_people=max_people,
                                   source=path)


class ReleaseDir:
    """A Shelf/Campus data folder in the VoxelPose layout, each file overridable.

    ``ReleaseDir(root, "shelf")`` reads ``root/actorsGT.mat``,
    ``root/calibration_shelf.json`` and ``root/pred_shelf_maskrcnn_hrnet_coco.pkl``.
    ``actors_gt=``, ``calibration=``, ``detections=`` replace one file by its own
    path (a folder means "the standard file name inside that folder"). Files are
    read lazily; a missing one raises ``ReleaseFileNotFoundError`` listing every
    path looked for and whether it exists.
    """

    def __init__(self, root: str | os.PathLike, dataset: str, *, actors_gt=None,
                 calibration=None, detections=None):
        if dataset not in DATASETS:
            raise ValueError(f"ReleaseDir: dataset must be one of {DATASETS}, got {dataset!r}")
        self.root = pathlib.Path(root)
        self.dataset = dataset
        names = {
            "actors_gt": "actorsGT.mat",
            "calibration": f"calibration_{dataset}.json",
            "detections": f"pred_{dataset}_maskrcnn_hrnet_coco.pkl",
        }
        overrides = {"actors_gt": actors_gt, "calibration": calibration,
                     "detections": detections}
        self._paths, self._origin = {}, {}
        for what, name in names.items():
            given = overrides[what]
            if given is None:
                self._paths[what], self._origin[what] = self.root / name, "root"
            else:
                given = pathlib.Path(given)
                self._paths[what] = given / name if given.is_dir() else given
                self._origin[what] = f"{what}="

    @property
    def test_frames(self):
        return TEST_FRAMES[self.dataset]

    @property
    def image_wh(self) -> tuple[int, int]:
        return IMAGE_WH[self.dataset]

    @property
    def num_cameras(self) -> int:
        return NUM_CAMERAS[self.dataset]

    def path(self, what: str) -> pathlib.Path:
        """The resolved path of ``"actors_gt"``, ``"calibration"`` or ``"detections"``."""
        return self._paths[what]

    def missing(self) -> list[str]:
        """Names of the files that do not exist."""
        return [what for what, p in self._paths.items() if not p.is_file()]

    def _existing(self, what: str) -> pathlib.Path:
        path = self._paths[what]
        if not path.is_file():
            lines = [f"  {w}: {p} (from {self._origin[w]}) "
                     f"{'found' if p.is_file() else 'MISSING'}" for w, p in self._paths.items()]
            raise ReleaseFileNotFoundError(
                f"{self.dataset} release: {what} file not found at {path}. Looked for:\n"
                + "\n".join(lines)
                + f"\nPass {what}=<path> to ReleaseDir to use a file elsewhere.")
        return path

    def read_actors_gt(self) -> ActorsGT:
        """The ground truth (``read_actors_gt``)."""
        return read_actors_gt(self._existing("actors_gt"))

    def cameras(self) -> dict:
        """dict name -> Camera: ``vtp_jax.data.calibration.load_calibration`` of the file."""
        from vtp_jax.data.calibration import load_calibration  # lazy: a sibling module

        path = self._existing("calibration")
        # The image size is this dataset's, whatever the (overridden) file is called.
        cameras = load_calibration(path, image_wh=self.image_wh)
        if len(cameras) != self.num_cameras:
            raise ReleaseFormatError(f"{path}: {len(cameras)} cameras, expected "
                                     f"{self.num_cameras} for {self.dataset}")
        return cameras

    def read_detections(self, frames: Iterable[int] | None = None, *,
                        max_people: int | None = None) -> dict[int, det_lib.FrameDetections]:
        """The 2D detections (``read_detections`` with this dataset's V and image size)."""
        return read_detections(self._existing("detections"), num_cameras=self.num_cameras,
                               frames=frames, image_wh=self.image_wh, max_people=max_people)
