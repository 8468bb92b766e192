"""Tests for vtp_jax.data.synthetic on the real Shelf and Campus calibrations."""

import dataclasses

import numpy as np
import pytest

from vtp_jax.data import rigs, synthetic
from vtp_jax.data.calibration import load_calibration
from vtp_jax.data.detector_noise import DetectorNoise
from vtp_jax.data.procedural_poses import procedural_pose_bank
from vtp_jax.geometry.cameras import stack_cameras


BANK = procedural_pose_bank(200, seed=0)
SHELF_IO = dict(input_wh=(800, 608), heatmap_wh=(200, 152))
CAMPUS_IO = dict(input_wh=(800, 640), heatmap_wh=(200, 160))


@pytest.fixture
def shelf_cams(data_file):
    path = data_file("calibration/calibration_shelf.json")
    return stack_cameras(list(load_calibration(path).values()))


@pytest.fixture
def campus_cams(data_file):
    path = data_file("calibration/calibration_campus.json")
    return stack_cameras(list(load_calibration(path).values()))


def _sample(cams, config, grid, index, seed=0, noise=None, io=SHELF_IO, max_people=10):
    return synthetic.synthetic_sample(seed, index, bank=BANK, cameras=cams, config=config,
                                      capture_grid=grid, max_people=max_people, noise=noise,
                                      **io)


def test_schema_and_determinism(shelf_cams):
    a = _sample(shelf_cams, synthetic.SHELF_SCENE, rigs.SHELF_SPACE, 3, noise=DetectorNoise())
    b = _sample(shelf_cams, synthetic.SHELF_SCENE, rigs.SHELF_SPACE, 3, noise=DetectorNoise())
    c = _sample(shelf_cams, synthetic.SHELF_SCENE, rigs.SHELF_SPACE, 4, noise=DetectorNoise())
    schema = {"heatmaps": ((5, 17, 152, 200), np.float32), "roots_mm": ((10, 3), np.float32),
              "joints_mm": ((10, 17, 3), np.float32), "joints_vis": ((10, 17), bool),
              "person_valid": ((10,), bool), "cpn_target": ((80, 80, 20), np.float32)}
    assert set(a) == set(schema)
    for k, (shape, dtype) in schema.items():
        assert a[k].shape == shape and a[k].dtype == dtype, k
        np.testing.assert_array_equal(a[k], b[k])
    assert not np.array_equal(a["heatmaps"], c["heatmaps"])
    d = _sample(shelf_cams, synthetic.SHELF_SCENE, rigs.SHELF_SPACE, 3, seed=1)
    assert not np.array_equal(a["joints_mm"], d["joints_mm"])
    assert a["heatmaps"].min() >= 0 and a["heatmaps"].max() <= 1


def _ground_boxes(sample):
    n = sample["person_valid"].sum()
    return [synthetic._ground_bbox(sample["joints_mm"][i, :, :2].astype(np.float64),
                                   sample["joints_vis"][i]) for i in range(n)]


def test_shelf_placement_rules(shelf_cams):
    counts = []
    for index in range(25):
        s = _sample(shelf_cams, synthetic.SHELF_SCENE, rigs.SHELF_SPACE, index)
        n = int(s["person_valid"].sum())
        counts.append(n)
        np.testing.assert_array_equal(s["person_valid"], np.arange(10) < n)
        assert not s["joints_mm"][n:].any() and not s["roots_mm"][n:].any()
        roots = s["roots_mm"][:n]
        np.testing.assert_allclose(roots, s["joints_mm"][:n, [11, 12]].mean(axis=1), atol=1e-3)
        # Centres come from the box, or N(500, 50) mm per axis away from another centre.
        for i in range(n):
            in_box = -1000 <= roots[i, 0] <= 2000 and -1600 <= roots[i, 1] <= 1600
            offsets = np.abs(roots[:, :2] - roots[i, :2])
            near = np.any(np.all((offsets > 250) & (offsets < 750), axis=1))
            assert in_box or near, (index, i, roots)
        boxes = _ground_boxes(s)
        for i in range(n):
            for j in range(i):
                assert synthetic.ground_iou(boxes[i], boxes[j][None])[0] < 0.01
    assert 1 <= min(counts) and max(counts) <= 5 and len(set(counts)) >= 3


