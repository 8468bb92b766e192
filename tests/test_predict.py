"""The ``vtp-predict`` CLI on the Shelf calibration + VoxelPose fixture detections.

One tiny checkpoint (configs/smoke.py, 3 steps: the session's shared ``smoke_run``,
copied) serves the module. Its ``config.json`` gets ``model.threshold = 0`` so every
proposal slot is valid: the barely trained CPN scores far below the trained threshold,
and with no valid people the schema and pose-equality checks below would have nothing
to compare.
"""

import dataclasses
import json
import os
import shutil
import subprocess
import sys
import warnings
from unittest import mock

import jax
import numpy as np
import pytest

from vtp_jax import predict
from vtp_jax.data import detections as det_lib
from vtp_jax.data.calibration import load_calibration, save_calibration_voxelpose
from vtp_jax.data.rig_checks import panoptic_axis_change
from vtp_jax.data.shelf_campus import read_detections
from vtp_jax.geometry.space import estimate_capture_space
from vtp_jax.geometry.voxels import VoxelGrid
from vtp_jax.metrics.joints14 import coco17_to_joints14
from vtp_jax.models import kernel_cache
from vtp_jax.training import experiment

from conftest import REPO_ROOT

CALIBRATION = "calibration/calibration_shelf.json"
DETECTIONS = "voxelpose_fixtures/shelf/pred_shelf_maskrcnn_hrnet_coco.pkl"


@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory, smoke_run):
    workdir = tmp_path_factory.mktemp("predict_ckpt") / "run"
    shutil.copytree(smoke_run[0], workdir)  # the shared run stays as it was
    path = workdir / "config.json"
    config = json.loads(path.read_text())
    config["model"]["threshold"] = 0.0
    path.write_text(json.dumps(config))
    return workdir


@pytest.fixture
def shelf(data_file):
    """(calibration path, detections path, cameras dict, detections dict)."""
    calib, dets = data_file(CALIBRATION), data_file(DETECTIONS)
    cameras = load_calibration(calib)
    return calib, dets, cameras, read_detections(dets, num_cameras=len(cameras))


@pytest.fixture(scope="module")
def worked_example(checkpoint, tmp_path_factory):
    """The README example as a subprocess: (out dir, completed process)."""
    from conftest import data_dir_path

    data = data_dir_path()
    if not (data / CALIBRATION).is_file() or not (data / DETECTIONS).is_file():
        pytest.skip(f"real data missing under {data}")
    out = tmp_path_factory.mktemp("worked_example")
    env = dict(os.environ, JAX_COMPILATION_CACHE_DIR=str(REPO_ROOT / ".jax_cache"),
               JAX_PLATFORMS="cpu")
    proc = subprocess.run(
        [sys.executable, "-m", "vtp_jax.predict", "--checkpoint", str(checkpoint),
         "--calibration", str(data / CALIBRATION), "--detections", str(data / DETECTIONS),
         "--out", str(out / "poses.json"), "--npz", str(out / "poses.npz"),
         "--viz", str(out / "viz"), "--video", "--no-progress"],
        cwd=REPO_ROOT, env=env, capture_output=True, text=True, timeout=300)
    return out, proc


def _run_main(capsys, argv):
    """(exit code, stdout, stderr) of ``predict.main(argv)``."""
    try:
        with warnings.catch_warnings():
            # In this process JAX has started long before main() sets its memory policy.
            warnings.filterwarnings("ignore", "vtp_jax.host_memory.keep_freed_host_memory",
                                    RuntimeWarning)
            code = predict.main(argv)
    except SystemExit as e:
        code = e.code
    captured = capsys.readouterr()
    return code, captured.out, captured.err


def _common_args(checkpoint, calibration, detections, out):
    return ["--checkpoint", str(checkpoint), "--calibration", str(calibration),
            "--detections", str(detections), "--out", str(out), "--no-progress"]


# ----------------------------------------------------------------------------- (a)


