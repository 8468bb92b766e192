"""The 15-joint CMU Panoptic training path: COCO-17 -> Panoptic-15 conversion (checked on
the real Panoptic sample), synthetic scenes, detector noise and config validation in that
layout, and two train steps of ``configs/smoke.py:dataset=panoptic``."""

import dataclasses
import json

import numpy as np
import pytest

from configs import panoptic as panoptic_config
from configs import smoke
from vtp_jax import skeletons
from vtp_jax.data import detector_noise as dn
from vtp_jax.data import heatmaps as hm
from vtp_jax.data import panoptic, pipeline, rigs, synthetic
from vtp_jax.data.pose_sources import panoptic_joints19_to_coco17_mm
from vtp_jax.data.procedural_poses import procedural_pose_bank
from vtp_jax.geometry.cameras import stack_cameras
from vtp_jax.training import experiment


BANK = procedural_pose_bank(60, seed=0)
IO = dict(input_wh=(960, 512), heatmap_wh=(240, 128))  # px, the Panoptic configs'
DIRECT = [j for j in range(15) if j not in skeletons.PANOPTIC15_SYNTHESISED]  # copied joints
NECK, CENTRE = 0, skeletons.PANOPTIC15_ROOT


@pytest.fixture
def seq_dirs(data_file):
    root = data_file("panoptic/160906_band1/calibration_160906_band1.json").parent.parent
    return sorted(p for p in root.iterdir() if any(p.glob("calibration_*.json")))


@pytest.fixture
def panoptic_cams(seq_dirs):
    return stack_cameras(list(panoptic.read_sequence(seq_dirs[0]).cameras().values()))


# ----------------------------------------------------------------------------- layout


def test_layout_tables_agree_with_the_reader_and_coco():
    assert skeletons.PANOPTIC15_NAMES == panoptic.JOINTS15_NAMES == panoptic.JOINTS19_NAMES[:15]
    assert panoptic.ROOT_JOINT == skeletons.PANOPTIC15_ROOT
    assert skeletons.PANOPTIC15_NAMES[skeletons.PANOPTIC15_ROOT] == "body_center"
    names = skeletons.PANOPTIC15_NAMES
    for left, right in skeletons.PANOPTIC15_LEFT_RIGHT:
        assert names[left].startswith("l_") and names[right] == "r_" + names[left][2:]
    assert len(skeletons.PANOPTIC15_LEFT_RIGHT) * 2 + 3 == 15  # neck, nose, centre unpaired
    # The bones form one tree over the 15 joints.
    assert len(skeletons.PANOPTIC15_BONES) == 14
    reached, edges = {0}, set(skeletons.PANOPTIC15_BONES)
    while True:
        new = {b for a, b in edges if a in reached} | {a for a, b in edges if b in reached}
        if new <= reached:
            break
        reached |= new
    assert reached == set(range(15))
    # Copied joints carry the same name in both layouts.
    for j, c in enumerate(skeletons.PANOPTIC15_FROM_COCO17):
        assert (c < 0) == (j in skeletons.PANOPTIC15_SYNTHESISED)
        if c >= 0:
            assert skeletons.COCO17_NAMES[c] == names[j]
    # The inverse of the reader's joints19 -> COCO-17 mapping on the 13 shared joints.
    for j in DIRECT:
        assert panoptic.JOINTS19_TO_COCO17[skeletons.PANOPTIC15_FROM_COCO17[j]] == j


def _reference(coco, vis):
    """Loop reference of the documented rule."""
    out = np.zeros(coco.shape[:-2] + (15, 3))
    out_vis = np.zeros(coco.shape[:-2] + (15,), bool)
    for idx in np.ndindex(coco.shape[:-2]):
        c, v = coco[idx], vis[idx]
        for j, name in enumerate(skeletons.PANOPTIC15_NAMES):
            if name == "neck":
                out[idx + (j,)] = (c[5] + c[6]) / 2
                out_vis[idx + (j,)] = v[5] and v[6]
            elif name == "body_center":
                out[idx + (j,)] = (c[11] + c[12]) / 2
                out_vis[idx + (j,)] = v[11] and v[12]
            else:
                k = skeletons.COCO17_NAMES.index(name)
                out[idx + (j,)], out_vis[idx + (j,)] = c[k], v[k]
    return out, out_vis