def test_heights_kept_and_rotation_about_mid_hip(shelf_cams):
    rng = np.random.default_rng((0, 0))
    config = dataclasses.replace(synthetic.SHELF_SCENE, num_people=(1, 1))
    joints, vis = synthetic.sample_scene(rng, BANK, shelf_cams, config, rigs.SHELF_SPACE)
    rng = np.random.default_rng((0, 0))
    rng.integers(1, 2)
    original = BANK.poses_mm[rng.integers(0, len(BANK), 1)][0].astype(np.float64)
    np.testing.assert_allclose(joints[0, :, 2], original[:, 2])
    # A rotation about z plus a translation keeps every horizontal distance.
    d_new = np.linalg.norm(joints[0, :, None, :2] - joints[0, None, :, :2], axis=-1)
    d_old = np.linalg.norm(original[:, None, :2] - original[None, :, :2], axis=-1)
    np.testing.assert_allclose(d_new, d_old, atol=1e-6)


def test_campus_two_views_see_centre(campus_cams):
    for index in range(15):
        s = _sample(campus_cams, synthetic.CAMPUS_SCENE, rigs.CAMPUS_SPACE, index, io=CAMPUS_IO)
        n = int(s["person_valid"].sum())
        assert 1 <= n <= 9
        centres = s["roots_mm"][:n].astype(np.float64).copy()
        centres[:, 2] = 1000.0
        seen = synthetic.views_seeing(campus_cams, centres, 10.0)
        assert np.all(seen >= 2)


def test_two_view_rule_is_a_switch_for_shelf(shelf_cams):
    strict = dataclasses.replace(synthetic.SHELF_SCENE, min_views=5, view_margin_px=10.0)
    for index in range(8):
        s = _sample(shelf_cams, strict, rigs.SHELF_SPACE, index)
        centres = s["roots_mm"][s["person_valid"]].astype(np.float64).copy()
        centres[:, 2] = 1000.0
        assert np.all(synthetic.views_seeing(shelf_cams, centres, 10.0) >= 5)


def test_inside_space_switch(shelf_cams):
    small = rigs.SHELF_SPACE.with_center((450.0, -320.0, 1000.0))
    config = dataclasses.replace(synthetic.SHELF_SCENE, box_x_mm=(-4000.0, 4500.0),
                                 box_y_mm=(-4000.0, 4000.0), require_inside_space=True)
    lo = np.asarray(small.center_mm) - np.asarray(small.size_mm) / 2
    hi = np.asarray(small.center_mm) + np.asarray(small.size_mm) / 2
    for index in range(8):
        s = _sample(shelf_cams, config, small, index)
        pts = s["joints_mm"][s["person_valid"]][s["joints_vis"][s["person_valid"]]]
        assert np.all(pts >= lo - 1e-3) and np.all(pts <= hi + 1e-3)


def test_inside_space_xy_only_keeps_people_taller_than_the_space(shelf_cams):
    # A 1.2 m high space (z 0..1200): with the z check (3 axes) nobody whose visible
    # joints reach above it can be placed; with x, y only (the generic preset) people are.
    low = rigs.SHELF_SPACE.with_center((450.0, -320.0, 600.0))
    low = type(low)(low.center_mm, (low.size_mm[0], low.size_mm[1], 1200.0), low.shape)
    config = dataclasses.replace(synthetic.SHELF_SCENE, require_inside_space=True)
    counts = {}
    for axes in (2, 3):
        cfg = dataclasses.replace(config, inside_space_axes=axes)
        counts[axes] = [int(_sample(shelf_cams, cfg, low, i)["person_valid"].sum())
                        for i in range(6)]
    assert sum(counts[3]) == 0 and min(counts[2]) >= 1
    with pytest.raises(synthetic.SyntheticError, match="inside_space_axes"):
        dataclasses.replace(config, inside_space_axes=1)


def test_truncation_stops_the_scene(shelf_cams):
    # A 1 mm box: everyone overlaps the first person, so only one can be placed.
    config = dataclasses.replace(synthetic.SHELF_SCENE, num_people=(5, 5), box_x_mm=(0.0, 1.0),
                                 box_y_mm=(0.0, 1.0), uniform_prob=1.0, max_tries=5)
    s = _sample(shelf_cams, config, rigs.SHELF_SPACE, 0)
    assert s["person_valid"].sum() == 1


def _exact(config):
    return dataclasses.replace(config, num_people=(1, 1), amplitude_variant=None,
                               person_dropout=0.0)


