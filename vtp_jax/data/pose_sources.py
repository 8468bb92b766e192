"""Pose banks (COCO-17, mm, z up, feet on the floor) from real motion capture and Panoptic.

Every builder returns a ``PoseBank`` with one source entry per clip and that source's licence:
  * ``bank_from_bvh``: BVH clips (CMU cgspeed / scaled, iClone rig, Bandai-Namco), layout
    auto-detected from joint names (``mocap.layouts``);
  * ``bank_from_asf_amc``: CMU ASF + AMC;
  * ``bank_from_panoptic``: a CMU Panoptic sequence folder (joints19 JSON, cm, y down);
  * ``bank_from_voxelpose_pkl``: VoxelPose's ``panoptic_training_pose.pkl`` (already mm, z up).

Conventions applied to the mocap and Panoptic clips:
  * Units -> mm; y up -> z up with the proper rotation ``(x, y, z)_yup -> (x, -z, y)`` (Panoptic
    is y down: ``(x, y, z) -> (x, z, -y)``, VoxelPose's matrix M).
  * Floor: per frame, the ground is the lowest visible ankle over a sliding window of
    +-``floor_window_s`` (1 s) around the frame; the pose is shifted vertically so that this
    lowest ankle sits at ``ANKLE_HEIGHT_MM`` (80 mm, the standing ankle height of Panoptic and
    of VoxelPose's pkl). Why a window rather than one value per clip or the per-frame minimum:
    a jump or hop (CMU 02, 131) keeps its flight phase because a stance frame lies within 1 s,
    while uneven terrain (CMU 03), climbing (CMU 01) and rig-specific root offsets (iClone)
    are followed within a second, which a single per-clip floor would not do.
  * Near-duplicate frames are dropped greedily per clip: a frame is kept when its largest
    per-joint distance to the last kept frame, both centred on the mid-hip, is at least
    ``min_dist_mm``.
"""

import json
import pathlib

import numpy as np
from scipy import ndimage

from vtp_jax.data.mocap import asf_amc
from vtp_jax.data.mocap import bvh
from vtp_jax.data.mocap import layouts
from vtp_jax.data.pose_bank import PoseBank


ANKLE_HEIGHT_MM = 80.0
DEFAULT_MIN_DIST_MM = 50.0
_ANKLES = (15, 16)
_HIPS = (11, 12)
# Plausible thigh length in metres, to catch a wrong unit (cm read as m, CMU units, ...).
_THIGH_RANGE_M = (0.25, 0.7)
_PANOPTIC_FPS = 30.0
_VIS_THRESHOLD = 0.1  # Panoptic joint confidence above which a joint counts as visible.


class PoseSourceError(ValueError):
    """A mocap or Panoptic file cannot be turned into a pose bank (message names the file)."""


def yup_to_zup(points: np.ndarray) -> np.ndarray:
    """[..., 3] y-up -> z-up, the rotation ``(x, y, z) -> (x, -z, y)`` (det +1)."""
    return np.stack([points[..., 0], -points[..., 2], points[..., 1]], axis=-1)


def normalise_floor(poses_mm: np.ndarray, vis: np.ndarray, fps: float,
                    window_s: float = 1.0, ankle_height_mm: float = ANKLE_HEIGHT_MM
                    ) -> np.ndarray:
    """Shifts each frame vertically so the lowest ankle within +-window_s sits at ankle height.

    Args:
      poses_mm: [F, 17, 3] consecutive frames of one clip, z up, mm.
      vis: [F, 17] joint visibility (invisible ankles are ignored).
      fps: frame rate of the clip.
      window_s: half-width of the sliding window in seconds.
      ankle_height_mm: height given to the lowest ankle.

    Returns:
      [F, 17, 3] shifted poses. Frames without a visible ankle take the nearest estimate.
    """
    ankle_z = np.where(vis[:, _ANKLES], poses_mm[:, _ANKLES, 2], np.inf).min(axis=1)  # [F]
    have = np.isfinite(ankle_z)
    if not have.any():
        return poses_mm
    if not have.all():  # fill gaps from the nearest frame with a visible ankle
        idx = np.flatnonzero(have)
        nearest = idx[np.clip(np.searchsorted(idx, np.arange(len(ankle_z))), 0, len(idx) - 1)]
        ankle_z = ankle_z[nearest]
    half = max(int(round(window_s * fps)), 0)
    ground = ndimage.minimum_filter1d(ankle_z, size=2 * half + 1, mode="nearest")  # [F]
    shift = np.stack([np.zeros_like(ground), np.zeros_like(ground), ground - ankle_height_mm],
                     axis=-1)  # [F, 3]
    return poses_mm - shift[:, None, :]


