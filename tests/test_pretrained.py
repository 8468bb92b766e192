"""The shipped models load with evaluate.py's machinery and reproduce their recorded
fixture (Shelf, Campus) or Panoptic-sample numbers exactly (evaluation is deterministic)."""

import json
import pathlib

import ml_collections
import numpy as np
import pytest

from vtp_jax import evaluation
from vtp_jax.training import experiment


REPO = pathlib.Path(__file__).resolve().parent.parent
MODELS = sorted(p.parent for p in (REPO / "pretrained").glob("*/config.json"))


@pytest.mark.parametrize("model_dir", MODELS, ids=[p.name for p in MODELS])
def test_shipped_model_reproduces_fixture_result(model_dir, data_file, request):
    name = model_dir.name
    if name == "panoptic":
        # 40 frames through the head: with XLA's optimisations 23 s instead of 37 s from
        # a cold compilation cache (Shelf and Campus, compile-bound, lose 4-5 s with them).
        request.getfixturevalue("optimized_compiles")
    recorded = json.loads((REPO / "results" / f"{name}_{name}.json").read_text())
    config = ml_collections.ConfigDict(json.loads((model_dir / "config.json").read_text()))
    variables, step = experiment.restore_variables(config, model_dir)
    assert step == recorded["checkpoint_step"]
    if name == "panoptic":  # the 40-frame sample with GT 2D input and GT roots
        folder = data_file("panoptic/160906_band1/calibration_160906_band1.json").parent.parent
        result = evaluation.run(config, variables, name, data_dir=folder)
        for k in ("ap_50", "ap_100", "ap_150", "recall_500", "mpjpe_500_mm"):
            np.testing.assert_allclose(result[k], recorded[k], rtol=1e-5, err_msg=k)
    else:  # the VoxelPose fixture with its real detections
        folder = data_file(f"voxelpose_fixtures/{name}/actorsGT.mat").parent
        result = evaluation.run(config, variables, name, data_dir=folder)
        np.testing.assert_allclose(result["pcp_average"], recorded["pcp_average"], rtol=1e-6)
        np.testing.assert_allclose(result["mpjpe_mm"], recorded["mpjpe_mm"], rtol=1e-5)
    assert (model_dir / "MODEL.md").is_file()
    size = sum(f.stat().st_size for f in model_dir.rglob("*") if f.is_file())
    assert size < 30 * 2**20, f"{model_dir} is {size / 2**20:.1f} MiB (limit 30)"
