"""Tests for vtp_jax.data.pipeline: dataset, deterministic batches, real-detection samples."""

import numpy as np
import pytest

from vtp_jax.data import pipeline, rigs, synthetic
from vtp_jax.data.detector_noise import DetectorNoise
from vtp_jax.data.procedural_poses import procedural_pose_bank
from vtp_jax.geometry.voxels import VoxelGrid


BANK = procedural_pose_bank(100, seed=1)
CAMS = rigs.default_rig(2, image_wh=(320, 240), focal_px=300.0)
GRID = VoxelGrid(center_mm=(0.0, 0.0, 1000.0), size_mm=(8000.0, 8000.0, 2000.0),
                 shape=(16, 16, 8))


def _dataset(**kw):
    config = synthetic.generic_scene_config(space=GRID, num_people=(1, 3))
    args = dict(bank=BANK, cameras=CAMS, scene_config=config, capture_grid=GRID,
                input_wh=(160, 128), heatmap_wh=(40, 32), max_people=4,
                noise=DetectorNoise(), seed=5)
    args.update(kw)
    return pipeline.SyntheticDataset(**args)


def _equal(a, b):
    assert a.keys() == b.keys()
    for k in a:
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)


def test_sample_is_pure_function_of_seed_and_index():
    ds = _dataset()
    _equal(ds.sample(7), ds.sample(7))
    _equal(ds.sample(7), synthetic.synthetic_sample(
        5, 7, bank=BANK, cameras=CAMS, config=ds.scene_config, capture_grid=GRID,
        input_wh=(160, 128), heatmap_wh=(40, 32), max_people=4, noise=DetectorNoise()))
    assert not np.array_equal(ds.sample(7)["heatmaps"], ds.sample(8)["heatmaps"])
    assert len(ds) == 3000 and ds.num_views == 2


def test_batches_fixed_shape_and_resumable():
    ds = _dataset()
    batches = list(pipeline.batch_iterator(ds, 3, num_batches=3))
    assert len(batches) == 3
    for k, batch in enumerate(batches):
        assert batch["heatmaps"].shape == (3, 2, 17, 32, 40)
        assert batch["cpn_target"].shape == (3, 16, 16, 8)
        assert batch["person_valid"].shape == (3, 4)
        _equal(batch, pipeline.stack_samples([ds.sample(k * 3 + b) for b in range(3)]))
    # Resuming at step 2 gives step 2's batch.
    resumed = next(pipeline.batch_iterator(ds, 3, start_index=2 * 3))
    _equal(resumed, batches[2])


@pytest.mark.parametrize("use_processes", [False, True])
def test_workers_do_not_change_batches(use_processes):
    ds = _dataset()
    serial = list(pipeline.batch_iterator(ds, 2, start_index=4, num_batches=3))
    parallel = list(pipeline.batch_iterator(ds, 2, start_index=4, num_workers=2,
                                            num_batches=3, use_processes=use_processes))
    assert len(parallel) == 3
    for a, b in zip(serial, parallel):
        _equal(a, b)


def test_infinite_iterator_can_be_abandoned():
    it = pipeline.batch_iterator(_dataset(), 1, num_workers=1)
    first = next(it)
    second = next(it)
    it.close()
    assert not np.array_equal(first["heatmaps"], second["heatmaps"])


def test_bad_parameters():
    with pytest.raises(pipeline.PipelineError, match="max_people"):
        _dataset(max_people=2)
    with pytest.raises(pipeline.PipelineError, match="heatmap_wh"):
        _dataset(heatmap_wh=(0, 32))
    with pytest.raises(pipeline.PipelineError, match="batch_size"):
        next(pipeline.batch_iterator(_dataset(), 0))
    with pytest.raises(pipeline.PipelineError, match="index"):
        _dataset().sample(-1)


def test_render_real_sample_shelf_fixture(data_file):
    from vtp_jax.data import shelf_campus
    from vtp_jax.data.calibration import load_calibration
    from vtp_jax.geometry.cameras import stack_cameras
    cams = stack_cameras(list(load_calibration(
        data_file("calibration/calibration_shelf.json")).values()))
    frames = shelf_campus.read_detections(
        data_file("voxelpose_fixtures/shelf/pred_shelf_maskrcnn_hrnet_coco.pkl"), num_cameras=5)
    frame = frames[sorted(frames)[0]]
    out = pipeline.render_real_sample(frame, cams, (800, 608), (200, 152), use_score=True)
    assert out["heatmaps"].shape == (5, 17, 152, 200)
    assert out["heatmaps"].dtype == np.float32
    for v in range(5):
        det = frame.view(v)
        if len(det) == 0:
            assert out["heatmaps"][v].max() == 0.0
        else:
            best = det[:, :, 2].max(axis=0)
            peaks = out["heatmaps"][v].max(axis=(1, 2))
            assert np.all(peaks <= best + 1e-6) and peaks.max() > 0.5
    ones = pipeline.render_real_sample(frame.views(), cams, (800, 608), (200, 152),
                                       use_score=False)
    assert ones["heatmaps"].max() == pytest.approx(1.0)
    with pytest.raises(pipeline.PipelineError, match="cameras"):
        pipeline.render_real_sample(frame.views()[:2], cams, (800, 608), (200, 152),
                                    use_score=True)