def test_worked_example_schema_npz_and_figures(worked_example, shelf):
    out, proc = worked_example
    assert proc.returncode == 0, proc.stderr
    _, _, cameras, _ = shelf
    doc = json.loads((out / "poses.json").read_text())
    assert doc["format"] == "vtp-poses-v1" and doc["units"] == "mm"
    assert doc["cameras"] == list(cameras)
    assert doc["checkpoint_step"] == 3
    space = doc["space"]
    assert {"center_mm", "size_mm", "shape"} <= set(space)
    assert len(space["center_mm"]) == len(space["size_mm"]) == len(space["shape"]) == 3
    # Estimated from the rig (no override): the estimate's centre, the trained pitch.
    center, size = estimate_capture_space(cameras, min_views=2)
    np.testing.assert_allclose(space["center_mm"], center, atol=1e-3)
    assert np.all(np.asarray(space["size_mm"]) >= np.asarray(size) - 1e-6)
    trained = VoxelGrid((0.0, 0.0, 1000.0), (8000.0, 8000.0, 2000.0), (16, 16, 8))
    np.testing.assert_allclose(space["voxel_mm"], trained.pitch_mm, rtol=1e-6)
    assert "voxel size changed" not in proc.stderr

    z = np.load(out / "poses.npz")
    num_frames, k = 3, 3  # fixture frames, smoke max_proposals
    assert z["frames"].tolist() == [0, 1, 2]
    assert z["joints_coco17"].shape == (num_frames, k, 17, 3)
    assert z["joints14"].shape == (num_frames, k, 14, 3)
    assert z["scores"].shape == z["valid"].shape == (num_frames, k)
    assert z["valid"].dtype == bool and z["valid"].all()  # threshold 0 (module docstring)
    np.testing.assert_allclose(z["joints14"], coco17_to_joints14(z["joints_coco17"], "campus"),
                               atol=1e-2)

    assert [f["frame"] for f in doc["frames"]] == [0, 1, 2]
    for f, frame in enumerate(doc["frames"]):
        people = frame["people"]
        assert len(people) == int(z["valid"][f].sum())
        for slot, person in zip(np.flatnonzero(z["valid"][f]), people):
            assert set(person) == {"score", "joints_coco17", "joints14"}
            assert isinstance(person["score"], float)
            j17, j14 = np.asarray(person["joints_coco17"]), np.asarray(person["joints14"])
            assert j17.shape == (17, 3) and j14.shape == (14, 3)
            assert np.isfinite(j17).all()
            np.testing.assert_allclose(j17, z["joints_coco17"][f, slot], atol=1e-3)
            # Joints lie near the capture box (a 2 m cube around a proposal inside it).
            lo = np.asarray(space["center_mm"]) - np.asarray(space["size_mm"]) / 2 - 1000.0
            hi = np.asarray(space["center_mm"]) + np.asarray(space["size_mm"]) / 2 + 1000.0
            assert np.all((j17 >= lo) & (j17 <= hi))

    for frame in (0, 1, 2):
        for name in ("scene", "views", "cpn"):
            path = out / "viz" / f"{name}_{frame}.png"
            assert path.is_file() and path.stat().st_size > 0, path
    assert (out / "viz" / "views.mp4").stat().st_size > 0


# ----------------------------------------------------------------------------- (b)


def _assert_same_detections(a, b):
    assert sorted(a) == sorted(b)
    for f in a:
        for field in ("poses", "scores", "count", "missing"):
            np.testing.assert_allclose(getattr(a[f], field), getattr(b[f], field), atol=1e-4,
                                       err_msg=f"frame {f}, {field}")


def test_generic_json_gives_the_same_poses(worked_example, shelf, checkpoint, tmp_path):
    calib, _, cameras, dets = shelf
    path = tmp_path / "detections.json"
    det_lib.write_detections_json(path, dets, cameras=list(cameras))
    frames = predict.predict_poses(checkpoint, calib, path, progress=False)
    expected = json.loads((worked_example[0] / "poses.json").read_text())["frames"]
    assert [f["frame"] for f in frames] == [f["frame"] for f in expected]
    for got, want in zip(frames, expected):
        assert len(got["people"]) == len(want["people"]) > 0
        for p, q in zip(got["people"], want["people"]):
            np.testing.assert_allclose(p["joints_coco17"], q["joints_coco17"], atol=1e-2)
            np.testing.assert_allclose(p["joints14"], q["joints14"], atol=1e-2)
            assert p["score"] == pytest.approx(q["score"], rel=1e-4, abs=1e-7)