def test_conversion_matches_loop_reference_and_vis_rule():
    rng = np.random.default_rng(0)
    coco = rng.normal(0, 500, (2, 3, 17, 3))
    vis = rng.random((2, 3, 17)) < 0.6
    out, out_vis = skeletons.panoptic15_from_coco17(coco, vis)
    assert out.shape == (2, 3, 15, 3) and out_vis.shape == (2, 3, 15) and out_vis.dtype == bool
    ref, ref_vis = _reference(coco, vis)
    np.testing.assert_allclose(out, ref, rtol=0, atol=1e-9)
    np.testing.assert_array_equal(out_vis, ref_vis)
    assert out_vis[..., NECK].any() and not out_vis[..., NECK].all()  # both cases exercised
    one, one_vis = skeletons.panoptic15_from_coco17(coco[0, 0], vis[0, 0])  # no leading axes
    np.testing.assert_array_equal(one, out[0, 0])
    np.testing.assert_array_equal(one_vis, out_vis[0, 0])


def test_conversion_bad_input_names_the_shape():
    with pytest.raises(skeletons.SkeletonError, match=r"\[\.\.\., 17, 3\].*\(4, 15, 3\)"):
        skeletons.panoptic15_from_coco17(np.zeros((4, 15, 3)), np.ones((4, 15), bool))
    with pytest.raises(skeletons.SkeletonError, match=r"vis expected shape \(4, 17\).*\(4, 15\)"):
        skeletons.panoptic15_from_coco17(np.zeros((4, 17, 3)), np.ones((4, 15), bool))


def test_conversion_on_the_panoptic_sample(seq_dirs):
    """joints19 -> COCO-17 -> 15 against the true 15 joints: shared joints exactly, the
    synthesised neck and body centre within a bound a bit above the measured error
    (docstring of ``panoptic15_from_coco17``)."""
    errors = {NECK: [], CENTRE: []}
    frames = 0
    for seq_dir in seq_dirs:
        for path in panoptic.read_sequence(seq_dir).frame_paths:
            joints19, _ = panoptic.read_panoptic_bodies(path)
            joints19 = joints19[panoptic.keep_bodies(joints19)]
            gt, gt_vis = panoptic.panoptic_to_world_mm(joints19)
            coco, coco_vis = panoptic_joints19_to_coco17_mm(joints19)
            out, out_vis = skeletons.panoptic15_from_coco17(coco, coco_vis)
            assert out.shape == gt.shape and out_vis.shape == gt_vis.shape
            np.testing.assert_array_equal(out[:, DIRECT].astype(np.float32), gt[:, DIRECT])
            np.testing.assert_array_equal(out_vis[:, DIRECT], gt_vis[:, DIRECT])
            for j, (a, b) in skeletons.PANOPTIC15_SYNTHESISED.items():
                np.testing.assert_array_equal(out_vis[:, j], coco_vis[:, a] & coco_vis[:, b])
                ok = out_vis[:, j] & gt_vis[:, j]
                errors[j].extend(np.linalg.norm(out[ok, j] - gt[ok, j], axis=-1))
            frames += 1
    assert frames == 40
    neck, centre = np.array(errors[NECK]), np.array(errors[CENTRE])
    assert len(neck) > 100 and len(centre) > 100
    assert neck.mean() < 10.0 and np.percentile(neck, 95) < 16.0  # measured 8.2 / 13.7 mm
    assert centre.mean() < 4.0 and np.percentile(centre, 95) < 0.5  # measured 3.0 / 0.005 mm


# ----------------------------------------------------------------------------- synthetic


def _exact_scene():
    config = synthetic.generic_scene_config(space=rigs.PANOPTIC_SPACE, num_people=(1, 1))
    return dataclasses.replace(config, amplitude_variant=None, person_dropout=0.0)


def _sample(cams, config, index, layout, noise=None, max_people=3):
    return synthetic.synthetic_sample(0, index, bank=BANK, cameras=cams, config=config,
                                      capture_grid=rigs.PANOPTIC_SPACE, max_people=max_people,
                                      noise=noise, joint_layout=layout, **IO)


def test_panoptic15_sample_schema_and_roots(panoptic_cams):
    config = synthetic.generic_scene_config(space=rigs.PANOPTIC_SPACE, num_people=(2, 3))
    noise = dn.DetectorNoise(limb_swap_prob=0.5, partial_person_prob=0.5,
                             false_positive_prob=1.0)
    people = 0
    for index in range(4):
        s = _sample(panoptic_cams, config, index, "panoptic15", noise=noise)
        assert s["joints_mm"].shape == (3, 15, 3) and s["joints_vis"].shape == (3, 15)
        assert s["heatmaps"].shape == (5, 15, 128, 240) and s["heatmaps"].dtype == np.float32
        valid = s["person_valid"]
        people += valid.sum()  # 0 when the first pose cannot fit the 2 m tall space
        np.testing.assert_array_equal(s["roots_mm"][valid], s["joints_mm"][valid, CENTRE])
        assert np.all(s["roots_mm"][~valid] == 0)
        assert np.all(s["heatmaps"] <= 1.0) and (s["heatmaps"].max() > 0.5 or not valid.any())
        # Placement is the COCO-17 sampler's: the same draws, then converted.
        rng = np.random.default_rng((0, index))
        coco, coco_vis = synthetic.sample_scene(rng, BANK, panoptic_cams, config,
                                                rigs.PANOPTIC_SPACE)
        ref, ref_vis = skeletons.panoptic15_from_coco17(coco, coco_vis)
        np.testing.assert_array_equal(s["joints_mm"][valid], ref.astype(np.float32))
        np.testing.assert_array_equal(s["joints_vis"][valid], ref_vis)
        # The CPN target peaks at the body centres.
        grid = rigs.PANOPTIC_SPACE
        for root in s["roots_mm"][valid]:
            idx = np.clip(np.round(np.asarray(grid.world_to_voxel(root))).astype(int), 0,
                          np.array(grid.shape) - 1)
            assert s["cpn_target"][tuple(idx)] > 0.75
    assert people >= 4


