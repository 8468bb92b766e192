"""Tests for vtp_jax.data.heatmaps: sigma, rendering, augmentations, root target."""

import numpy as np
import pytest

from vtp_jax.data import heatmaps as hm
from vtp_jax.geometry import transforms
from vtp_jax.geometry.voxels import VoxelGrid


def _reference_render(uv, vis, amp, wh, sigma):
    """Pixel-loop reference: the Gaussian of each joint in a +-3 sigma square window."""
    width, height = wh
    out = np.zeros((uv.shape[1], height, width))
    for p in range(uv.shape[0]):
        for j in range(uv.shape[1]):
            if not vis[p, j]:
                continue
            cu, cv = int(uv[p, j, 0]), int(uv[p, j, 1])
            for y in range(height):
                for x in range(width):
                    if abs(x - cu) <= 3 * sigma[p] and abs(y - cv) <= 3 * sigma[p]:
                        g = amp[p, j] * np.exp(-((x - cu) ** 2 + (y - cv) ** 2)
                                               / (2 * sigma[p] ** 2))
                        out[j, y, x] = max(out[j, y, x], g)
    return np.clip(out, 0, 1)


@pytest.mark.parametrize("side, expected", [(10.0, 3 * np.sqrt(2) * 48 / 96),
                                            (100.0, 3 * np.sqrt(2) * 100 / 96),
                                            (150.0, 4.41941738 * 1.5),
                                            (400.0, 3 * np.sqrt(2) * 192 / 96)])
def test_sigma_formula_hand_values(side, expected):
    uv = np.array([[[0.0, 0.0], [side / 2, side], [side / 3, 1.0]]])
    vis = np.ones((1, 3), bool)
    np.testing.assert_allclose(hm.person_sigma_px(uv, vis), [expected], rtol=1e-6)


def test_sigma_range_and_invisible_joints_ignored():
    uv = np.array([[[10.0, 10.0], [70.0, 20.0], [500.0, 500.0]],
                   [[0.0, 0.0], [1.0, 1.0], [2.0, 2.0]]])
    vis = np.array([[True, True, False], [False, False, False]])
    sigma = hm.person_sigma_px(uv, vis)
    # Person 0: L = 60 (the far joint is invisible); person 1: nothing visible.
    np.testing.assert_allclose(sigma, [3 * np.sqrt(2) * 60 / 96, 0.0])
    lo = hm.person_sigma_px(np.zeros((1, 2, 2)), np.ones((1, 2), bool))
    hi = hm.person_sigma_px(np.array([[[0.0, 0.0], [1e4, 0.0]]]), np.ones((1, 2), bool))
    np.testing.assert_allclose([lo[0], hi[0]], [2.1213203, 8.4852814], rtol=1e-6)


def test_render_matches_pixel_loop_reference():
    rng = np.random.default_rng(0)
    wh = (40, 30)
    uv = rng.uniform(-3, 43, (3, 4, 2))
    vis = rng.random((3, 4)) < 0.8
    amp = rng.uniform(0.2, 1.3, (3, 4))
    got = hm.render_heatmaps(uv, vis, amp, wh)
    sigma = hm.person_sigma_px(uv, vis)
    want = _reference_render(uv, vis, amp, wh, sigma)
    assert got.shape == (4, 30, 40) and got.dtype == np.float32
    np.testing.assert_allclose(got, want, atol=1e-6)


def test_render_fixed_sigma_and_peak_location():
    uv = np.array([[[12.7, 8.2], [30.1, 20.9]]])
    got = hm.render_heatmaps(uv, np.ones((1, 2), bool), np.array([[0.7, 1.0]]), (40, 30),
                             sigma_px=2.0)
    for j, (u, v) in enumerate([(12, 8), (30, 20)]):
        assert np.unravel_index(np.argmax(got[j]), got[j].shape) == (v, u)
    assert got[0, 8, 12] == pytest.approx(0.7)
    # +-3 sigma window: 6 px away is inside, 7 px away is outside.
    assert got[1, 20, 36] == pytest.approx(np.exp(-36 / 8), rel=1e-5)
    assert got[1, 20, 37] == 0.0
    want = _reference_render(uv, np.ones((1, 2), bool), np.array([[0.7, 1.0]]), (40, 30), [2.0])
    np.testing.assert_allclose(got, want, atol=1e-6)


