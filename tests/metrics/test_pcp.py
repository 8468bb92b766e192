"""Tests for Shelf/Campus PCP3D, recall@500 and MPJPE on hand-built cases and real GT."""

import numpy as np
import pytest
import scipy.io

from vtp_jax.metrics.joints14 import LIMBS, MetricsInputError
from vtp_jax.metrics.pcp import PCPAccumulator, pcp_metrics


# A stick figure (mm) with axis-aligned parts of known length:
# legs (parts 0-3) 400, arms (parts 4-7) 200, head [12, 13] (part 8) 200,
# torso hip-midpoint (0, 0, 800) -> neck (0, 0, 1400) (part 9) 600.
POSE = np.array([
    (-100, 0, 0), (-100, 0, 400), (-100, 0, 800),  # R ankle, knee, hip
    (100, 0, 800), (100, 0, 400), (100, 0, 0),  # L hip, knee, ankle
    (-300, 0, 1000), (-300, 0, 1200), (-300, 0, 1400),  # R wrist, elbow, shoulder
    (300, 0, 1400), (300, 0, 1200), (300, 0, 1000),  # L shoulder, elbow, wrist
    (0, 0, 1400), (0, 0, 1600),  # neck, head top
], dtype=np.float64)


def _actor(offset_x):
    return POSE + np.array([offset_x, 0.0, 0.0])


def _one_frame(pred, gt, pred_valid=None, gt_present=None):
    """Wraps one frame's [K, 14, 3] / [A, 14, 3] arrays into batched [1, ...] inputs."""
    pred, gt = np.asarray(pred, float), np.asarray(gt, float)
    if pred_valid is None:
        pred_valid = np.ones(pred.shape[0], bool)
    if gt_present is None:
        gt_present = np.ones(gt.shape[0], bool)
    return pred[None], np.asarray(pred_valid)[None], gt[None], np.asarray(gt_present)[None]


def _single(pred_pose, **kwargs):
    return pcp_metrics(*_one_frame(pred_pose[None], POSE[None]), average_actors=(0,), **kwargs)


def test_perfect_prediction_is_100_and_zero_error():
    out = _single(POSE)
    assert out["actor_pcp"][0] == 100.0 and out["pcp_average"] == 100.0
    assert out["recall_500"] == 100.0 and out["mpjpe_mm"] == 0.0
    assert all(v == 100.0 for v in out["bone_group_pcp_average"].values())


@pytest.mark.parametrize("shift, expected", [
    (100.0, 100.0),  # 100 <= 0.5 * 200: every part correct
    (150.0, 50.0),  # legs (4) + torso (1) correct, arms (4) + head (1) wrong
    (200.0, 50.0),  # exactly 0.5 * 400 for the legs: still correct (<=)
    (200.5, 10.0),  # legs now wrong, torso (300 allowed) correct
    (300.0, 10.0),  # exactly 0.5 * 600 for the torso: correct
    (300.5, 0.0),
])
def test_whole_body_shift_against_part_lengths(shift, expected):
    # Every part endpoint is off by `shift` so each part error is exactly `shift`.
    out = _single(POSE + np.array([0.0, shift, 0.0]))
    assert out["actor_pcp"][0] == pytest.approx(expected, abs=1e-12)
    assert out["mpjpe_mm"] == pytest.approx(shift)


def test_bone_group_breakdown_by_hand():
    out = _single(POSE + np.array([0.0, 150.0, 0.0]))
    groups = out["bone_group_pcp_average"]
    assert groups == {"Head": 0.0, "Torso": 100.0, "Upper arms": 0.0, "Lower arms": 0.0,
                      "Upper legs": 100.0, "Lower legs": 100.0}
    np.testing.assert_array_equal(out["actor_part_pcp"][0], [100] * 4 + [0] * 5 + [100])


def test_average_of_endpoints_not_strict():
    # Only the head top moves. Head part (length 200): endpoint errors 0 and d, mean d / 2.
    pred = POSE.copy()
    pred[13, 0] += 200.0  # mean 100 == 0.5 * 200: correct although one endpoint is 200 off
    assert _single(pred)["actor_pcp"][0] == 100.0
    pred[13, 0] += 0.01  # mean 100.005 > 100: only the head part is wrong -> 9/10
    assert _single(pred)["actor_pcp"][0] == pytest.approx(90.0)