def test_folder_and_coco_formats_read_like_the_pickle(shelf, tmp_path):
    _, _, cameras, dets = shelf
    names = list(cameras)
    folder = tmp_path / "per_camera"
    folder.mkdir()
    for v, name in enumerate(names):
        one = {f: det_lib.FrameDetections(d.poses[v:v + 1], d.scores[v:v + 1],
                                          d.count[v:v + 1], d.missing[v:v + 1])
               for f, d in dets.items()}
        det_lib.write_detections_json(folder / f"{name}.json", one, cameras=[name])
    _assert_same_detections(predict.load_detections(folder, cameras), dets)

    results, image_map = [], {}
    for f, d in dets.items():
        for v, name in enumerate(names):
            image_id = 100 * f + v
            image_map[str(image_id)] = [f, name]
            for pose, score in zip(d.view(v), d.scores[v]):
                results.append({"image_id": image_id, "category_id": 1,
                                "keypoints": pose.reshape(-1).tolist(), "score": float(score)})
    coco, map_path = tmp_path / "coco.json", tmp_path / "image_map.json"
    coco.write_text(json.dumps(results))
    map_path.write_text(json.dumps(image_map))
    _assert_same_detections(predict.load_detections(coco, cameras, image_map=map_path), dets)
    with pytest.raises(predict.PredictError, match="--image-map"):
        predict.load_detections(coco, cameras)
    (folder / "cam_x.json").write_text("{}")
    with pytest.raises(predict.PredictError, match="cam_x.json"):
        predict.load_detections(folder, cameras)


# ----------------------------------------------------------------------------- (c)


def test_metres_calibration_exits_2(checkpoint, shelf, tmp_path, capsys):
    _, dets_path, cameras, _ = shelf
    metres = {n: dataclasses.replace(c, T=np.asarray(c.T) / 1000.0) for n, c in cameras.items()}
    save_calibration_voxelpose(metres, tmp_path / "calib_m.json")
    code, _, err = _run_main(capsys, _common_args(checkpoint, tmp_path / "calib_m.json",
                                                  dets_path, tmp_path / "p.json"))
    assert code == 2
    assert "units_metres" in err and "metres" in err and "mm" in err
    assert not (tmp_path / "p.json").exists()


def test_y_vertical_world_exits_2_with_axis_hint(checkpoint, shelf, tmp_path, capsys):
    _, dets_path, cameras, _ = shelf
    save_calibration_voxelpose(panoptic_axis_change(cameras, up="+y"), tmp_path / "y.json")
    code, _, err = _run_main(capsys, _common_args(checkpoint, tmp_path / "y.json", dets_path,
                                                  tmp_path / "p.json"))
    assert code == 2
    assert "world_not_z_up" in err and "z up" in err and "axis change" in err


def test_one_camera_exits_2(checkpoint, shelf, tmp_path, capsys):
    _, dets_path, cameras, _ = shelf
    save_calibration_voxelpose({"0": cameras["0"]}, tmp_path / "one.json")
    code, _, err = _run_main(capsys, _common_args(checkpoint, tmp_path / "one.json", dets_path,
                                                  tmp_path / "p.json"))
    assert code == 2
    assert "1 camera(s)" in err and "at least 2" in err


def test_detections_outside_image_warn_and_still_predict(checkpoint, shelf, tmp_path, capsys):
    calib, _, cameras, dets = shelf
    w = float(cameras["0"].image_wh[0])
    shifted = {}
    for f, d in dets.items():
        poses = d.poses.copy()
        poses[..., 0] += 0.45 * w  # a resized-image mistake: many joints off the right edge
        shifted[f] = d._replace(poses=poses)
    path = tmp_path / "shifted.json"
    det_lib.write_detections_json(path, shifted, cameras=list(cameras))
    code, _, err = _run_main(capsys, _common_args(checkpoint, calib, path, tmp_path / "p.json")
                             + ["--max-frames", "1"])
    assert code == 0, err
    assert "[warning] detections_outside_image" in err
    assert len(json.loads((tmp_path / "p.json").read_text())["frames"]) == 1


# ----------------------------------------------------------------------------- (d)


def test_space_override_and_voxel_size_warning(checkpoint, shelf, tmp_path, capsys):
    calib, dets_path, _, _ = shelf
    center, size = [500.0, -300.0, 1000.0], [6000.0, 6000.0, 2000.0]
    code, _, err = _run_main(capsys, _common_args(checkpoint, calib, dets_path,
                                                  tmp_path / "p.json")
                             + ["--space-center", *map(str, center), "--space-size",
                                *map(str, size), "--max-voxels", "1000", "--max-frames", "1"])
    assert code == 0, err
    assert "voxel size changed" in err
    space = json.loads((tmp_path / "p.json").read_text())["space"]
    np.testing.assert_allclose(space["center_mm"], center)
    assert np.all(np.asarray(space["size_mm"]) >= np.asarray(size) - 1e-6)
    assert np.prod(space["shape"]) <= 1000
    trained_pitch = VoxelGrid((0.0, 0.0, 1000.0), (8000.0, 8000.0, 2000.0), (16, 16, 8)).pitch_mm
    assert np.all(np.asarray(space["voxel_mm"]) > np.asarray(trained_pitch))