def subsample_indices(poses_mm: np.ndarray, vis: np.ndarray | None = None,
                      min_dist_mm: float = DEFAULT_MIN_DIST_MM, chunk: int = 256) -> np.ndarray:
    """Greedy near-duplicate removal over consecutive frames.

    Frame 0 is kept; a later frame is kept when the largest distance of any joint (visible in
    both frames) to the last kept frame, both centred on the mid-hip, is >= ``min_dist_mm``.

    Args:
      poses_mm: [F, J, 3] frames of one clip.
      vis: optional [F, J] visibility.
      min_dist_mm: threshold; <= 0 keeps every frame.
      chunk: frames compared to the last kept one per vectorised step.

    Returns:
      [K] int64 increasing indices of the kept frames.
    """
    num = poses_mm.shape[0]
    if num == 0 or min_dist_mm <= 0:
        return np.arange(num)
    vis = np.ones(poses_mm.shape[:2], bool) if vis is None else vis
    root = poses_mm[:, list(_HIPS)].mean(axis=1, keepdims=True)  # [F, 1, 3]
    centred = poses_mm - root  # [F, J, 3]
    kept, last, start = [0], 0, 1
    while start < num:
        stop = min(start + chunk, num)
        dist = np.linalg.norm(centred[start:stop] - centred[last], axis=-1)  # [C, J]
        dist = np.where(vis[start:stop] & vis[last], dist, 0.0).max(axis=1)  # [C]
        hits = np.flatnonzero(dist >= min_dist_mm)
        if hits.size:
            last = start + int(hits[0])
            kept.append(last)
            start = last + 1
        else:
            start = stop
    return np.asarray(kept, np.int64)


def _check_scale(poses_mm: np.ndarray, source: str) -> None:
    """Raises when the thigh length shows that the unit is wrong."""
    thigh_m = np.median(np.linalg.norm(poses_mm[:, 11] - poses_mm[:, 13], axis=-1)) / 1000.0
    lo, hi = _THIGH_RANGE_M
    if not lo <= thigh_m <= hi:
        raise PoseSourceError(
            f"{source}: median thigh length {thigh_m:.3f} m is outside [{lo}, {hi}] m: wrong "
            "unit? pass metres_per_unit=")


def _finish(poses_mm, vis, fps, source, licence, min_dist_mm, floor) -> PoseBank:
    """Floor, drop non-finite frames, subsample; one-source bank."""
    poses_mm = np.asarray(poses_mm, np.float64)
    vis = np.asarray(vis, bool) & np.isfinite(poses_mm).all(axis=-1)
    good = vis.any(axis=1)
    poses_mm, vis = np.where(vis[..., None], poses_mm, 0.0)[good], vis[good]
    if floor and len(poses_mm):
        poses_mm = normalise_floor(poses_mm, vis, fps)
    keep = subsample_indices(poses_mm, vis, min_dist_mm)
    return PoseBank(poses_mm[keep].astype(np.float32), vis[keep],
                    np.zeros(len(keep), np.int32), (source,), (licence,))


