"""Pose banks: collections of real 3D human poses (COCO-17, mm, z up) that
synthetic training scenes are built from.

A bank is stored as a compressed ``.npz`` with:
  poses_mm  [N, 17, 3] float32  COCO-17 joints, world mm, z up, feet near z=0.
  vis       [N, 17]    bool     3D visibility of each joint.
  source_id [N]        int32    index into ``sources``.
  sources   [S]        str      where each group of poses came from (file/clip).
  licences  [S]        str      the licence of each source.
"""

import dataclasses
import pathlib

import numpy as np


NUM_COCO_JOINTS = 17


class PoseBankError(ValueError):
    """A pose bank file or array is malformed."""


@dataclasses.dataclass(frozen=True)
class PoseBank:
    """An in-memory pose bank (see the module docstring for the fields)."""

    poses_mm: np.ndarray
    vis: np.ndarray
    source_id: np.ndarray
    sources: tuple[str, ...]
    licences: tuple[str, ...]

    def __post_init__(self):
        poses = np.asarray(self.poses_mm, np.float32)
        n = poses.shape[0] if poses.ndim == 3 else -1
        if poses.ndim != 3 or poses.shape[1:] != (NUM_COCO_JOINTS, 3):
            raise PoseBankError(f"PoseBank.poses_mm: expected [N, 17, 3], got {poses.shape}")
        vis = np.asarray(self.vis, bool)
        if vis.shape != (n, NUM_COCO_JOINTS):
            raise PoseBankError(f"PoseBank.vis: expected [{n}, 17], got {vis.shape}")
        source_id = np.asarray(self.source_id, np.int32)
        if source_id.shape != (n,):
            raise PoseBankError(f"PoseBank.source_id: expected [{n}], got {source_id.shape}")
        sources, licences = tuple(map(str, self.sources)), tuple(map(str, self.licences))
        if len(sources) != len(licences):
            raise PoseBankError(
                f"PoseBank: {len(sources)} sources but {len(licences)} licences")
        if n and (source_id.min() < 0 or source_id.max() >= len(sources)):
            raise PoseBankError("PoseBank.source_id: indices outside the sources list")
        if not np.all(np.isfinite(poses)):
            raise PoseBankError("PoseBank.poses_mm: contains NaN or inf")
        for name, value in (("poses_mm", poses), ("vis", vis), ("source_id", source_id),
                            ("sources", sources), ("licences", licences)):
            object.__setattr__(self, name, value)

    def __len__(self) -> int:
        return int(self.poses_mm.shape[0])

    def save(self, path) -> None:
        np.savez_compressed(
            path, poses_mm=self.poses_mm, vis=self.vis, source_id=self.source_id,
            sources=np.asarray(self.sources, dtype=str),
            licences=np.asarray(self.licences, dtype=str))

    @classmethod
    def load(cls, path) -> "PoseBank":
        path = pathlib.Path(path)
        try:
            with np.load(path, allow_pickle=False) as f:
                missing = {"poses_mm", "vis", "source_id", "sources", "licences"} - set(f.files)
                if missing:
                    raise PoseBankError(f"{path}: pose bank lacks fields {sorted(missing)}")
                return cls(f["poses_mm"], f["vis"], f["source_id"],
                           tuple(f["sources"].tolist()), tuple(f["licences"].tolist()))
        except PoseBankError:
            raise
        except Exception as e:  # zip/format errors: name the file.
            raise PoseBankError(f"{path}: not a readable pose bank .npz ({e})") from e

    @classmethod
    def concatenate(cls, banks) -> "PoseBank":
        banks = list(banks)
        poses, vis, ids, sources, licences = [], [], [], [], []
        for bank in banks:
            poses.append(bank.poses_mm)
            vis.append(bank.vis)
            ids.append(bank.source_id + len(sources))
            sources.extend(bank.sources)
            licences.extend(bank.licences)
        return cls(np.concatenate(poses), np.concatenate(vis), np.concatenate(ids),
                   tuple(sources), tuple(licences))


if __name__ == "__main__":  # python -m vtp_jax.data.pose_bank build ...
    import sys

    from vtp_jax.data.pose_bank_cli import main

    sys.exit(main())
