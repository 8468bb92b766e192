"""Tests for vtp_jax.data.detector_noise: each augmentation's rate / statistics."""

import numpy as np
import pytest

from vtp_jax.data import detector_noise as dn


def _people(num_people, num_joints=17):
    rng = np.random.default_rng(123)
    uv = rng.uniform(100, 900, (num_people, num_joints, 2))
    return uv, np.ones((num_people, num_joints), bool), np.ones((num_people, num_joints))


def test_jitter_statistics():
    uv, _, _ = _people(3000)
    out = dn.jitter_joints(np.random.default_rng(0), uv, 2.5)
    delta = out - uv
    assert delta.mean() == pytest.approx(0.0, abs=0.02)
    assert delta.std() == pytest.approx(2.5, rel=0.01)


def test_missed_joint_rate_only_removes():
    vis = np.random.default_rng(1).random((4000, 17)) < 0.7
    out = dn.drop_joints(np.random.default_rng(0), vis, 0.1)
    assert not np.any(out & ~vis)
    assert 1 - out[vis].mean() == pytest.approx(0.1, abs=0.005)


def test_limb_swap_rate_and_pairs():
    uv, vis, amp = _people(20000)
    amp = amp * np.arange(17)[None]  # tag joints so swaps are visible in amplitude too
    out_uv, out_vis, out_amp = dn.swap_limbs(np.random.default_rng(0), uv, vis, amp, 0.1)
    arm = np.all(out_uv[:, [7, 9]] == uv[:, [8, 10]], axis=(1, 2))
    leg = np.all(out_uv[:, [13, 15]] == uv[:, [14, 16]], axis=(1, 2))
    assert not np.any(arm & leg)
    assert np.mean(arm | leg) == pytest.approx(0.1, abs=0.006)
    assert np.mean(arm) == pytest.approx(0.05, abs=0.005)
    np.testing.assert_array_equal(out_amp[arm][:, [7, 8]], np.tile([8, 7], (arm.sum(), 1)))
    # Everything else is untouched, and the input is not modified in place.
    untouched = [j for j in range(17) if j not in (7, 8, 9, 10, 13, 14, 15, 16)]
    np.testing.assert_array_equal(out_uv[:, untouched], uv[:, untouched])
    np.testing.assert_array_equal(out_uv[~(arm | leg)], uv[~(arm | leg)])
    assert np.all(amp[:, 7] == 7)


def test_partial_people_rate():
    _, vis, _ = _people(20000)
    out = dn.truncate_people(np.random.default_rng(0), vis, 0.2)
    lost = ~out.all(axis=1)
    assert lost.mean() == pytest.approx(0.2, abs=0.01)
    hips_lost = ~out[:, 11] & lost
    assert hips_lost.sum() / lost.sum() == pytest.approx(0.5, abs=0.03)
    assert np.all(out[:, :11])  # the upper body is always kept
    assert not np.any(out[lost][:, [13, 14, 15, 16]])


def test_false_positive_rate_and_amplitude():
    uv, vis, amp = _people(2)
    cand = np.full((17, 2), 50.0)
    rng = np.random.default_rng(0)
    added, amps = 0, []
    for _ in range(4000):
        o_uv, o_vis, o_amp = dn.add_false_positive(rng, uv, vis, amp, cand, None, 0.25,
                                                   (0.2, 0.5))
        if len(o_uv) == 3:
            added += 1
            np.testing.assert_array_equal(o_uv[2], cand)
            amps.append(o_amp[2])
    assert added / 4000 == pytest.approx(0.25, abs=0.02)
    amps = np.concatenate(amps)
    assert amps.min() >= 0.2 and amps.max() <= 0.5
    assert amps.mean() == pytest.approx(0.35, abs=0.01)
    with pytest.raises(dn.DetectorNoiseError, match="candidate_uv"):
        dn.add_false_positive(rng, uv, vis, amp, cand[:5], None, 1.0)


def test_apply_is_seeded_and_none_is_identity():
    uv, vis, amp = _people(5)
    noise = dn.DetectorNoise(jitter_std_px=3.0, missed_joint_prob=0.2, limb_swap_prob=0.3,
                             partial_person_prob=0.3, false_positive_prob=0.5)
    cand = np.full((17, 2), 300.0)
    a = noise.apply(np.random.default_rng(7), uv, vis, amp, cand, None)
    b = noise.apply(np.random.default_rng(7), uv, vis, amp, cand, None)
    for x, y in zip(a, b):
        np.testing.assert_array_equal(x, y)
    assert not np.array_equal(a[0][:5], uv)
    same = dn.DetectorNoise.none().apply(np.random.default_rng(7), uv, vis, amp, cand, None)
    for x, y in zip(same, (uv, vis, amp)):
        np.testing.assert_array_equal(x, y)


def test_apply_rates_over_many_draws():
    uv, vis, amp = _people(1)
    noise = dn.DetectorNoise(jitter_std_px=0.0, missed_joint_prob=0.05, limb_swap_prob=0.0,
                             partial_person_prob=0.0, false_positive_prob=0.1)
    rng = np.random.default_rng(3)
    lens, missed = [], []
    for _ in range(3000):
        o_uv, o_vis, _ = noise.apply(rng, uv, vis, amp, np.zeros((17, 2)), None)
        lens.append(len(o_uv))
        missed.append(1 - o_vis[0].mean())
    assert np.mean(np.array(lens) == 2) == pytest.approx(0.1, abs=0.015)
    assert np.mean(missed) == pytest.approx(0.05, abs=0.005)


@pytest.mark.parametrize("kwargs, match", [
    (dict(jitter_std_px=-1.0), "jitter_std_px"),
    (dict(missed_joint_prob=1.5), "missed_joint_prob"),
    (dict(false_positive_amplitude=(0.6, 0.2)), "false_positive_amplitude"),
])
def test_bad_parameters(kwargs, match):
    with pytest.raises(dn.DetectorNoiseError, match=match):
        dn.DetectorNoise(**kwargs)


def test_apply_bad_shapes():
    uv, vis, amp = _people(2)
    with pytest.raises(dn.DetectorNoiseError, match="joints_uv"):
        dn.DetectorNoise().apply(np.random.default_rng(0), uv[..., :1], vis, amp)
