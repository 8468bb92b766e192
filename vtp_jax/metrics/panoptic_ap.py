"""CMU Panoptic AP_K, recall@K, MPJPE@500 and recall@500 (pure numpy, PROTOCOLS.md 5.4).

Protocol (VoxelPose ``lib/dataset/panoptic.py`` ``evaluate``):
  * Frames without GT bodies are skipped (their predictions count for nothing).
  * Per frame, each valid prediction (flag >= 0) is compared with every GT body by the mean
    per-joint error over that body's GT-visible joints; the nearest GT is recorded as
    (mpjpe, score = CPN root value, gt_id). Several predictions may record the same GT; there
    is no reassignment.
  * AP_K: records sorted by score (descending, stable); a record is a TP iff mpjpe < K and its
    gt_id is not matched yet (greedy), else FP. Cumulative precision / recall (recall = TP /
    total GT), precision made monotone from the right, sentinels (precision 0 at both ends,
    recall 0 at the start and 1 at the end), AP = sum of delta-recall x precision over the
    recall change points (VOC all-point). Recall@K = the final recall.
  * MPJPE@500: the same greedy matching at K = 500 mm, mean of the TP mpjpe values.
  * Recall@500: unique gt_ids among records with mpjpe < 500, over the total GT count.

Units: AP and recall in percent [0, 100], errors in mm.

Deviations from the reference code (numerically negligible, documented): the reference adds
1e-5 to the recall and precision denominators; we divide exactly (relative change < 1e-6 for
realistic counts). A GT body without visible joints has distance inf (the reference takes a
NaN mean there). With no GT at all, AP and recall are NaN; with no TP at 500 mm,
MPJPE@500 is inf, as in the reference.

Axis letters: F frames, K prediction slots, G GT bodies, J joints (15 for Panoptic).
"""

import numpy as np

from vtp_jax.metrics.joints14 import MetricsInputError


THRESHOLDS_MM = (25, 50, 75, 100, 125, 150)
RECALL_THRESHOLD_MM = 500.0


def match_predictions(pred, pred_valid, scores, gt, gt_vis):
    """Nearest-GT records of one frame (step 1 of the protocol).

    Args:
      pred: [K, J, 3] predicted joints, mm.
      pred_valid: [K] bool, True for valid slots (flag >= 0); only those are recorded.
      scores: [K] prediction scores (CPN root-heatmap values).
      gt: [G, J, 3] GT joints, mm (G may be 0).
      gt_vis: [G, J] bool GT joint visibility (confidence > 0.1).

    Returns:
      (mpjpe_mm [R], score [R], gt_index [R]) for the R valid predictions, in slot order;
      gt_index is the frame-local index of the nearest GT. Empty when G == 0.
    """
    where = "panoptic_ap.match_predictions"
    pred = np.asarray(pred, np.float64)
    gt = np.asarray(gt, np.float64)
    pred_valid, gt_vis = np.asarray(pred_valid), np.asarray(gt_vis)
    scores = np.asarray(scores, np.float64)
    if pred.ndim != 3 or pred.shape[-1] != 3:
        raise MetricsInputError(f"{where}: pred expected [K, J, 3], got {pred.shape}")
    num_slots, num_joints = pred.shape[:2]
    if pred_valid.shape != (num_slots,) or pred_valid.dtype != bool:
        raise MetricsInputError(
            f"{where}: pred_valid expected bool [{num_slots}], "
            f"got {pred_valid.dtype} {pred_valid.shape}")
    if scores.shape != (num_slots,):
        raise MetricsInputError(f"{where}: scores expected [{num_slots}], got {scores.shape}")
    if gt.ndim != 3 or gt.shape[1:] != (num_joints, 3):
        raise MetricsInputError(f"{where}: gt expected [G, {num_joints}, 3], got {gt.shape}")
    if gt_vis.shape != gt.shape[:2] or gt_vis.dtype != bool:
        raise MetricsInputError(
            f"{where}: gt_vis expected bool {gt.shape[:2]}, got {gt_vis.dtype} {gt_vis.shape}")
    pred, scores = pred[pred_valid], scores[pred_valid]
    if not (np.all(np.isfinite(pred)) and np.all(np.isfinite(scores))):
        raise MetricsInputError(f"{where}: a valid prediction has NaN/inf joints or score")
    if not np.all(np.isfinite(gt[gt_vis])):
        raise MetricsInputError(f"{where}: gt has NaN/inf at a visible joint")
    if gt.shape[0] == 0:
        return np.zeros(0), np.zeros(0), np.zeros(0, np.int64)
    gt = np.where(gt_vis[..., None], gt, 0.0)
    joint_err = np.linalg.norm(pred[:, None] - gt[None], axis=-1)  # [R, G, J]
    num_vis = gt_vis.sum(axis=-1)  # [G]
    err_sum = np.where(gt_vis[None], joint_err, 0.0).sum(axis=-1)  # [R, G]
    with np.errstate(invalid="ignore", divide="ignore"):
        mpjpe = np.where(num_vis[None] > 0, err_sum / np.maximum(num_vis[None], 1), np.inf)
    if mpjpe.shape[0] == 0:
        return np.zeros(0), np.zeros(0), np.zeros(0, np.int64)
    nearest = np.argmin(mpjpe, axis=-1)  # [R]
    return mpjpe[np.arange(mpjpe.shape[0]), nearest], scores, nearest.astype(np.int64)


