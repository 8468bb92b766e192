"""Tests for CMU Panoptic AP_K, recall@K, MPJPE@500 and recall@500."""

import json

import numpy as np
import pytest

from vtp_jax.metrics.joints14 import MetricsInputError
from vtp_jax.metrics.panoptic_ap import (
    PanopticAPAccumulator, average_precision, match_predictions, metrics_from_records,
    mpjpe_at, panoptic_metrics, recall_at,
)


# A constructed ranking over 4 GT bodies (listed by score; fed shuffled below):
#   score 0.9  gt 0  mpjpe 20  -> TP at every K
#   score 0.8  gt 1  mpjpe 40  -> FP at K = 25, TP at K >= 50
#   score 0.7  gt 0  mpjpe 10  -> duplicate of gt 0: FP although it is the most accurate
#   score 0.6  gt 2  mpjpe 20  -> TP
RANKING = np.array([[0.9, 0, 20.0], [0.8, 1, 40.0], [0.7, 0, 10.0], [0.6, 2, 20.0]])


def _records(order=(2, 0, 3, 1)):
    rows = RANKING[list(order)]
    return rows[:, 2], rows[:, 0], rows[:, 1].astype(int)


def test_ap_on_constructed_ranking():
    mpjpe, score, gt_id = _records()
    # K = 25: tp 1 0 0 1 -> precision 1, 1/2, 1/3, 1/2 -> monotone 1, .5, .5, .5;
    # recall .25 .25 .25 .5; AP = .25 * 1 + .25 * .5 = .375.
    assert average_precision(mpjpe, score, gt_id, 4, 25) == pytest.approx((37.5, 50.0))
    # K = 50: tp 1 1 0 1 -> precision 1, 1, 2/3, 3/4 -> monotone 1, 1, .75, .75;
    # recall .25 .5 .5 .75; AP = .25 + .25 + .25 * .75 = .6875.
    assert average_precision(mpjpe, score, gt_id, 4, 50) == pytest.approx((68.75, 75.0))
    # K = 10: strict '<', nothing is a TP.
    assert average_precision(mpjpe, score, gt_id, 4, 10) == (0.0, 0.0)
    out = metrics_from_records(mpjpe, score, gt_id, total_gt=4)
    assert out["ap_25"] == pytest.approx(37.5) and out["recall_150"] == pytest.approx(75.0)
    assert out["mean_ap"] == pytest.approx((37.5 + 5 * 68.75) / 6)
    # MPJPE@500: the greedy TPs 20, 40, 20 (the duplicate with 10 is not one).
    assert out["mpjpe_500_mm"] == pytest.approx(80.0 / 3)
    assert out["recall_500"] == pytest.approx(75.0)  # gt 0, 1, 2 of 4
    assert out["num_gt"] == 4 and out["num_records"] == 4


def test_greedy_is_by_score_not_by_error():
    # Give the accurate duplicate the top score: it takes gt 0, the 20 mm record becomes FP.
    mpjpe, score, gt_id = _records()
    score = np.where(mpjpe == 10.0, 0.95, score)
    # order: (gt0,10) TP, (gt0,20) FP, (gt1,40) FP at 25, (gt2,20) TP: same AP as above.
    assert average_precision(mpjpe, score, gt_id, 4, 25) == pytest.approx((37.5, 50.0))
    assert mpjpe_at(mpjpe, score, gt_id) == pytest.approx((10 + 40 + 20) / 3)


def test_perfect_and_empty():
    mpjpe, score, gt_id = np.zeros(3), np.array([0.5, 0.9, 0.1]), np.arange(3)
    assert average_precision(mpjpe, score, gt_id, 3, 25) == pytest.approx((100.0, 100.0))
    assert average_precision(np.zeros(0), np.zeros(0), np.zeros(0, int), 3, 25) == (0.0, 0.0)
    assert mpjpe_at(np.zeros(0), np.zeros(0), np.zeros(0, int)) == float("inf")
    assert np.isnan(recall_at(mpjpe, gt_id, 0))