def test_nearest_prediction_matching_is_not_exclusive():
    # Two actors 3 m apart, a single prediction on actor 0: both actors match it.
    gt = np.stack([_actor(0.0), _actor(3000.0)])
    out = pcp_metrics(*_one_frame(_actor(0.0)[None], gt), average_actors=(0, 1))
    np.testing.assert_array_equal(out["actor_pcp"], [100.0, 0.0])
    np.testing.assert_allclose(out["actor_mpjpe_mm"], [0.0, 3000.0])
    assert out["recall_500"] == 50.0
    # The lowest mean error wins, whatever the slot order.
    preds = np.stack([_actor(3000.0), _actor(50.0), _actor(0.0)])
    out = pcp_metrics(*_one_frame(preds, gt), average_actors=(0, 1))
    np.testing.assert_array_equal(out["actor_pcp"], [100.0, 100.0])
    np.testing.assert_allclose(out["actor_mpjpe_mm"], [0.0, 0.0])


def test_absent_actor_adds_nothing():
    gt = np.stack([_actor(0.0), np.full((14, 3), np.nan)])  # actor 1 absent: values ignored
    pred = (_actor(0.0) + np.array([0.0, 150.0, 0.0]))[None]
    out = pcp_metrics(*_one_frame(pred, gt, gt_present=[True, False]), average_actors=(0, 1))
    assert out["actor_pcp"][0] == 50.0 and np.isnan(out["actor_pcp"][1])
    np.testing.assert_array_equal(out["actor_frames"], [1, 0])
    assert out["pcp_average"] == 50.0  # only annotated actors enter the average
    assert out["pcp_average_reference"] == 25.0  # upstream's 1e-8 division: (50 + 0) / 2
    assert out["num_actor_frames"] == 1 and out["recall_500"] == 100.0


def test_average_uses_unrounded_actor_values():
    # Three actors 3 m apart over three frames; actor a has n_wrong[a] wrong parts in frame 0.
    n_wrong = (1, 2, 2)  # actor PCPs 29/30, 28/30, 28/30 -> 96.667, 93.333, 93.333
    acc = PCPAccumulator()
    for frame in range(3):
        gt = np.stack([_actor(3000.0 * a) for a in range(3)])
        pred = gt.copy()
        for a in range(3):
            if frame == 0:
                pred[a, 13, 0] += 400.0  # head part wrong (mean 200 > 100)
                if n_wrong[a] == 2:
                    pred[a, 6, 0] += 400.0  # right lower arm wrong as well
        acc.add(pred, np.ones(3, bool), gt, np.ones(3, bool))
    out = acc.result()
    np.testing.assert_allclose(out["actor_pcp"], [2900 / 30, 2800 / 30, 2800 / 30])
    assert out["pcp_average"] == pytest.approx(8500 / 90, abs=1e-12)  # 94.444...
    rounded = np.mean(np.round(out["actor_pcp"], 1))  # 94.433...: the TEMPO #5 slip
    assert abs(out["pcp_average"] - rounded) > 5e-3


def test_zero_slot_protocol_difference():
    # The only valid prediction is 2 m off; the zero pose at the origin (an invalid slot) is
    # closer to this GT, so only the released-VTP protocol matches it.
    gt = POSE[None]
    pred = np.stack([POSE + np.array([2000.0, 0.0, 0.0]), np.zeros((14, 3))])
    valid = np.array([True, False])
    zero_error = np.linalg.norm(POSE, axis=-1).mean()
    assert zero_error < 2000.0
    voxelpose = pcp_metrics(*_one_frame(pred, gt, valid), average_actors=(0,))
    vtp = pcp_metrics(*_one_frame(pred, gt, valid), use_all_slots=True, average_actors=(0,))
    assert voxelpose["mpjpe_mm"] == pytest.approx(2000.0)
    assert vtp["mpjpe_mm"] == pytest.approx(zero_error)
    # Invalid slots count as zero poses, whatever the model left in them.
    pred_garbage = np.stack([pred[0], POSE])  # a perfect pose in an invalid slot
    vtp_garbage = pcp_metrics(*_one_frame(pred_garbage, gt, valid), use_all_slots=True,
                              average_actors=(0,))
    assert vtp_garbage["mpjpe_mm"] == pytest.approx(zero_error)
    assert pcp_metrics(*_one_frame(pred_garbage, gt, valid),
                       average_actors=(0,))["mpjpe_mm"] == pytest.approx(2000.0)


def test_frame_without_valid_prediction():
    pred, valid = np.zeros((2, 14, 3)), np.zeros(2, bool)
    voxelpose = pcp_metrics(*_one_frame(pred, POSE[None], valid), average_actors=(0,))
    assert voxelpose["actor_pcp"][0] == 0.0 and voxelpose["recall_500"] == 0.0
    assert voxelpose["num_unmatched"] == 1 and np.isnan(voxelpose["mpjpe_mm"])
    vtp = pcp_metrics(*_one_frame(pred, POSE[None], valid), use_all_slots=True,
                      average_actors=(0,))
    assert vtp["num_unmatched"] == 0 and np.isfinite(vtp["mpjpe_mm"])
    # A frame with no slot at all, through the accumulator.
    acc = PCPAccumulator(average_actors=(0,))
    acc.add([], [], POSE[None], [True])
    acc.add(POSE[None], [True], POSE[None], [True])
    assert acc.result()["actor_pcp"][0] == 50.0