def test_render_max_over_people_and_clip():
    uv = np.array([[[10.0, 10.0]], [[12.0, 10.0]]])
    vis = np.ones((2, 1), bool)
    amp = np.array([[1.4], [0.8]])
    both = hm.render_heatmaps(uv, vis, amp, (30, 20), sigma_px=3.0)
    each = [hm.render_heatmaps(uv[i:i + 1], vis[i:i + 1], amp[i:i + 1], (30, 20), sigma_px=3.0)
            for i in range(2)]
    np.testing.assert_array_equal(both, np.maximum(*each))
    assert both.max() == 1.0 and both.min() == 0.0


def test_render_skips_invisible_and_clips_at_border():
    uv = np.array([[[0.0, 0.0], [5.0, 5.0], [-20.0, 3.0]]])
    vis = np.array([[True, False, True]])
    got = hm.render_heatmaps(uv, vis, None, (10, 10), sigma_px=2.0)
    assert got[0, 0, 0] == pytest.approx(1.0)
    assert got[1].max() == 0.0
    assert got[2].max() == 0.0  # window entirely outside the heatmap


def test_out_buffer_is_filled_in_place():
    buf = np.zeros((1, 10, 10), np.float32)
    res = hm.render_heatmaps(np.array([[[4.0, 4.0]]]), np.ones((1, 1), bool), None, (10, 10),
                             out=buf)
    assert res is buf and buf[0, 4, 4] == pytest.approx(1.0)


@pytest.mark.parametrize("args, match", [
    ((np.zeros((2, 3)), np.ones((2, 3), bool), None, (10, 10)), "joints_uv_hm"),
    ((np.zeros((2, 3, 2)), np.ones((2, 4), bool), None, (10, 10)), "visible"),
    ((np.zeros((2, 3, 2)), np.ones((2, 3), bool), np.ones(3), (10, 10)), "amplitude"),
    ((np.zeros((2, 3, 2)), np.ones((2, 3), bool), None, (0, 10)), "heatmap_wh"),
    ((np.full((1, 1, 2), np.nan), np.ones((1, 1), bool), None, (10, 10)), "NaN"),
])
def test_render_bad_input(args, match):
    with pytest.raises(hm.HeatmapError, match=match):
        hm.render_heatmaps(*args)


# Expected means: E[base] = 0.6 * 0.9 + 0.4 = 0.94, then x (1 - p + p * factor).
_EXPECTED = {
    "shelf": {7: 0.94 * 0.95, 13: 0.94 * 0.95, 9: 0.94 * 0.92, 16: 0.94 * 0.92,
              0: 0.94 * 0.975, 11: 0.94 * 0.975},
    "campus": {7: 0.94 * 0.95, 10: 0.94 * 0.92, 13: 0.94 * 0.975, 15: 0.94 * 0.975,
               0: 0.94 * 0.975},
}


@pytest.mark.parametrize("variant", ["shelf", "campus"])
def test_amplitude_statistics(variant):
    amp = hm.sample_amplitudes(np.random.default_rng(1), 40000, variant)
    assert amp.shape == (40000, 17)
    for joint, mean in _EXPECTED[variant].items():
        assert amp[:, joint].mean() == pytest.approx(mean, abs=0.004), (variant, joint)
    # Exactly 1.0 only when neither the base draw nor the group factor fired.
    p_group = {"shelf": 0.1, "campus": 0.05}[variant]
    assert np.mean(amp[:, 14] == 1.0) == pytest.approx(0.4 * (1 - p_group), abs=0.01)
    base = amp[(amp > 0.75) & (amp != 1.0)]
    assert base.mean() == pytest.approx(0.9, abs=0.003)
    assert base.std() == pytest.approx(0.03, abs=0.003)


def test_amplitude_is_seeded_and_checks_variant():
    a = hm.sample_amplitudes(np.random.default_rng(5), 3, "shelf")
    b = hm.sample_amplitudes(np.random.default_rng(5), 3, "shelf")
    np.testing.assert_array_equal(a, b)
    with pytest.raises(hm.HeatmapError, match="variant"):
        hm.sample_amplitudes(np.random.default_rng(0), 3, "panoptic")


def test_person_dropout_rate():
    keep = hm.sample_person_keep(np.random.default_rng(2), 100000)
    assert 1 - keep.mean() == pytest.approx(0.05, abs=0.003)
    with pytest.raises(hm.HeatmapError, match="dropout"):
        hm.sample_person_keep(np.random.default_rng(2), 3, dropout=1.5)