def _check_records(mpjpe, score, gt_id, where):
    mpjpe, score, gt_id = (np.asarray(mpjpe, np.float64), np.asarray(score, np.float64),
                           np.asarray(gt_id))
    if not (mpjpe.ndim == 1 and mpjpe.shape == score.shape == gt_id.shape):
        raise MetricsInputError(
            f"{where}: mpjpe, score, gt_id expected equal [R] shapes, got "
            f"{mpjpe.shape}, {score.shape}, {gt_id.shape}")
    return mpjpe, score, gt_id


def greedy_true_positives(mpjpe, score, gt_id, threshold_mm):
    """Greedy score-ordered TP flags (step 2): returns (order [R], tp [R] bool in that order)."""
    mpjpe, score, gt_id = _check_records(mpjpe, score, gt_id, "panoptic_ap.greedy_true_positives")
    # Stable descending sort == Python's list.sort(reverse=True) used upstream.
    order = np.argsort(-score, kind="stable")
    below = np.nonzero(mpjpe[order] < threshold_mm)[0]
    # A gt_id is taken by its first below-threshold record in score order; later ones are FP.
    _, first = np.unique(gt_id[order][below], return_index=True)
    tp = np.zeros(order.shape[0], bool)
    tp[below[first]] = True
    return order, tp


def average_precision(mpjpe, score, gt_id, total_gt, threshold_mm):
    """AP_K and recall@K in percent (VOC all-point, steps 2-5 of the protocol).

    Args:
      mpjpe: [R] record errors, mm.
      score: [R] record scores.
      gt_id: [R] globally unique GT ids of the records.
      total_gt: number of GT bodies over all evaluated frames.
      threshold_mm: K.

    Returns:
      (ap, recall), percent; NaN when total_gt == 0.
    """
    if total_gt <= 0:
        return float("nan"), float("nan")
    _, tp = greedy_true_positives(mpjpe, score, gt_id, threshold_mm)
    tp_cum = np.cumsum(tp)
    fp_cum = np.cumsum(~tp)
    recall = tp_cum / total_gt
    precision = tp_cum / np.maximum(tp_cum + fp_cum, 1)
    precision = np.maximum.accumulate(precision[::-1])[::-1]  # monotone from the right
    precision = np.concatenate([[0.0], precision, [0.0]])
    recall = np.concatenate([[0.0], recall, [1.0]])
    change = np.nonzero(recall[1:] != recall[:-1])[0]
    ap = np.sum((recall[change + 1] - recall[change]) * precision[change + 1])
    return 100.0 * float(ap), 100.0 * float(recall[-2])


def mpjpe_at(mpjpe, score, gt_id, threshold_mm=RECALL_THRESHOLD_MM):
    """Mean mpjpe (mm) of the greedy TPs at ``threshold_mm``; inf when there is none."""
    mpjpe, score, gt_id = _check_records(mpjpe, score, gt_id, "panoptic_ap.mpjpe_at")
    order, tp = greedy_true_positives(mpjpe, score, gt_id, threshold_mm)
    return float(mpjpe[order][tp].mean()) if tp.any() else float("inf")


def recall_at(mpjpe, gt_id, total_gt, threshold_mm=RECALL_THRESHOLD_MM):
    """Unique gt_ids among records with mpjpe < threshold, over total_gt, percent."""
    mpjpe, gt_id = np.asarray(mpjpe, np.float64), np.asarray(gt_id)
    if total_gt <= 0:
        return float("nan")
    return 100.0 * np.unique(gt_id[mpjpe < threshold_mm]).size / total_gt