def test_frame_matching_over_visible_joints_without_reassignment():
    gt = np.zeros((2, 15, 3))
    gt[1] += np.array([1000.0, 0.0, 0.0])
    vis = np.ones((2, 15), bool)
    vis[0, 4] = False
    pred = np.stack([gt[0].copy(), gt[0] + np.array([400.0, 0.0, 0.0]), gt[1]])
    pred[0, 4] += 5000.0  # only an invisible joint is wrong: mpjpe 0
    valid = np.array([True, True, False])  # the perfect copy of gt 1 is invalid
    mpjpe, score, nearest = match_predictions(pred, valid, np.array([0.9, 0.8, 0.7]), gt, vis)
    np.testing.assert_allclose(mpjpe, [0.0, 400.0])
    np.testing.assert_array_equal(nearest, [0, 0])  # 400 from gt 0, 600 from gt 1
    np.testing.assert_allclose(score, [0.9, 0.8])
    out = metrics_from_records(mpjpe, score, nearest, total_gt=2)
    # The 400 mm prediction stays on gt 0 (taken): gt 1 is never recalled.
    assert out["recall_500"] == 50.0 and out["mpjpe_500_mm"] == 0.0
    assert out["ap_25"] == pytest.approx(50.0)  # tp 1 0: AP = .5 * 1


def test_frames_without_gt_are_skipped():
    gt, vis = np.zeros((1, 15, 3)), np.ones((1, 15), bool)
    acc = PanopticAPAccumulator()
    acc.add(gt, np.array([True]), np.array([0.5]), gt, vis)
    base = acc.result()
    # A frame with predictions but no GT: upstream `continue`s, so no FP appears.
    acc.add(np.ones((2, 15, 3)), np.array([True, True]), np.array([0.9, 0.8]),
            np.zeros((0, 15, 3)), np.zeros((0, 15), bool))
    assert acc.result() == base
    assert base["ap_25"] == 100.0 and base["mean_ap"] == 100.0


def _reference_eval(frames):
    """Section 5.4 re-derived with loops, including upstream's 1e-5 terms (fractions)."""
    records, total_gt = [], 0
    for pred, valid, scores, gt, vis in frames:
        if len(gt) == 0:
            continue
        for k in range(len(pred)):
            if not valid[k]:
                continue
            errs = [np.mean(np.linalg.norm(pred[k][v] - g[v], axis=-1)) for g, v in zip(gt, vis)]
            records.append((float(scores[k]), float(min(errs)), total_gt + int(np.argmin(errs))))
        total_gt += len(gt)
    records.sort(key=lambda r: r[0], reverse=True)
    aps, recs = [], []
    for threshold in range(25, 155, 25):
        taken, tp = set(), []
        for _, err, gid in records:
            tp.append(err < threshold and gid not in taken)
            if tp[-1]:
                taken.add(gid)
        tp = np.array(tp, float)
        tpc, fpc = np.cumsum(tp), np.cumsum(1 - tp)
        rec, prec = tpc / (total_gt + 1e-5), tpc / (tpc + fpc + 1e-5)
        for n in range(len(prec) - 2, -1, -1):
            prec[n] = max(prec[n], prec[n + 1])
        prec, rec = np.concatenate([[0], prec, [0]]), np.concatenate([[0], rec, [1]])
        ap = sum((rec[i + 1] - rec[i]) * prec[i + 1] for i in range(len(rec) - 1)
                 if rec[i + 1] != rec[i])
        aps.append(ap)
        recs.append(rec[-2])
    taken, errs = set(), []
    for _, err, gid in records:
        if err < 500 and gid not in taken:
            taken.add(gid)
            errs.append(err)
    recall500 = len({gid for _, err, gid in records if err < 500}) / total_gt
    return aps, recs, np.mean(errs), recall500


