"""Shelf / Campus PCP3D, recall@500 mm and MPJPE (pure numpy, PROTOCOLS.md 5.1 and 5.3).

Protocol (VoxelPose/VTP ``shelf.py``/``campus.py`` ``evaluate``):
  * Every prediction is already in the 14-joint order (``joints14.coco17_to_joints14``).
  * For each present GT actor independently, the matched prediction is the candidate with the
    lowest mean per-joint error over all 14 joints (not one-to-one, no score threshold; ties go
    to the lowest slot index). Candidates: the valid slots (VoxelPose protocol,
    ``use_all_slots=False``) or all slots, invalid ones replaced by zero poses at the origin
    (released-VTP protocol, ``use_all_slots=True``, PROTOCOLS.md 2.5 item 4; the reference
    model writes zeros into invalid slots).
  * 10 parts per actor-frame: the 9 ``LIMBS`` and the torso (hip midpoint -> neck). A part is
    correct iff (|p_s - g_s| + |p_e - g_e|) / 2 <= alpha |g_s - g_e| (alpha = 0.5).
  * An actor absent in a frame adds nothing. Actor PCP = correct / (10 * annotated frames).
    The reported average is the mean over actors 0, 1, 2 of the UNROUNDED actor values.

Units: every rate (PCP, recall) is in percent [0, 100]; errors are in mm.

Deviations from the reference code (both documented in the result dict):
  * An actor with no annotated frame has PCP NaN (the reference divides by 1e-8 and gets 0).
    ``pcp_average`` averages the annotated actors among ``average_actors``;
    ``pcp_average_reference`` is the reference formula (unannotated actors count as 0).
    On the full Shelf/Campus test ranges all three actors are annotated and both agree.
  * A frame with no candidate prediction (VoxelPose crashes there) makes each present actor
    count: all 10 parts wrong, a recall miss, and no MPJPE entry (counted in
    ``num_unmatched``).

MPJPE (no reference code computes it for Shelf/Campus, PROTOCOLS.md 5.3). Our definition:
the mean, pooled over annotated (actor, frame) pairs, of the matched prediction's mean
per-joint error. The headline ``mpjpe_mm`` uses the actors of the PCP average
(``average_actors``), all 14 joints (heuristic head joints included) and keeps every match
(no 500 mm cut). All 8 combinations are reported as separate numbers
``mpjpe_mm_{actors}_{joints}_{matches}`` with actors in {avgactors, allactors}, joints in
{j14, j12 (head joints 12, 13 left out of the average; the match is still chosen over 14
joints)}, matches in {all, lt500 (actor-frames whose 14-joint match error is >= the recall
threshold are dropped)}.

Axis letters: F frames, K prediction slots, A GT actors, J = 14 joints.
"""

import numpy as np

from vtp_jax.metrics.joints14 import (
    BODY_JOINTS, BONE_GROUPS, LIMBS, MetricsInputError, NECK_JOINT, NUM_JOINTS14, NUM_PARTS,
    TORSO_HIP_JOINTS,
)


DEFAULT_AVERAGE_ACTORS = (0, 1, 2)
# Part endpoints over the 14 joints extended by the hip midpoint as joint 14.
_HIP_MID = NUM_JOINTS14
_PART_START = np.array([s for s, _ in LIMBS] + [_HIP_MID])
_PART_END = np.array([e for _, e in LIMBS] + [NECK_JOINT])


def _check_frames(pred, pred_valid, gt, gt_present, where: str):
    """Validates and converts batched inputs; returns float64 / bool arrays."""
    pred = np.asarray(pred, np.float64)
    gt = np.asarray(gt, np.float64)
    pred_valid = np.asarray(pred_valid)
    gt_present = np.asarray(gt_present)
    if pred.ndim != 4 or pred.shape[2:] != (NUM_JOINTS14, 3):
        raise MetricsInputError(f"{where}: pred expected [F, K, 14, 3], got {pred.shape}")
    num_frames, num_slots = pred.shape[:2]
    if pred_valid.shape != (num_frames, num_slots) or pred_valid.dtype != bool:
        raise MetricsInputError(
            f"{where}: pred_valid expected bool [{num_frames}, {num_slots}], "
            f"got {pred_valid.dtype} {pred_valid.shape}")
    if gt.ndim != 4 or gt.shape[0] != num_frames or gt.shape[2:] != (NUM_JOINTS14, 3):
        raise MetricsInputError(f"{where}: gt expected [{num_frames}, A, 14, 3], got {gt.shape}")
    if gt_present.shape != gt.shape[:2] or gt_present.dtype != bool:
        raise MetricsInputError(
            f"{where}: gt_present expected bool {gt.shape[:2]}, "
            f"got {gt_present.dtype} {gt_present.shape}")
    if not np.all(np.isfinite(gt[gt_present])):
        raise MetricsInputError(f"{where}: gt has NaN/inf joints for a present actor")
    return pred, pred_valid, gt, gt_present