def bank_from_bvh(path, layout: "layouts.Layout | str | None" = None, *,
                  min_dist_mm: float = DEFAULT_MIN_DIST_MM, metres_per_unit: float | None = None,
                  floor: bool = True, frames=None, source: str | None = None) -> PoseBank:
    """A pose bank from one BVH clip.

    Args:
      path: the .bvh file, or an already parsed ``bvh.BvhClip``.
      layout: a ``layouts.Layout``, its name, or None to detect it from the joint names.
      min_dist_mm: near-duplicate threshold (see ``subsample_indices``).
      metres_per_unit: overrides the layout's unit.
      floor: apply ``normalise_floor``.
      frames: optional slice / indices of the frames to use.
      source: the name stored in the bank (default: the path).

    Returns:
      A one-source ``PoseBank`` (mm, z up).

    Raises:
      BvhError, LayoutError, PoseSourceError: naming the file.
    """
    clip = path if isinstance(path, bvh.BvhClip) else bvh.load_bvh(path)
    path = clip.source
    if layout is None:
        layout = layouts.detect_layout(clip.names, source=str(path))
    elif isinstance(layout, str):
        if layout not in layouts.BVH_LAYOUTS:
            raise PoseSourceError(f"{path}: unknown layout {layout!r} (expected one of "
                                  f"{sorted(layouts.BVH_LAYOUTS)})")
        layout = layouts.BVH_LAYOUTS[layout]
    missing = [n for n in layout.required if n not in clip.names]
    if missing:
        raise PoseSourceError(f"{path}: joints {missing} of layout {layout.name!r} not found")
    scale = 1000.0 * (metres_per_unit or layout.metres_per_unit)
    pos = forward_kinematics_zup_mm(clip, layout.required, scale, frames)  # [F, J, 3]
    joints = dict(zip(layout.required, np.moveaxis(pos, 1, 0)))
    poses = layouts.coco17_from_joints(joints, layout)
    _check_scale(poses, str(path))
    return _finish(poses, np.ones(poses.shape[:2], bool), clip.fps, source or str(path),
                   layout.licence, min_dist_mm, floor)


def forward_kinematics_zup_mm(clip: "bvh.BvhClip", joints, mm_per_unit: float,
                              frames=None) -> np.ndarray:
    """``bvh.forward_kinematics`` converted to mm, z up: [F, J, 3]."""
    return yup_to_zup(bvh.forward_kinematics(clip, joints, frames) * mm_per_unit)


def bank_from_asf_amc(asf, amc, *, min_dist_mm: float = DEFAULT_MIN_DIST_MM,
                      floor: bool = True, frames=None, fps: float = 120.0,
                      source: str | None = None) -> PoseBank:
    """A pose bank from a CMU ASF skeleton and one AMC motion.

    Args:
      asf: path of the .asf file, or an already parsed ``asf_amc.AsfSkeleton``.
      amc: path of the .amc file.
      min_dist_mm, floor, frames, source: as in ``bank_from_bvh``.
      fps: frame rate (AMC files do not store it; CMU is 120 fps).

    Returns:
      A one-source ``PoseBank`` (mm, z up).
    """
    skeleton = asf if isinstance(asf, asf_amc.AsfSkeleton) else asf_amc.load_asf(asf)
    motion = asf_amc.load_amc(amc, skeleton)
    layout = layouts.CMU_ASF
    missing = [n for n in layout.required if n not in skeleton.names]
    if missing:
        raise PoseSourceError(f"{skeleton.source}: bones {missing} of the CMU layout not found")
    pos = asf_amc.forward_kinematics(skeleton, motion, frames)  # [F, 1 + B, 3]
    pos = yup_to_zup(pos * (1000.0 * skeleton.metres_per_unit))
    joints = dict(zip(("root",) + skeleton.names, np.moveaxis(pos, 1, 0)))
    poses = layouts.coco17_from_joints(joints, layout)
    _check_scale(poses, str(amc))
    return _finish(poses, np.ones(poses.shape[:2], bool), fps, source or str(amc),
                   layout.licence, min_dist_mm, floor)


def _panoptic_module():
    try:
        from vtp_jax.data import panoptic  # written in parallel by the readers helper
    except ImportError as e:
        raise PoseSourceError(f"bank_from_panoptic needs vtp_jax.data.panoptic ({e})") from e
    return panoptic