def test_mpjpe_variants_by_hand():
    # 4 actors (actor 3 = Shelf's 4th, outside the average), two frames.
    gt = np.stack([_actor(3000.0 * a) for a in range(4)])
    present = np.array([[True, False, False, True], [True, False, False, False]])
    pred = np.stack([gt.copy(), gt.copy()])  # [F=2, K=4, 14, 3]
    pred[0, 0, 13, 0] += 140.0  # actor 0, frame 0: 14-joint mean 10, body joints 0
    pred[0, 3] += np.array([0.0, 100.0, 0.0])  # actor 3: 100 everywhere
    pred[1, 0] += np.array([0.0, 0.0, 600.0])  # actor 0, frame 1: 600 (>= 500)
    out = pcp_metrics(pred, np.ones((2, 4), bool), np.stack([gt, gt]), present)
    assert out["mpjpe_mm_avgactors_j14_all"] == pytest.approx((10 + 600) / 2)
    assert out["mpjpe_mm"] == out["mpjpe_mm_avgactors_j14_all"]
    assert out["mpjpe_mm_avgactors_j14_lt500"] == pytest.approx(10.0)
    assert out["mpjpe_mm_avgactors_j12_all"] == pytest.approx((0 + 600) / 2)
    assert out["mpjpe_mm_avgactors_j12_lt500"] == pytest.approx(0.0)
    assert out["mpjpe_mm_allactors_j14_all"] == pytest.approx((10 + 600 + 100) / 3)
    assert out["mpjpe_mm_allactors_j14_lt500"] == pytest.approx((10 + 100) / 2)
    assert out["mpjpe_mm_allactors_j12_all"] == pytest.approx((0 + 600 + 100) / 3)
    assert out["mpjpe_mm_allactors_j12_lt500"] == pytest.approx((0 + 100) / 2)
    np.testing.assert_allclose(out["actor_mpjpe_mm"][[0, 3]], [305.0, 100.0])
    # Recall counts every actor, Shelf's 4th included (as upstream): 2 of 3 under 500 mm.
    assert out["recall_500"] == pytest.approx(200 / 3)


def _reference_loop(preds, valids, gts, presents, use_all_slots, alpha=0.5):
    """Section 5.1 re-derived with explicit loops, as fractions with upstream's 1e-8 terms."""
    num_actors = gts.shape[1]
    correct, total, bone = np.zeros(num_actors), np.zeros(num_actors), np.zeros((num_actors, 10))
    match, total_gt = 0, 0
    for pred, valid, gt_frame, present in zip(preds, valids, gts, presents):
        cand = [np.zeros((14, 3)) if not v else p for p, v in zip(pred, valid)] if use_all_slots \
            else [p for p, v in zip(pred, valid) if v]
        for a in range(num_actors):
            if not present[a]:
                continue
            gt = gt_frame[a]
            errs = [np.mean([np.linalg.norm(c[j] - gt[j]) for j in range(14)]) for c in cand]
            best = cand[int(np.argmin(errs))]
            match += min(errs) < 500
            total_gt += 1
            ends = list(LIMBS) + [("hip", 12)]
            for i, (s, e) in enumerate(ends):
                ps = (best[2] + best[3]) / 2 if s == "hip" else best[s]
                gs = (gt[2] + gt[3]) / 2 if s == "hip" else gt[s]
                total[a] += 1
                if (np.linalg.norm(ps - gs) + np.linalg.norm(best[e] - gt[e])) / 2.0 \
                        <= alpha * np.linalg.norm(gs - gt[e]):
                    correct[a] += 1
                    bone[a, i] += 1
    actor_pcp = correct / (total + 1e-8)
    groups = {"Head": [8], "Torso": [9], "Upper arms": [5, 6], "Lower arms": [4, 7],
              "Upper legs": [1, 2], "Lower legs": [0, 3]}
    bone_pcp = {k: bone[:, v].sum(-1) / (total / 10 * len(v) + 1e-8) for k, v in groups.items()}
    return actor_pcp, actor_pcp[:3].mean(), bone_pcp, match / (total_gt + 1e-8)