def metrics_from_records(mpjpe, score, gt_id, total_gt, thresholds_mm=THRESHOLDS_MM) -> dict:
    """All Panoptic numbers from the pooled records.

    Returns:
      A dict: ``ap_{K}`` and ``recall_{K}`` for K in ``thresholds_mm`` (percent),
      ``mean_ap`` (mean of the APs, the model-selection metric), ``mpjpe_500_mm``,
      ``recall_500`` (percent), ``num_gt``, ``num_records``.
    """
    mpjpe, score, gt_id = _check_records(mpjpe, score, gt_id, "panoptic_ap.metrics_from_records")
    result = {}
    aps = []
    for threshold in thresholds_mm:
        ap, rec = average_precision(mpjpe, score, gt_id, total_gt, threshold)
        result[f"ap_{threshold:g}"] = ap
        result[f"recall_{threshold:g}"] = rec
        aps.append(ap)
    result["mean_ap"] = float(np.mean(aps))
    result["mpjpe_500_mm"] = mpjpe_at(mpjpe, score, gt_id, RECALL_THRESHOLD_MM)
    result["recall_500"] = recall_at(mpjpe, gt_id, total_gt, RECALL_THRESHOLD_MM)
    result["num_gt"] = int(total_gt)
    result["num_records"] = int(mpjpe.shape[0])
    return result


class PanopticAPAccumulator:
    """Collects Panoptic frames one at a time; ``result()`` gives ``metrics_from_records``."""

    def __init__(self, thresholds_mm=THRESHOLDS_MM):
        self.thresholds_mm = tuple(thresholds_mm)
        self._mpjpe, self._score, self._gt_id = [], [], []
        self.total_gt = 0

    def add(self, pred, pred_valid, scores, gt, gt_vis) -> None:
        """Adds one frame; arguments as in ``match_predictions`` (G may differ per frame)."""
        mpjpe, score, nearest = match_predictions(pred, pred_valid, scores, gt, gt_vis)
        num_gt = np.asarray(gt).shape[0]
        if num_gt == 0:  # upstream skips frames without bodies entirely
            return
        self._mpjpe.append(mpjpe)
        self._score.append(score)
        self._gt_id.append(nearest + self.total_gt)
        self.total_gt += num_gt

    def result(self) -> dict:
        if not self._mpjpe:
            raise MetricsInputError("PanopticAPAccumulator.result: no frame with GT was added")
        return metrics_from_records(np.concatenate(self._mpjpe), np.concatenate(self._score),
                                    np.concatenate(self._gt_id), self.total_gt,
                                    self.thresholds_mm)


def panoptic_metrics(pred, pred_valid, scores, gt, gt_valid, gt_vis,
                     thresholds_mm=THRESHOLDS_MM) -> dict:
    """Panoptic AP / recall / MPJPE over padded arrays (pure function).

    Args:
      pred: [F, K, J, 3] predictions, mm.
      pred_valid: [F, K] bool valid-slot mask.
      scores: [F, K] prediction scores.
      gt: [F, G, J, 3] GT bodies padded to G, mm.
      gt_valid: [F, G] bool, True for real (kept) bodies.
      gt_vis: [F, G, J] bool joint visibility.
      thresholds_mm: the AP thresholds K.

    Returns:
      The ``metrics_from_records`` dict.

    References:
      VoxelPose ``lib/dataset/panoptic.py`` ``evaluate``; PROTOCOLS.md 5.4.
    """
    pred, gt = np.asarray(pred), np.asarray(gt)
    gt_valid, gt_vis = np.asarray(gt_valid), np.asarray(gt_vis)
    if pred.ndim != 4 or gt.ndim != 4 or pred.shape[0] != gt.shape[0]:
        raise MetricsInputError(
            f"panoptic_ap.panoptic_metrics: pred [F, K, J, 3] and gt [F, G, J, 3] expected, "
            f"got {pred.shape} and {gt.shape}")
    if gt_valid.shape != gt.shape[:2] or gt_valid.dtype != bool:
        raise MetricsInputError(
            f"panoptic_ap.panoptic_metrics: gt_valid expected bool {gt.shape[:2]}, "
            f"got {gt_valid.dtype} {gt_valid.shape}")
    if gt_vis.shape != gt.shape[:3]:
        raise MetricsInputError(
            f"panoptic_ap.panoptic_metrics: gt_vis expected {gt.shape[:3]}, got {gt_vis.shape}")
    pred_valid, scores = np.asarray(pred_valid), np.asarray(scores)
    if pred_valid.shape != pred.shape[:2] or scores.shape != pred.shape[:2]:
        raise MetricsInputError(
            f"panoptic_ap.panoptic_metrics: pred_valid and scores expected {pred.shape[:2]}, "
            f"got {pred_valid.shape} and {scores.shape}")
    accumulator = PanopticAPAccumulator(thresholds_mm)
    for f in range(pred.shape[0]):
        accumulator.add(pred[f], pred_valid[f], scores[f],
                        gt[f][gt_valid[f]], gt_vis[f][gt_valid[f]])
    return accumulator.result()