def test_numpy_letterbox_matches_transforms():
    uv = np.array([[0.0, 0.0], [1031.0, 775.0], [500.3, 200.7]])
    for image_wh, input_wh, heat_wh in [((1032, 776), (800, 608), (200, 152)),
                                        ((360, 288), (800, 640), (200, 160)),
                                        ((1920, 1080), (960, 512), (240, 128))]:
        want = np.asarray(transforms.image_to_heatmap(uv.astype(np.float32), image_wh,
                                                      input_wh, heat_wh))
        got = hm.image_to_heatmap_np(uv, image_wh, input_wh, heat_wh)
        np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-3)


def test_detection_heatmaps_score_vs_campus_amplitude():
    det = np.zeros((1, 17, 3))
    det[0, :, 0] = np.linspace(300, 700, 17)
    det[0, :, 1] = np.linspace(100, 700, 17)
    det[0, :, 2] = np.linspace(0.1, 0.9, 17)
    shelf = hm.render_detection_heatmaps(det, (1032, 776), (800, 608), (200, 152),
                                         use_score=True)
    campus = hm.render_detection_heatmaps(det, (1032, 776), (800, 608), (200, 152),
                                          use_score=False)
    uv_hm = hm.image_to_heatmap_np(det[0, :, :2], (1032, 776), (800, 608), (200, 152))
    for j in range(17):
        v, u = np.unravel_index(np.argmax(campus[j]), campus[j].shape)
        assert (u, v) == (int(uv_hm[j, 0]), int(uv_hm[j, 1]))
        assert shelf[j].max() == pytest.approx(det[0, j, 2], rel=1e-6)
        assert campus[j].max() == pytest.approx(1.0)
    with pytest.raises(hm.HeatmapError, match="detections"):
        hm.render_detection_heatmaps(det[..., :2], (1032, 776), (800, 608), (200, 152),
                                     use_score=True)


def test_detection_heatmaps_real_shelf_predictions(data_file):
    from vtp_jax.data import shelf_campus
    path = data_file("voxelpose_fixtures/shelf/pred_shelf_maskrcnn_hrnet_coco.pkl")
    frames = shelf_campus.read_detections(path, num_cameras=5)
    frame = frames[sorted(frames)[0]]
    det = frame.view(0)
    assert det.shape[0] > 0
    maps = hm.render_detection_heatmaps(det, (1032, 776), (800, 608), (200, 152),
                                        use_score=True)
    assert maps.shape == (17, 152, 200)
    # Every joint map peaks at most at the best score of that joint.
    assert np.all(maps.max(axis=(1, 2)) <= det[:, :, 2].max(axis=0) + 1e-6)
    assert maps.max() > 0.5


_GRID = VoxelGrid(center_mm=(0.0, 0.0, 800.0), size_mm=(4000.0, 3000.0, 2000.0), shape=(21, 16, 11))


def test_root_target_against_brute_force():
    roots = np.array([[100.0, -300.0, 900.0], [1500.0, 1200.0, 300.0], [9e3, 9e3, 9e3]])
    valid = np.array([True, True, False])
    got = hm.root_target(roots, valid, _GRID)
    coords = np.asarray(_GRID.coordinates_mm(), np.float64)  # [X, Y, Z, 3]
    want = np.zeros(_GRID.shape)
    for r in roots[valid]:
        d = coords - r
        inside = np.all(np.abs(d) <= 600.0, axis=-1)
        want = np.maximum(want, np.where(inside, np.exp(-(d ** 2).sum(-1) / (2 * 200.0 ** 2)),
                                         0.0))
    assert got.shape == _GRID.shape and got.dtype == np.float32
    np.testing.assert_allclose(got, want, atol=1e-6)


def test_root_target_peaks_at_root_voxel():
    node = np.asarray(_GRID.voxel_to_world(np.array([5.0, 7.0, 3.0])), np.float64)
    got = hm.root_target(node[None], np.array([True]), _GRID)
    assert np.unravel_index(np.argmax(got), got.shape) == (5, 7, 3)
    assert got.max() == pytest.approx(1.0)
    empty = hm.root_target(np.zeros((2, 3)), np.zeros(2, bool), _GRID)
    assert empty.max() == 0.0


def test_root_target_bad_input():
    with pytest.raises(hm.HeatmapError, match="roots_mm"):
        hm.root_target(np.zeros((2, 2)), np.ones(2, bool), _GRID)
    with pytest.raises(hm.HeatmapError, match="sigma_mm"):
        hm.root_target(np.zeros((1, 3)), np.ones(1, bool), _GRID, sigma_mm=0.0)