def test_resolve_space_keeps_pitch_and_fills_missing_parts(shelf):
    _, _, cameras, _ = shelf
    trained = VoxelGrid((0.0, 0.0, 1000.0), (8000.0, 8000.0, 2000.0), (16, 16, 8))
    est_center, _ = estimate_capture_space(cameras, min_views=2)
    grid, warning = predict.resolve_space(cameras, trained, size_mm=(4000.0, 4000.0, 2000.0))
    assert warning is None
    np.testing.assert_allclose(grid.center_mm, est_center)
    np.testing.assert_allclose(grid.pitch_mm, trained.pitch_mm)
    assert all(n % 4 == 0 for n in grid.shape)
    with pytest.raises(predict.PredictError, match="space size"):
        predict.resolve_space(cameras, trained, center_mm=(0.0, 0.0, 1000.0),
                              size_mm=(1.0, 2.0))


# ------------------------------------------------------ evaluation predictions and figures


def _same(a: dict, b: dict) -> bool:
    """Equal results, NaN == NaN (per-actor metrics are NaN for absent actors)."""
    return json.dumps(a, sort_keys=True, default=str) == json.dumps(b, sort_keys=True, default=str)


def test_evaluation_predictions_leave_results_unchanged(checkpoint, data_file, tmp_path):
    from vtp_jax import evaluation

    config = predict.load_run_config(checkpoint)
    variables, _ = experiment.restore_variables(config, checkpoint)
    release = data_file(DETECTIONS).parent
    plain = evaluation.evaluate_release(config, variables, data_dir=release, dataset="shelf")
    programs = experiment._predict._cache_size()
    result, preds = evaluation.evaluate_release(config, variables, data_dir=release,
                                                dataset="shelf", return_predictions=True)
    assert _same(result, plain)
    assert experiment._predict._cache_size() == programs  # the rebuilt model: no new trace
    f, k = len(preds["frames"]), int(config.model.max_proposals)
    assert preds["joints_mm"].shape == (f, k, 17, 3) and preds["valid"].shape == (f, k)
    assert preds["gt_joints_mm"].shape[0] == f and preds["gt_joints_mm"].shape[2:] == (14, 3)
    assert preds["root_volume"].shape == (f,) + tuple(preds["grid"].shape)
    assert list(preds["cameras"]) == ["0", "1", "2", "3", "4"]

    seq, calib = data_file("campus_seq1"), data_file("calibration/calibration_campus.json")
    kwargs = dict(seq_dir=seq, calibration=calib, frames=[350, 351])
    plain = evaluation.evaluate_campus_projected(config, variables, **kwargs)
    result, preds = evaluation.evaluate_campus_projected(config, variables,
                                                         return_predictions=True, **kwargs)
    assert _same(result, plain)
    assert preds["frames"] == [350, 351] and preds["gt_present"].shape[0] == 2
    paths = predict.write_eval_figures(tmp_path, preds)
    assert sorted(p.name for p in paths) == sorted(
        f"{n}_{f}.png" for n in ("scene", "views", "cpn") for f in (350, 351))
    assert all(p.stat().st_size > 0 for p in paths)


def test_predict_fn_reuses_its_program_for_another_calibration(checkpoint):
    """Cameras are an argument of make_predict_fn's program, not constants: a second rig
    with the same number of views predicts without a new trace, and from its own
    geometry."""
    config = predict.load_run_config(checkpoint)
    variables, _ = experiment.restore_variables(config, checkpoint)
    cameras, _ = experiment.build_cameras(config)
    moved = dataclasses.replace(cameras, T=np.asarray(cameras.T) + np.float32(300.0))  # mm
    shape = experiment.example_batch(config, int(cameras.R.shape[0]))["heatmaps"].shape[1:]
    heatmaps = np.random.default_rng(0).uniform(size=(2, *shape)).astype(np.float32)
    model = experiment.build_model(config)
    first = experiment.make_predict_fn(model, cameras)(variables, heatmaps)
    programs = experiment._predict._cache_size()
    second = experiment.make_predict_fn(experiment.build_model(config), moved)(variables,
                                                                              heatmaps)
    assert experiment._predict._cache_size() == programs
    assert first["joints_mm"].shape == second["joints_mm"].shape
    # The barely trained CPN scores almost flat, but a camera 300 mm away sees other voxels:
    # had the program kept the first rig, the two would be bitwise equal.
    assert not np.array_equal(first["root_volume"], second["root_volume"])