def _extend_with_hip_mid(joints: np.ndarray) -> np.ndarray:
    """[..., 14, 3] -> [..., 15, 3] with the hip midpoint appended as joint 14."""
    hip_mid = 0.5 * (joints[..., TORSO_HIP_JOINTS[0], :] + joints[..., TORSO_HIP_JOINTS[1], :])
    return np.concatenate([joints, hip_mid[..., None, :]], axis=-2)


def match_and_score(pred, pred_valid, gt, gt_present, *, use_all_slots=False, alpha=0.5):
    """Per (frame, actor) matching and part correctness, the raw records of the metric.

    Args:
      pred: [F, K, 14, 3] predicted joints (14-joint order), mm.
      pred_valid: [F, K] bool, True for valid slots (flag >= 0).
      gt: [F, A, 14, 3] GT joints, mm (values of absent actors are ignored).
      gt_present: [F, A] bool, True where the actor is annotated in the frame.
      use_all_slots: False: candidates are the valid slots (VoxelPose protocol). True: all K
        slots, invalid ones as zero poses (released-VTP protocol).
      alpha: PCP threshold as a fraction of the GT part length.

    Returns:
      A dict of per-(frame, actor) arrays:
        ``part_correct`` [F, A, 10] bool (False where absent or unmatched),
        ``match_error_mm`` [F, A] mean 14-joint error of the match (inf if no candidate),
        ``joint_error_mm`` [F, A, 14] per-joint error of the match (inf if no candidate),
        ``matched`` [F, A] bool, present and at least one candidate,
        ``present`` [F, A] bool, the validated ``gt_present``.
    """
    pred, pred_valid, gt, gt_present = _check_frames(
        pred, pred_valid, gt, gt_present, "pcp.match_and_score")
    if use_all_slots:
        # The reference model writes zero poses into invalid slots; do the same so the
        # protocol does not depend on what our model leaves there.
        pred = np.where(pred_valid[..., None, None], pred, 0.0)
        candidate = np.ones_like(pred_valid)
    else:
        candidate = pred_valid
    if not np.all(np.isfinite(pred[candidate])):
        raise MetricsInputError("pcp.match_and_score: pred has NaN/inf joints in a used slot")
    pred = np.where(candidate[..., None, None], pred, 0.0)
    gt = np.where(gt_present[..., None, None], gt, 0.0)
    num_frames, num_actors = gt_present.shape

    # [F, A, K, 14]: every GT actor against every slot.
    joint_err = np.linalg.norm(gt[:, :, None] - pred[:, None], axis=-1)
    mean_err = np.where(candidate[:, None, :], joint_err.mean(axis=-1), np.inf)  # [F, A, K]
    has_candidate = candidate.any(axis=-1)  # [F]
    matched = gt_present & has_candidate[:, None]  # [F, A]
    if pred.shape[1] == 0:
        best = np.zeros((num_frames, num_actors), np.int64)
        match_pred = np.zeros_like(gt)
        joint_err_best = np.full((num_frames, num_actors, NUM_JOINTS14), np.inf)
    else:
        best = np.argmin(mean_err, axis=-1)  # [F, A], first minimum like np.argmin upstream
        match_pred = np.take_along_axis(pred, best[..., None, None], axis=1)  # [F, A, 14, 3]
        joint_err_best = np.take_along_axis(joint_err, best[..., None, None], axis=2)[:, :, 0]
        joint_err_best = np.where(matched[..., None], joint_err_best, np.inf)  # [F, A, 14]
    match_error = np.where(matched, joint_err_best.mean(axis=-1), np.inf)  # [F, A]

    pred_ext = _extend_with_hip_mid(match_pred)  # [F, A, 15, 3]
    gt_ext = _extend_with_hip_mid(gt)
    error_s = np.linalg.norm(pred_ext[..., _PART_START, :] - gt_ext[..., _PART_START, :], axis=-1)
    error_e = np.linalg.norm(pred_ext[..., _PART_END, :] - gt_ext[..., _PART_END, :], axis=-1)
    length = np.linalg.norm(gt_ext[..., _PART_START, :] - gt_ext[..., _PART_END, :], axis=-1)
    # Same arithmetic as the reference so boundary cases (== alpha * length) agree exactly.
    part_correct = ((error_s + error_e) / 2.0 <= alpha * length) & matched[..., None]
    return {
        "part_correct": part_correct,  # [F, A, 10]
        "match_error_mm": match_error,  # [F, A]
        "joint_error_mm": joint_err_best,  # [F, A, 14]
        "matched": matched,  # [F, A]
        "present": gt_present,  # [F, A]
    }