def test_heatmap_peaks_at_projected_joints(shelf_cams, check_heatmap_peaks):
    config = _exact(synthetic.SHELF_SCENE)
    checked = 0
    for index in range(4):
        s = _sample(shelf_cams, config, rigs.SHELF_SPACE, index)
        checked += len(check_heatmap_peaks(shelf_cams, s, SHELF_IO))
    assert checked > 100


def test_target_maxima_at_roots(shelf_cams):
    for index in range(6):
        s = _sample(shelf_cams, synthetic.SHELF_SCENE, rigs.SHELF_SPACE, index)
        for root in s["roots_mm"][s["person_valid"]]:
            idx = np.asarray(rigs.SHELF_SPACE.world_to_voxel(root))
            if np.any(idx < 0) or np.any(idx > np.asarray(rigs.SHELF_SPACE.shape) - 1):
                continue  # roots outside the space (the reference does not check)
            nearest = tuple(np.round(idx).astype(int))
            lo = [max(i - 1, 0) for i in nearest]
            local = s["cpn_target"][lo[0]:nearest[0] + 2, lo[1]:nearest[1] + 2,
                                    lo[2]:nearest[2] + 2]
            peak = np.unravel_index(np.argmax(local), local.shape)
            assert np.all(np.abs(np.add(lo, peak) - idx) <= 1.0)
            assert local.max() > 0.75


def test_visibility_2d_rules(shelf_cams):
    wh = np.asarray(shelf_cams.image_wh)[0]
    uv = np.array([[[10.0, 10.0], [-0.5, 10.0], [wh[0] - 1, wh[1] - 1], [wh[0] - 0.5, 5.0]]])
    uv = np.broadcast_to(uv, (5, 1, 4, 2))
    front = np.ones((5, 1, 4), bool)
    front[1, 0, 0] = False
    vis = synthetic.visibility_2d(shelf_cams, uv, front, SHELF_IO["input_wh"])
    np.testing.assert_array_equal(vis[0, 0], [True, False, True, False])
    assert not vis[1, 0, 0]


def test_ground_iou_hand_values_and_disjoint_boxes():
    box = np.array([0.0, 0.0, 2.0, 2.0])
    others = np.array([[1.0, 1.0, 3.0, 3.0], [0.0, 0.0, 2.0, 2.0], [5.0, 5.0, 6.0, 6.0],
                       [3.0, 3.0, 4.0, 4.0]])
    np.testing.assert_allclose(synthetic.ground_iou(box, others), [1 / 7, 1.0, 0.0, 0.0])


def test_generic_preset_with_default_rig():
    cams = rigs.default_rig(4)
    space = rigs.space_for_rig(cams)
    config = synthetic.generic_scene_config(cams)
    assert config.min_views == 2 and config.require_inside_space
    assert config.inside_space_axes == 2  # people may reach above the space
    lo = (np.asarray(space.center_mm) - np.asarray(space.size_mm) / 2)[:2]
    hi = (np.asarray(space.center_mm) + np.asarray(space.size_mm) / 2)[:2]
    for index in range(4):
        s = _sample(cams, config, space, index, io=dict(input_wh=(800, 608),
                                                        heatmap_wh=(200, 152)))
        valid = s["person_valid"]
        pts = s["joints_mm"][valid][s["joints_vis"][valid]][:, :2]
        assert np.all(pts >= lo - 1e-3) and np.all(pts <= hi + 1e-3)
        centres = s["roots_mm"][valid].astype(np.float64).copy()
        centres[:, 2] = 1000.0
        assert np.all(synthetic.views_seeing(cams, centres, 10.0) >= 2)


def test_bad_config():
    with pytest.raises(synthetic.SyntheticError, match="num_people"):
        dataclasses.replace(synthetic.SHELF_SCENE, num_people=(3, 2))
    with pytest.raises(synthetic.SyntheticError, match="amplitude_variant"):
        dataclasses.replace(synthetic.SHELF_SCENE, amplitude_variant="bogus")
    with pytest.raises(synthetic.SyntheticError, match="box_x_mm"):
        dataclasses.replace(synthetic.SHELF_SCENE, box_x_mm=(5.0, 5.0))


def test_max_people_too_small(shelf_cams):
    with pytest.raises(synthetic.SyntheticError, match="max_people"):
        _sample(shelf_cams, synthetic.SHELF_SCENE, rigs.SHELF_SPACE, 0, max_people=3)