@pytest.mark.parametrize("use_all_slots", [False, True])
def test_vectorised_matches_loop_reference_and_accumulator(use_all_slots):
    rng = np.random.default_rng(3)
    num_frames, num_slots, num_actors = 6, 4, 4
    gt = np.stack([[_actor(2500.0 * a) + rng.normal(scale=30.0, size=(14, 3))
                    for a in range(num_actors)] for _ in range(num_frames)])
    present = rng.random((num_frames, num_actors)) < 0.8
    present[0] = True  # every actor annotated at least once
    # Slots: noisy copies of random actors (noise large enough to fail some parts).
    who = rng.integers(0, num_actors, size=(num_frames, num_slots))
    pred = gt[np.arange(num_frames)[:, None], who] + rng.normal(
        scale=60.0, size=(num_frames, num_slots, 14, 3))
    valid = rng.random((num_frames, num_slots)) < 0.7
    valid[:, 0] = True
    out = pcp_metrics(pred, valid, gt, present, use_all_slots=use_all_slots)
    actor_pcp, avg, bone_pcp, recall = _reference_loop(pred, valid, gt, present, use_all_slots)
    assert 0 < out["pcp_average"] < 100  # a non-trivial case
    np.testing.assert_allclose(out["actor_pcp"], 100 * actor_pcp, atol=1e-5)
    assert out["pcp_average"] == pytest.approx(100 * avg, abs=1e-5)
    assert out["recall_500"] == pytest.approx(100 * recall, abs=1e-5)
    for name, values in bone_pcp.items():
        np.testing.assert_allclose(out["bone_group_pcp"][name], 100 * values, atol=1e-5)
    acc = PCPAccumulator(use_all_slots=use_all_slots)
    for f in range(num_frames):
        acc.add(pred[f], valid[f], gt[f], present[f])
    acc_out = acc.result()
    for key, value in out.items():
        if isinstance(value, dict):
            for name in value:
                np.testing.assert_array_equal(acc_out[key][name], value[name])
        else:
            np.testing.assert_array_equal(acc_out[key], value)


def _load_actors_mm(path):
    """actorsGT.mat -> gt [F, A, 14, 3] mm and present [F, A] (empty cell = absent)."""
    cells = scipy.io.loadmat(path)["actor3D"]  # [1, A] cell of [F, 1] cells of [14, 3] m
    num_actors, num_frames = cells.shape[1], cells[0, 0].shape[0]
    gt = np.zeros((num_frames, num_actors, 14, 3))
    present = np.zeros((num_frames, num_actors), bool)
    for a in range(num_actors):
        for f in range(num_frames):
            cell = cells[0, a][f, 0]
            if cell.size:
                gt[f, a], present[f, a] = np.asarray(cell) * 1000.0, True
    return gt, present


@pytest.mark.parametrize("use_all_slots", [False, True])
def test_campus_ground_truth_against_itself(data_file, use_all_slots):
    gt, present = _load_actors_mm(data_file("voxelpose_fixtures/campus/actorsGT.mat"))
    assert present.any()
    # Predictions: the GT of the present actors, padded to 10 slots.
    pred = np.zeros((gt.shape[0], 10, 14, 3))
    pred[:, :gt.shape[1]] = gt
    valid = np.zeros((gt.shape[0], 10), bool)
    valid[:, :gt.shape[1]] = present
    out = pcp_metrics(pred, valid, gt, present, use_all_slots=use_all_slots)
    annotated = present.any(axis=0)
    np.testing.assert_array_equal(out["actor_pcp"][annotated], 100.0)
    assert out["pcp_average"] == 100.0 and out["recall_500"] == 100.0
    assert out["mpjpe_mm"] == 0.0 and out["mpjpe_mm_allactors_j14_all"] == 0.0
    assert out["num_actor_frames"] == present.sum()


def test_bad_inputs_raise():
    pred, valid, gt, present = _one_frame(POSE[None], POSE[None])
    with pytest.raises(MetricsInputError, match=r"pred expected \[F, K, 14, 3\]"):
        pcp_metrics(pred[..., :2], valid, gt, present)
    with pytest.raises(MetricsInputError, match="pred_valid expected bool"):
        pcp_metrics(pred, valid.astype(int), gt, present)
    with pytest.raises(MetricsInputError, match="gt_present expected bool"):
        pcp_metrics(pred, valid, gt, present[:, :0])
    with pytest.raises(MetricsInputError, match="pred has NaN/inf"):
        pcp_metrics(np.full_like(pred, np.nan), valid, gt, present)
    with pytest.raises(MetricsInputError, match="gt has NaN/inf"):
        pcp_metrics(pred, valid, np.full_like(gt, np.nan), present)
    with pytest.raises(MetricsInputError, match="average_actors"):
        pcp_metrics(pred, valid, gt, present)  # default actors 0..2 but only one actor
    acc = PCPAccumulator()
    with pytest.raises(MetricsInputError, match="no frame was added"):
        acc.result()
    acc.add(POSE[None], [True], POSE[None], [True])
    with pytest.raises(MetricsInputError, match="actors like the first frame"):
        acc.add(POSE[None], [True], np.stack([POSE, POSE]), [True, True])