def _safe_mean(values: np.ndarray) -> float:
    return float(values.mean()) if values.size else float("nan")


def _percent(num: np.ndarray, den: np.ndarray) -> np.ndarray:
    num, den = np.asarray(num, np.float64), np.asarray(den, np.float64)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(den > 0, 100.0 * num / np.where(den > 0, den, 1.0), np.nan)


def summarize(records: dict, *, recall_threshold_mm=500.0,
              average_actors=DEFAULT_AVERAGE_ACTORS) -> dict:
    """Turns ``match_and_score`` records (frames concatenated) into the metric dict.

    Args:
      records: the dict returned by ``match_and_score`` (any number of frames).
      recall_threshold_mm: a match counts for recall iff its mean 14-joint error is below it.
      average_actors: actor indices whose PCP (and headline MPJPE) is averaged.

    Returns:
      A dict (rates in percent, errors in mm; see the module docstring):
        ``actor_pcp`` [A], ``pcp_average``, ``pcp_average_reference``, ``actor_frames`` [A],
        ``actor_part_pcp`` [A, 10], ``bone_group_pcp`` {group: [A]},
        ``bone_group_pcp_average`` {group: float}, ``recall_500`` (all actors, as the
        reference), ``actor_recall_500`` [A], ``mpjpe_mm``, ``actor_mpjpe_mm`` [A], the 8
        ``mpjpe_mm_*`` variants, ``num_actor_frames``, ``num_unmatched``.
    """
    present = records["present"]  # [F, A]
    num_actors = present.shape[1]
    average_actors = tuple(int(a) for a in average_actors)
    if any(a < 0 or a >= num_actors for a in average_actors):
        raise MetricsInputError(
            f"pcp.summarize: average_actors {average_actors} outside 0..{num_actors - 1}")
    frames = present.sum(axis=0)  # [A]
    correct = records["part_correct"].sum(axis=0)  # [A, 10]
    actor_pcp = _percent(correct.sum(axis=-1), NUM_PARTS * frames)  # [A]
    avg_pcp = actor_pcp[list(average_actors)]
    annotated = avg_pcp[np.isfinite(avg_pcp)]
    result = {
        "actor_pcp": actor_pcp,
        "pcp_average": _safe_mean(annotated),
        "pcp_average_reference": float(np.nan_to_num(avg_pcp, nan=0.0).mean()),
        "actor_frames": frames,
        "actor_part_pcp": _percent(correct, frames[:, None]),  # [A, 10]
        "bone_group_pcp": {},
        "bone_group_pcp_average": {},
    }
    for name, parts in BONE_GROUPS.items():
        group = _percent(correct[:, list(parts)].sum(axis=-1), frames * len(parts))  # [A]
        result["bone_group_pcp"][name] = group
        group_avg = group[list(average_actors)]
        result["bone_group_pcp_average"][name] = _safe_mean(group_avg[np.isfinite(group_avg)])

    match_error = records["match_error_mm"]  # [F, A]
    hit = present & (match_error < recall_threshold_mm)
    result["recall_500"] = float(_percent(hit.sum(), present.sum()))
    result["actor_recall_500"] = _percent(hit.sum(axis=0), frames)

    matched = records["matched"]
    body_error = records["joint_error_mm"][..., list(BODY_JOINTS)].mean(axis=-1)  # [F, A]
    in_average = np.zeros(num_actors, bool)
    in_average[list(average_actors)] = True
    actor_sets = {"avgactors": in_average, "allactors": np.ones(num_actors, bool)}
    joint_sets = {"j14": match_error, "j12": body_error}
    match_sets = {"all": matched, "lt500": matched & (match_error < recall_threshold_mm)}
    for actor_name, actor_mask in actor_sets.items():
        for joint_name, error in joint_sets.items():
            for match_name, keep in match_sets.items():
                use = keep & actor_mask[None, :]
                key = f"mpjpe_mm_{actor_name}_{joint_name}_{match_name}"
                result[key] = _safe_mean(error[use])
    result["mpjpe_mm"] = result["mpjpe_mm_avgactors_j14_all"]
    result["actor_mpjpe_mm"] = np.array(
        [_safe_mean(match_error[matched[:, a], a]) for a in range(num_actors)])
    result["num_actor_frames"] = int(present.sum())
    result["num_unmatched"] = int((present & ~matched).sum())
    return result