def test_predict_fn_computes_the_kernel_cache_once_per_set_of_weights(checkpoint):
    """make_predict_fn caches the convs' transformed kernels (models.kernel_cache: the CPN
    front conv's spectrum, the Winograd kernels) while it is handed the same weights,
    recomputes them for new ones (a stale cache would give the old CPN's volume), and
    predicts what the model does without them."""
    config = predict.load_run_config(checkpoint)
    config.model.cpn_front_kernel = 7  # the reference's k7, which runs through the FFT
    cameras, _ = experiment.build_cameras(config)
    example = experiment.example_batch(config, int(cameras.R.shape[0]))
    model = experiment.build_model(config)
    variables = jax.jit(experiment.make_init_fn(model, cameras, example))(jax.random.key(3))
    heatmaps = np.random.default_rng(1).uniform(
        size=(2, *example["heatmaps"].shape[1:])).astype(np.float32)
    real, calls = kernel_cache.with_kernel_cache, []

    def counted(*args, **kwargs):
        out = real(*args, **kwargs)
        calls.append(kernel_cache.KERNEL_CACHE in out)
        return out

    fn = experiment.make_predict_fn(model, cameras)
    with mock.patch.object(kernel_cache, "with_kernel_cache", counted):
        first, again = fn(variables, heatmaps), fn(variables, heatmaps)
        assert calls == [True]  # computed once
        scaled = jax.tree.map(lambda a: a * np.float32(1.5), variables)
        moved = fn(scaled, heatmaps)
        assert calls == [True, True]
    np.testing.assert_array_equal(first["root_volume"], again["root_volume"])
    plain = experiment._predict(model, scaled, cameras, heatmaps, None, None)
    assert not np.allclose(moved["root_volume"], first["root_volume"])
    scale = float(np.max(np.abs(plain["root_volume"])))
    np.testing.assert_allclose(moved["root_volume"], plain["root_volume"], rtol=1e-4,
                               atol=1e-5 * scale)
    np.testing.assert_allclose(moved["joints_mm"], plain["joints_mm"], rtol=1e-3, atol=0.05)


def test_frames_one_after_the_other_predict_what_the_vmapped_batch_does(checkpoint,
                                                                        monkeypatch):
    """On the CPU a batch's frames run through ``lax.map`` (so the head can skip the
    invalid proposals); vmapped, as on other backends, they give the same outputs, with
    and without GT roots."""
    config = predict.load_run_config(checkpoint)
    variables, _ = experiment.restore_variables(config, checkpoint)
    cameras, _ = experiment.build_cameras(config)
    shape = experiment.example_batch(config, int(cameras.R.shape[0]))["heatmaps"].shape[1:]
    heatmaps = np.random.default_rng(2).uniform(size=(3, *shape)).astype(np.float32)
    roots = np.tile(np.asarray(config.space.center_mm, np.float32), (3, 2, 1))
    roots[:, 1] += np.float32(400.0)
    roots_valid = np.array([[True, False], [True, True], [False, False]])
    model = experiment.build_model(config, batch_axis=False)
    assert jax.default_backend() in experiment.SEQUENTIAL_FRAMES_BACKENDS
    for args in ((None, None), (roots, roots_valid)):
        mapped = experiment._predict(model, variables, cameras, heatmaps, *args)
        with monkeypatch.context() as m:
            m.setattr(experiment, "SEQUENTIAL_FRAMES_BACKENDS", ())
            experiment._predict.clear_cache()  # the backend rule is read while tracing
            vmapped = experiment._predict(model, variables, cameras, heatmaps, *args)
        experiment._predict.clear_cache()
        assert sorted(mapped) == sorted(vmapped)
        for k in mapped:
            np.testing.assert_allclose(np.asarray(mapped[k]), np.asarray(vmapped[k]),
                                       rtol=1e-4, atol=1e-3, err_msg=k)