def test_panoptic15_heatmap_peaks_at_projected_joints(panoptic_cams, check_heatmap_peaks):
    checked = 0
    for index in range(4):
        s = _sample(panoptic_cams, _exact_scene(), index, "panoptic15")
        pairs = check_heatmap_peaks(panoptic_cams, s, IO)
        checked += sum(1 + (j in (NECK, CENTRE)) for _, j in pairs)
    assert checked > 40


def test_panoptic15_amplitudes_follow_the_coco_rules():
    a = synthetic._sample_amplitudes(np.random.default_rng(3), 50, "shelf", 15, "panoptic15")
    coco = hm.sample_amplitudes(np.random.default_rng(3), 50, "shelf", 17)
    source = synthetic._PANOPTIC15_AMPLITUDE_FROM_COCO17
    np.testing.assert_array_equal(a, coco[:, list(source)])
    assert len(set(source)) == 15  # independent draws per joint
    for j, c in enumerate(source):
        name = skeletons.PANOPTIC15_NAMES[j]
        # Synthesised joints take an eye's draw: the "other" rule, like the nose.
        assert skeletons.COCO17_NAMES[c] == name or (name in ("neck", "body_center")
                                                     and c in (1, 2))


def test_false_positive_is_converted(panoptic_cams):
    config = _exact_scene()
    uv17, vis17 = synthetic._false_positive_candidate(np.random.default_rng(5), BANK,
                                                      panoptic_cams, 1, config)
    uv15, vis15 = synthetic._false_positive_candidate(np.random.default_rng(5), BANK,
                                                      panoptic_cams, 1, config, "panoptic15")
    assert uv15.shape == (15, 2) and vis15.shape == (15,)
    src = np.array(skeletons.PANOPTIC15_FROM_COCO17)
    np.testing.assert_allclose(uv15[DIRECT], uv17[src[DIRECT]], atol=1e-6)
    # The neck is the shoulder midpoint in 3D, so it projects near their 2D midpoint.
    assert np.linalg.norm(uv15[NECK] - uv17[[5, 6]].mean(axis=0)) < 5.0


def test_render_views_rejects_a_wrong_joint_count(panoptic_cams):
    with pytest.raises(synthetic.SyntheticError, match=r"panoptic15.*\[n, 15, 3\]"):
        synthetic.render_views(np.random.default_rng(0), np.zeros((1, 17, 3)),
                               np.ones((1, 17), bool), panoptic_cams, _exact_scene(), **IO,
                               joint_layout="panoptic15")
    with pytest.raises(pipeline.PipelineError, match="joint_layout"):
        pipeline.SyntheticDataset(BANK, panoptic_cams, _exact_scene(), rigs.PANOPTIC_SPACE,
                                  **IO, joint_layout="h36m")


# ----------------------------------------------------------------------------- noise


def _tagged(num_people, num_joints):
    rng = np.random.default_rng(1)
    uv = rng.uniform(100, 900, (num_people, num_joints, 2))
    amp = np.tile(np.arange(num_joints, dtype=np.float64), (num_people, 1))  # joint tags
    return uv, np.ones((num_people, num_joints), bool), amp


def test_limb_swap_with_the_15_layout_swaps_the_right_joints():
    uv, vis, amp = _tagged(400, 15)
    noise = dataclasses.replace(dn.DetectorNoise.none(), limb_swap_prob=1.0)
    out_uv, _, out_amp = noise.apply(np.random.default_rng(0), uv, vis, amp,
                                     joint_layout="panoptic15")
    names = skeletons.PANOPTIC15_NAMES
    arm = [(names.index(f"l_{p}"), names.index(f"r_{p}")) for p in ("elbow", "wrist")]
    leg = [(names.index(f"l_{p}"), names.index(f"r_{p}")) for p in ("knee", "ankle")]
    assert arm == [(4, 10), (5, 11)] and leg == [(7, 13), (8, 14)]
    counts = {"arm": 0, "leg": 0}
    for p in range(400):
        expected = np.arange(15)
        moved = None
        for limb, pairs in (("arm", arm), ("leg", leg)):
            swapped = np.arange(15)
            for left, right in pairs:
                swapped[[left, right]] = [right, left]
            if np.array_equal(out_amp[p], swapped):
                moved, expected = limb, swapped
        assert moved is not None, out_amp[p]  # exactly one limb, every time (p = 1)
        counts[moved] += 1
        np.testing.assert_array_equal(out_uv[p], uv[p, expected])
    assert min(counts.values()) > 150


