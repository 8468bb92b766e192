"""Evaluation: run the jitted predict step over a dataset and score it.

* ``SyntheticValidation``: held-out synthetic scenes (``config.data.val_seed``,
  never the test set) scored with Panoptic-style AP / MPJPE over the 17 joints and
  a pooled PCP (campus head rule); used during training and by the demo.
* ``evaluate_release``: Shelf / Campus in the VoxelPose release layout (real 2D
  detections rendered to heatmaps), PCP3D per actor as PROTOCOLS.md 5.1.

Evaluation is deterministic: no dropout, no Gumbel noise (``deterministic: true``
is written into every result).
"""

import hashlib
import pathlib

import jax
import numpy as np

from vtp_jax.data import pipeline
from vtp_jax.metrics import panoptic_ap, pcp
from vtp_jax.metrics.joints14 import coco17_to_joints14
from vtp_jax.training import experiment


def sha256(path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def predict_batches(predict_fn, variables, heatmaps: np.ndarray, batch_size: int,
                    roots=None, valid=None) -> dict[str, np.ndarray]:
    """Runs ``predict_fn`` over [F, V, J, H, W] heatmaps in fixed-size batches.

    The last batch is padded by repeating the final frame, so every call has the
    same shape (one compile).
    """
    frames = heatmaps.shape[0]
    outputs = []
    for start in range(0, frames, batch_size):
        idx = np.minimum(np.arange(start, start + batch_size), frames - 1)
        args = [heatmaps[idx]] + ([roots[idx], valid[idx]] if roots is not None else [])
        out = jax.device_get(predict_fn(variables, *args))
        keep = min(batch_size, frames - start)
        outputs.append({k: v[:keep] for k, v in out.items() if v is not None})
    return {k: np.concatenate([o[k] for o in outputs]) for k in outputs[0]}


def score_poses(out: dict, joints_mm, joints_vis, person_valid) -> dict:
    """AP / MPJPE (17 joints) and pooled PCP (14 joints) of predictions vs GT people."""
    ap = panoptic_ap.panoptic_metrics(out["joints_mm"], out["valid"].astype(bool),
                                      out["scores"], joints_mm, person_valid.astype(bool),
                                      joints_vis.astype(bool))
    rec = pcp.match_and_score(coco17_to_joints14(out["joints_mm"], "campus"),
                              out["valid"].astype(bool),
                              coco17_to_joints14(joints_mm, "campus"), person_valid.astype(bool))
    present = rec["present"]
    matched_err = rec["match_error_mm"][present]
    result = {k: float(v) for k, v in ap.items()}
    result["pcp_pooled"] = float(100.0 * rec["part_correct"][present].mean()) if present.any() \
        else float("nan")
    result["mpjpe_nearest_mm"] = float(np.mean(matched_err)) if matched_err.size else float("nan")
    return result


class SyntheticValidation:
    """A fixed set of held-out synthetic frames and their scoring."""

    def __init__(self, config, cameras, bank):
        self.cameras = cameras
        self.batch_size = int(config.eval.batch_size)
        dataset = experiment.build_dataset(config, cameras, bank, seed=int(config.data.val_seed))
        self.samples = pipeline.stack_samples(
            [dataset.sample(i) for i in range(int(config.data.val_samples))])
        self._predict = {}

    def evaluate_variables(self, model, variables) -> dict:
        if model not in self._predict:
            self._predict[model] = experiment.make_predict_fn(model, self.cameras)
        s = self.samples
        out = predict_batches(self._predict[model], variables, s["heatmaps"], self.batch_size)
        result = score_poses(out, s["joints_mm"], s["joints_vis"], s["person_valid"])
        result["frames"] = int(s["heatmaps"].shape[0])
        return result

    def evaluate_state(self, model, state) -> dict:
        return self.evaluate_variables(model, {"params": state.params,
                                               "batch_stats": state.batch_stats})


def format_table(title: str, rows: dict, keys=None) -> str:
    """A small fixed-width table of ``name: value`` rows."""
    keys = keys or list(rows)
    width = max(len(k) for k in keys)
    lines = [title, "-" * (width + 14)]
    for k in keys:
        v = rows[k]
        lines.append(f"{k:<{width}}  {v:>10.2f}" if isinstance(v, float) else f"{k:<{width}}  {v!s:>10}")
    return "\n".join(lines)


def release_files_info(paths: dict) -> dict:
    """{name: {path, sha256}} for the data files an evaluation used."""
    return {name: {"path": str(p), "sha256": sha256(p)} for name, p in paths.items()
            if p is not None and pathlib.Path(p).is_file()}


def release_frames(dataset: str, num_gt_frames: int, frames=None) -> list[int]:
    """The frames to evaluate: the test range of PROTOCOLS.md 5.1 where the GT has them;
    for a subset file (e.g. the 3-frame fixtures) every GT frame; or ``frames``."""
    from vtp_jax.data.shelf_campus import TEST_FRAMES

    if frames:
        return [int(f) for f in frames]
    test = [f for f in TEST_FRAMES[dataset] if f < num_gt_frames]
    return test or list(range(num_gt_frames))


def evaluate_release(config, variables, *, data_dir, dataset, pred_2d=None, calibration=None,
                     frames=None, use_gt_roots=False) -> dict:
    """Shelf / Campus PCP3D on a VoxelPose release folder with real 2D detections.

    Heatmaps are rendered from the detections (amplitude = score for Shelf, 1 for
    Campus; PROTOCOLS.md 1.7); predictions are converted COCO-17 -> 14 joints with the
    dataset's head rule and scored per actor (5.1). ``config.eval.use_all_slots``
    selects the released-VTP protocol (all 10 slots) or VoxelPose's (valid only).
    """
    from vtp_jax.data.shelf_campus import ReleaseDir
    from vtp_jax.geometry.cameras import stack_cameras

    release = ReleaseDir(data_dir, dataset, detections=pred_2d, calibration=calibration)
    gt = release.read_actors_gt()
    cam_dict = release.cameras()
    cameras = stack_cameras(list(cam_dict.values()))
    frame_ids = release_frames(dataset, gt.joints_mm.shape[0], frames)
    dets = release.read_detections(frame_ids)
    heatmaps = np.stack([pipeline.render_real_sample(
        dets[f], cameras, tuple(config.data.input_wh), tuple(config.data.heatmap_wh),
        use_score=(dataset == "shelf"))["heatmaps"] for f in frame_ids])
    model = experiment.build_model(config, batch_axis=False)
    predict = experiment.make_predict_fn(model, cameras)
    gt_joints, gt_present = gt.joints_mm[frame_ids], gt.present[frame_ids]
    roots = valid = None
    if use_gt_roots:  # mid-hip of the 14-joint GT (joints 2, 3: PROTOCOLS.md 1.5)
        roots = gt_joints[:, :, 2:4].mean(axis=2).astype(np.float32)
        valid = gt_present
    out = predict_batches(predict, variables, heatmaps, int(config.eval.batch_size), roots, valid)
    pred14 = coco17_to_joints14(out["joints_mm"], dataset)
    result = pcp.pcp_metrics(pred14, out["valid"].astype(bool), gt_joints, gt_present,
                             use_all_slots=bool(config.eval.use_all_slots))
    result = _jsonable(result)
    result.update(dataset=dataset, frames=frame_ids, use_gt_roots=bool(use_gt_roots),
                  use_all_slots=bool(config.eval.use_all_slots), deterministic=True,
                  input_2d="real detections (" + str(release.path("detections").name) + ")",
                  data_files=release_files_info({k: release.path(k) for k in
                                                 ("actors_gt", "calibration", "detections")}))
    return result


def _jsonable(tree):
    if isinstance(tree, dict):
        return {str(k): _jsonable(v) for k, v in tree.items()}
    if isinstance(tree, (list, tuple)):
        return [_jsonable(v) for v in tree]
    if isinstance(tree, np.ndarray):
        return _jsonable(tree.tolist())
    if isinstance(tree, (np.floating, float)):
        return float(tree)
    if isinstance(tree, (np.integer,)):
        return int(tree)
    return tree