def test_matches_loop_reference_on_random_frames():
    rng = np.random.default_rng(7)
    frames = []
    for f in range(8):
        num_gt = int(rng.integers(0, 4))
        gt = rng.normal(scale=300.0, size=(num_gt, 15, 3)) + rng.uniform(-3000, 3000, (num_gt,
                                                                                      1, 3))
        vis = rng.random((num_gt, 15)) < 0.85
        vis[:, 2] = True  # the root is always visible (bodies are kept on root confidence)
        src = rng.integers(0, max(num_gt, 1), size=5)
        # Per-slot noise: mean joint errors of about 1.6 x scale, spread over the thresholds.
        noise_scale = rng.choice([5.0, 20.0, 35.0, 60.0, 120.0], size=(5, 1, 1))
        pred = (gt[src] if num_gt else np.zeros((5, 15, 3))) + noise_scale * rng.normal(
            size=(5, 15, 3))
        frames.append((pred, rng.random(5) < 0.7, rng.random(5), gt, vis))
    acc = PanopticAPAccumulator()
    for frame in frames:
        acc.add(*frame)
    out = acc.result()
    aps, recs, mpjpe500, recall500 = _reference_eval(frames)
    assert 0 < out["ap_25"] < out["ap_150"]  # non-trivial
    for threshold, ap, rec in zip(range(25, 155, 25), aps, recs):
        assert out[f"ap_{threshold}"] == pytest.approx(100 * ap, abs=1e-3)
        assert out[f"recall_{threshold}"] == pytest.approx(100 * rec, abs=1e-3)
    assert out["mpjpe_500_mm"] == pytest.approx(mpjpe500, rel=1e-12)
    assert out["recall_500"] == pytest.approx(100 * recall500, rel=1e-12)

    # The padded pure function agrees with the accumulator.
    num_gt_max = max(len(f[3]) for f in frames)
    gt = np.zeros((len(frames), num_gt_max, 15, 3))
    gt_valid = np.zeros((len(frames), num_gt_max), bool)
    gt_vis = np.zeros((len(frames), num_gt_max, 15), bool)
    for i, (_, _, _, g, v) in enumerate(frames):
        gt[i, :len(g)], gt_valid[i, :len(g)], gt_vis[i, :len(g)] = g, True, v
    padded = panoptic_metrics(np.stack([f[0] for f in frames]), np.stack([f[1] for f in frames]),
                              np.stack([f[2] for f in frames]), gt, gt_valid, gt_vis)
    assert padded == out


def test_real_panoptic_ground_truth_against_itself(data_file):
    folder = data_file("panoptic/160906_band1/hdPose3d_stage1_coco19")
    acc = PanopticAPAccumulator()
    for path in sorted(folder.glob("body3DScene_*.json"))[:5]:
        bodies = json.loads(path.read_text())["bodies"]
        joints = np.array([np.reshape(b["joints19"], (19, 4))[:15] for b in bodies])
        if joints.size == 0:
            continue
        joints = joints[joints[:, 2, 3] > 0.1]  # keep bodies on root confidence
        gt, vis = joints[..., :3] * 10.0, joints[..., 3] > 0.1  # cm -> mm
        acc.add(gt, np.ones(len(gt), bool), np.linspace(1.0, 0.5, len(gt)), gt, vis)
    out = acc.result()
    assert out["num_gt"] > 0 and out["mean_ap"] == pytest.approx(100.0)
    assert out["mpjpe_500_mm"] == 0.0 and out["recall_500"] == 100.0


def test_bad_inputs_raise():
    gt, vis = np.zeros((1, 15, 3)), np.ones((1, 15), bool)
    with pytest.raises(MetricsInputError, match=r"pred expected \[K, J, 3\]"):
        match_predictions(np.zeros((2, 15)), np.ones(2, bool), np.ones(2), gt, vis)
    with pytest.raises(MetricsInputError, match="pred_valid expected bool"):
        match_predictions(np.zeros((2, 15, 3)), np.ones(2), np.ones(2), gt, vis)
    with pytest.raises(MetricsInputError, match=r"gt expected \[G, 15, 3\]"):
        match_predictions(np.zeros((2, 15, 3)), np.ones(2, bool), np.ones(2), gt[:, :14], vis)
    with pytest.raises(MetricsInputError, match="NaN/inf"):
        match_predictions(np.full((2, 15, 3), np.nan), np.ones(2, bool), np.ones(2), gt, vis)
    with pytest.raises(MetricsInputError, match="equal"):
        metrics_from_records(np.zeros(2), np.zeros(3), np.zeros(2, int), 2)
    with pytest.raises(MetricsInputError, match="pred_valid and scores expected"):
        panoptic_metrics(np.zeros((1, 2, 15, 3)), np.ones((1, 3), bool), np.ones((1, 2)),
                         gt[None], np.ones((1, 1), bool), vis[None])
    with pytest.raises(MetricsInputError, match="no frame with GT"):
        PanopticAPAccumulator().result()