def pcp_metrics(pred, pred_valid, gt, gt_present, *, use_all_slots=False, alpha=0.5,
                recall_threshold_mm=500.0, average_actors=DEFAULT_AVERAGE_ACTORS) -> dict:
    """Shelf/Campus PCP3D, recall and MPJPE over a whole evaluation set (pure function).

    Args:
      pred: [F, K, 14, 3] predictions (14-joint order, ``coco17_to_joints14``), mm.
      pred_valid: [F, K] bool valid-slot mask (flag >= 0).
      gt: [F, A, 14, 3] GT joints, mm (metres x 1000 for ``actorsGT.mat``).
      gt_present: [F, A] bool, False where the actor's ``actorsGT.mat`` cell is empty.
      use_all_slots: False: VoxelPose protocol (valid slots only); True: released-VTP protocol
        (all K slots, invalid ones as zero poses).
      alpha: PCP threshold fraction of the GT part length (0.5).
      recall_threshold_mm: recall / ``lt500`` cut on the 14-joint match error (500 mm).
      average_actors: actors averaged for ``pcp_average`` and ``mpjpe_mm`` (0, 1, 2).

    Returns:
      The dict described in ``summarize``.

    References:
      VoxelPose / VTP ``lib/dataset/shelf.py`` and ``campus.py`` ``evaluate``;
      PROTOCOLS.md 5.1, 5.3.
    """
    records = match_and_score(pred, pred_valid, gt, gt_present,
                              use_all_slots=use_all_slots, alpha=alpha)
    return summarize(records, recall_threshold_mm=recall_threshold_mm,
                     average_actors=average_actors)


class PCPAccumulator:
    """Collects Shelf/Campus frames one at a time; ``result()`` gives the ``pcp_metrics`` dict.

    The number of prediction slots K may change from frame to frame; the number of GT actors
    A is fixed by the first frame.
    """

    def __init__(self, *, use_all_slots=False, alpha=0.5, recall_threshold_mm=500.0,
                 average_actors=DEFAULT_AVERAGE_ACTORS):
        self.use_all_slots = use_all_slots
        self.alpha = alpha
        self.recall_threshold_mm = recall_threshold_mm
        self.average_actors = tuple(average_actors)
        self._records = []

    def add(self, pred, pred_valid, gt, gt_present) -> None:
        """Adds one frame.

        Args:
          pred: [K, 14, 3] predictions (14-joint order), mm; a list of [14, 3] works too.
          pred_valid: [K] bool valid-slot mask.
          gt: [A, 14, 3] GT joints, mm.
          gt_present: [A] bool, True where the actor is annotated in this frame.
        """
        pred = np.asarray(pred, np.float64)
        pred_valid = np.asarray(pred_valid)
        if pred.size == 0:  # a frame without predictions: keep the [K, 14, 3] layout
            pred, pred_valid = pred.reshape((0, NUM_JOINTS14, 3)), pred_valid.astype(bool)
        gt_present = np.asarray(gt_present)
        if self._records and gt_present.shape != self._records[0]["present"].shape[1:]:
            raise MetricsInputError(
                f"PCPAccumulator.add: gt_present expected [{self._records[0]['present'].shape[1]}]"
                f" actors like the first frame, got {gt_present.shape}")
        self._records.append(match_and_score(
            pred[None], pred_valid[None], np.asarray(gt)[None], gt_present[None],
            use_all_slots=self.use_all_slots, alpha=self.alpha))

    def __len__(self) -> int:
        return len(self._records)

    def result(self) -> dict:
        """The metric dict (see ``summarize``) over all frames added so far."""
        if not self._records:
            raise MetricsInputError("PCPAccumulator.result: no frame was added")
        records = {k: np.concatenate([r[k] for r in self._records]) for k in self._records[0]}
        return summarize(records, recall_threshold_mm=self.recall_threshold_mm,
                         average_actors=self.average_actors)