def test_truncation_with_the_15_layout_hides_the_lower_body():
    _, vis, _ = _tagged(400, 15)
    out = dn.truncate_people(np.random.default_rng(0), vis, 1.0,
                             **{k: getattr(dn.LIMB_GROUPS["panoptic15"], k)
                                for k in ("lower_legs", "lower_body")})
    legs, body = {7, 8, 13, 14}, {2, 6, 7, 8, 12, 13, 14}  # + body centre and hips
    hidden = [set(np.flatnonzero(~row)) for row in out]
    assert all(h in (legs, body) for h in hidden)
    assert 150 < sum(h == body for h in hidden) < 250


def test_noise_rejects_a_layout_mismatch():
    uv, vis, amp = _tagged(2, 17)
    with pytest.raises(dn.DetectorNoiseError, match=r"'panoptic15' has 15 joints.*\(2, 17, 2\)"):
        dn.DetectorNoise().apply(np.random.default_rng(0), uv, vis, amp,
                                 joint_layout="panoptic15")
    with pytest.raises(dn.DetectorNoiseError, match="joint_layout must be one of"):
        dn.DetectorNoise().apply(np.random.default_rng(0), uv, vis, amp, joint_layout="j17")
    assert set(dn.LIMB_GROUPS) == set(skeletons.JOINT_LAYOUTS)


# ----------------------------------------------------------------------------- configs


def test_validate_config_checks_num_joints_against_the_layout():
    config = smoke.get_config("dataset=panoptic")
    assert config.data.joint_layout == "panoptic15" and config.data.num_joints == 15
    experiment.validate_config(config)
    config.data.num_joints = 17
    with pytest.raises(experiment.ConfigError,
                       match=r"num_joints=17 does not match.*'panoptic15'.*15 joints"):
        experiment.validate_config(config)
    config = smoke.get_config()
    config.data.num_joints = 15
    with pytest.raises(experiment.ConfigError, match=r"num_joints=15.*'coco17'.*17 joints"):
        experiment.validate_config(config)
    config.data.joint_layout = "mpi15"
    with pytest.raises(experiment.ConfigError, match=r"joint_layout='mpi15'"):
        experiment.validate_config(config)


def test_panoptic_cpu_config_builds_noisy_15_joint_scenes(data_dir, seq_dirs, monkeypatch):
    monkeypatch.setenv("VTP_DATA_DIR", str(data_dir))
    config = panoptic_config.get_config("cpu,pose_bank=bank.npz")
    assert config.data.pose_source == "bank.npz"
    config = panoptic_config.get_config("cpu")
    assert (config.data.scene, config.data.joint_layout, config.data.noise.enabled,
            config.model.use_gt_roots) == ("generic", "panoptic15", True, True)
    assert not panoptic_config.get_config("cpu,noise=0").data.noise.enabled
    assert panoptic_config.get_config().data.joint_layout == "panoptic15"
    cameras, _ = experiment.build_cameras(config)
    experiment.validate_config(config, cameras)
    config.data.procedural_num_poses = 60
    dataset = experiment.build_dataset(config, cameras, experiment.build_pose_bank(config),
                                       seed=0)
    assert dataset.joint_layout == "panoptic15" and dataset.noise is not None
    assert dataset.scene_config.name == "generic"
    s = dataset.sample(0)
    assert s["heatmaps"].shape == (5, 15, 128, 240) and s["joints_mm"].shape == (5, 15, 3)


def test_smoke_panoptic_trains_two_steps(data_dir, seq_dirs, tmp_path, monkeypatch):
    monkeypatch.setenv("VTP_DATA_DIR", str(data_dir))
    config = smoke.get_config("dataset=panoptic,steps=2")
    result = experiment.train_and_evaluate(config, tmp_path)
    metrics = [json.loads(line) for line in (tmp_path / "metrics.jsonl").read_text().splitlines()]
    losses = [m["loss"] for m in metrics if "loss" in m]
    assert [m["step"] for m in metrics if "loss" in m] == [1, 2]
    assert all(np.isfinite(losses)) and losses[0] > 0
    assert result["frames"] == 2 and 0.0 <= result["ap_150"] <= 100.0