def panoptic_joints19_to_coco17_mm(joints19: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Panoptic joints19 (cm, y down, with confidence) -> COCO-17 in mm, z up.

    Args:
      joints19: [P, 19, 4] x, y, z (cm), confidence as in the JSON files.

    Returns:
      (poses_mm [P, 17, 3], vis [P, 17]) with vis = confidence > 0.1 (VoxelPose's threshold).
    """
    coco = np.asarray(joints19, np.float64)[:, _panoptic_module().JOINTS19_TO_COCO17]
    xyz = coco[..., :3] * 10.0  # cm -> mm
    poses = np.stack([xyz[..., 0], xyz[..., 2], -xyz[..., 1]], axis=-1)  # y down -> z up
    return poses, coco[..., 3] > _VIS_THRESHOLD


def bank_from_panoptic(seq_dir, *, min_dist_mm: float = DEFAULT_MIN_DIST_MM,
                       floor: bool = True, source: str | None = None) -> PoseBank:
    """A pose bank from a CMU Panoptic sequence folder (``hdPose3d_stage1_coco19/*.json``).

    Each body id is one clip (floor and subsampling run along its frames); a body is used in a
    frame only when its root (joint 2) confidence is > 0.1, as in VoxelPose.

    Returns:
      A ``PoseBank`` with one source per body id (``"<seq> body <id>"``).
    """
    seq_dir = pathlib.Path(seq_dir)
    files = sorted((seq_dir / "hdPose3d_stage1_coco19").glob("body3DScene_*.json"))
    if not files:
        raise PoseSourceError(f"{seq_dir}: no hdPose3d_stage1_coco19/body3DScene_*.json files")
    tracks = {}
    for path in files:
        try:
            bodies = json.loads(path.read_text())["bodies"]
            for body in bodies:
                j19 = np.asarray(body["joints19"], np.float64).reshape(19, 4)
                if j19[2, 3] > _VIS_THRESHOLD:
                    tracks.setdefault(int(body["id"]), []).append(j19)
        except (KeyError, ValueError, TypeError) as e:
            raise PoseSourceError(f"{path}: expected 'bodies' with 'id' and 76 'joints19' "
                                  f"numbers ({e})") from e
    name = source or str(seq_dir)
    banks = []
    for body_id, rows in sorted(tracks.items()):
        poses, vis = panoptic_joints19_to_coco17_mm(np.stack(rows))
        banks.append(_finish(poses, vis, _PANOPTIC_FPS, f"{name} body {body_id}",
                             layouts.PANOPTIC_LICENCE, min_dist_mm, floor))
    if not banks:
        raise PoseSourceError(f"{seq_dir}: no body with root confidence > {_VIS_THRESHOLD}")
    return PoseBank.concatenate(banks)


def bank_from_voxelpose_pkl(path, *, source: str | None = None) -> PoseBank:
    """VoxelPose's ``panoptic_training_pose.pkl`` (list of {'pose' [17, 3] mm z up, 'vis'}).

    The poses are kept as they are (already mm, z up, on Panoptic's floor, not a clip).

    Raises:
      PoseSourceError: naming the file when an entry is not a 17 x 3 pose with visibility.
    """
    from vtp_jax.data.safe_pickle import load_pickle  # written in parallel by another helper

    entries = load_pickle(path)
    poses, vis = [], []
    for k, entry in enumerate(entries if isinstance(entries, list) else [None]):
        try:
            pose = np.asarray(entry["pose"], np.float64)
            v = np.asarray(entry["vis"], np.float64)
        except (TypeError, KeyError, IndexError) as e:
            raise PoseSourceError(f"{path}: entry {k}: expected a dict with 'pose' and 'vis' "
                                  f"({e})") from e
        if pose.shape != (17, 3) or v.shape[:1] != (17,):
            raise PoseSourceError(f"{path}: entry {k}: expected pose [17, 3] and vis [17, ...], "
                                  f"got {pose.shape} and {v.shape}")
        poses.append(pose)
        vis.append(v.reshape(17, -1)[:, 0] > 0)
    poses = np.stack(poses) if poses else np.zeros((0, 17, 3))
    vis = np.stack(vis) if vis else np.zeros((0, 17), bool)
    return PoseBank(poses.astype(np.float32), vis, np.zeros(len(poses), np.int32),
                    (source or str(path),), (layouts.PANOPTIC_LICENCE,))
