"""Every config variant validates; invalid configs fail at start with the field named."""

import os
import subprocess
import sys

import pytest
from conftest import REPO_ROOT, run_python

from configs import campus, campus_ablation, common, demo, panoptic, shelf, smoke
from vtp_jax.training import experiment
from vtp_jax.training.experiment import ConfigError, validate_config

VARIANTS = [(shelf, ""), (shelf, "paper"), (shelf, "cpu"), (shelf, "voxelpose"),
            (shelf, "cpu,voxelpose"), (campus, ""), (campus, "paper"), (campus, "cpu"),
            (panoptic, ""), (panoptic, "proposals"), (demo, ""), (smoke, ""),
            (smoke, "dataset=shelf"), (smoke, "dataset=campus"), (smoke, "dataset=panoptic"),
            (panoptic, "cpu"), (shelf, "cpu,init_from=pretrained/campus"),
            (campus, "cpu,cpn_from=pretrained/campus"),
            (campus, "cpu,init_from=pretrained/campus,freeze_cpn,steps=300"),
            (shelf, "cpu,body_shape=0")]
VARIANTS += [(campus_ablation, f"variant={v}") for v in campus_ablation.VARIANTS]
VARIANTS += [(campus_ablation, f"variant={v},cube=16,steps=1500") for v in ("both", "prn")]


@pytest.mark.parametrize("module,arg", VARIANTS)
def test_variants_validate_against_their_rig(module, arg, data_dir):
    config = module.get_config(arg)
    cameras, names = experiment.build_cameras(config)
    assert len(names) == cameras.R.shape[0] >= 2
    validate_config(config, cameras)


def test_parse_arg_types_and_empty_strings():
    a = common.parse_arg("cpu,steps=7,path=,name=x", cpu=False, steps=1, path="p", name="")
    assert a.cpu is True and a.steps == 7 and a.path == "" and a.name == "x"
    with pytest.raises(ValueError, match="unknown.*steps"):
        common.parse_arg("step=3", steps=1)


def test_fine_tune_and_ablation_variants_set_warm_starts():
    c = shelf.get_config("cpu,init_from=pretrained/campus")
    assert c.train.init_from == "pretrained/campus" and not c.train.freeze
    assert c.train.steps < shelf.get_config("cpu").train.steps
    a = campus_ablation.get_config("variant=prn,seed=1")
    assert a.model.name == "voxelpose" and a.seed == 1 and tuple(a.train.freeze) == ("cpn",)
    assert tuple(a.train.init_modules) == ("cpn",) and a.train.init_from
    assert campus_ablation.get_config("variant=local").model.head_options.attention == "local"


def test_cpu_configs_train_bfloat16_products_and_saved_float32_runs_stay_float32():
    """The CPU configs' heads take bfloat16 Dense products (common.apply_cpu_scale); the
    ablations' base and the shipped models, whose configs predate the key, stay float32."""
    for config in (campus.get_config("cpu"), shelf.get_config("cpu"), panoptic.get_config("cpu"),
                   shelf.get_config("cpu,init_from=pretrained/campus")):
        assert experiment.build_model(config).head.matmul_dtype == "bfloat16"
    for variant, dtype in (("both", "float32"), ("bf16", "bfloat16")):
        config = campus_ablation.get_config(f"variant={variant},cube=16")
        assert experiment.build_model(config).head.matmul_dtype == dtype
    shipped = sorted((REPO_ROOT / "pretrained").glob("*/config.json"))
    assert len(shipped) == 3
    for path in shipped:
        config = experiment.load_run_config(path.parent)
        assert "matmul_dtype" not in config.model.head_options, path
        assert experiment.build_model(config).head.matmul_dtype == "float32", path


def test_train_cli_overrides_the_precision_and_names_a_bad_one(tmp_path):
    """The documented override (README "Mixed precision") reaches train.py's config; a
    typo stops the run at start with the field named, before anything is written."""
    script = ("import sys; sys.argv[1:] = {argv!r}; import train; from absl import app; "
              "train.main = lambda _: print(train.FLAGS.config.model.head_options.matmul_dtype); "
              "app.run(train.main)")
    argv = ["--config", "configs/campus.py:cpu", "--workdir", str(tmp_path / "run"),
            "--config.model.head_options.matmul_dtype=float32"]
    assert run_python(script.format(argv=argv)).stdout.strip() == "float32"
    argv[-1] = "--config.model.head_options.matmul_dtype=fp32"
    bad = subprocess.run([sys.executable, "train.py", *argv], cwd=REPO_ROOT, capture_output=True,
                         text=True, timeout=300, check=False,
                         env={**os.environ, "JAX_PLATFORMS": "cpu"})
    assert bad.returncode == 1, bad.stderr[-2000:]
    assert ("train.py: invalid config: config.model.head_options.matmul_dtype='fp32': "
            "expected one of ('float32', 'bfloat16')") in bad.stderr
    assert not (tmp_path / "run").exists() or not any((tmp_path / "run").iterdir())


def test_cpn_from_trains_a_fresh_head_on_a_frozen_cpn_with_the_full_schedule():
    c = campus.get_config("cpu,cpn_from=pretrained/campus")
    assert c.train.init_from == "pretrained/campus"
    assert tuple(c.train.init_modules) == ("cpn",) and tuple(c.train.freeze) == ("cpn",)
    assert c.train.steps == campus.get_config("cpu").train.steps
    with pytest.raises(ValueError, match="init_from and cpn_from"):
        campus.get_config("cpu,init_from=a,cpn_from=b")
    with pytest.raises(ValueError, match="variant"):
        campus_ablation.get_config("variant=nope")


def test_body_shape_is_on_for_shelf_and_campus_and_reaches_the_scene(data_dir):
    from vtp_jax.data.body_shape import BodyShape

    for module in (shelf, campus):
        c = module.get_config("cpu")
        assert c.data.body_shape.enabled
        cameras, _ = experiment.build_cameras(c)
        scene = experiment.build_scene(c, cameras, experiment.build_grids(c)[0])
        assert scene.body_shape == BodyShape(
            height_scale=tuple(c.data.body_shape.height_scale),
            torso_scale=tuple(c.data.body_shape.torso_scale),
            neck_scale=tuple(c.data.body_shape.neck_scale),
            leg_scale=tuple(c.data.body_shape.leg_scale))
        off = module.get_config("cpu,body_shape=0")
        assert experiment.build_scene(off, cameras, experiment.build_grids(off)[0]).body_shape \
            is None
    # The ablation table's runs predate the augmentation: its config keeps it off.
    assert not campus_ablation.get_config("variant=both").data.body_shape.enabled
    assert not panoptic.get_config("cpu").data.body_shape.enabled
    bad = campus.get_config("cpu")
    bad.data.body_shape.torso_scale = (1.6, 0.9)
    with pytest.raises(ConfigError, match="config.data.body_shape.*torso_scale"):
        experiment.build_scene(bad, cameras, experiment.build_grids(bad)[0])


def test_freeze_cpn_and_steps_overrides():
    c = campus.get_config("cpu,init_from=runs/x,freeze_cpn,steps=300")
    assert c.train.init_from == "runs/x" and tuple(c.train.freeze) == ("cpn",)
    assert not c.train.init_modules and c.train.steps == 300
    with pytest.raises(ValueError, match="freeze_cpn needs init_from"):
        campus.get_config("cpu,freeze_cpn")


def test_unknown_variant_is_an_error():
    with pytest.raises(ValueError, match="unknown"):
        shelf.get_config("papr")


def _broken(**changes):
    config = smoke.get_config()
    for path, value in changes.items():
        node = config
        *parents, leaf = path.split(".")
        for p in parents:
            node = node[p]
        node[leaf] = value
    return config


@pytest.mark.parametrize("changes,message", [
    ({"space.cpn_shape": (18, 16, 8)}, r"space.cpn_shape.*divisible by 4"),
    ({"cube.shape": (6, 6, 6)}, r"cube.shape.*not divisible by the bucket size"),
    ({"space.size_mm": (8.0, 8.0, 2.0)}, r"looks like metres"),
    ({"model.name": "resnet"}, r"model.name"),
    ({"model.head_preset": "huge"}, r"model.head_preset"),
    ({"space.cpn_shape": (16, 16)}, r"space.cpn_shape"),
    ({"model.cpn_refine": "parabola"}, r"model.cpn_refine.*gaussian"),
    ({"model.head_options.matmul_dtype": "fp16"},
     r"model.head_options.matmul_dtype='fp16'.*'float32', 'bfloat16'"),
])
def test_invalid_configs_name_the_field(changes, message):
    with pytest.raises(ConfigError, match=message):
        validate_config(_broken(**changes))


def test_space_no_camera_sees_is_rejected():
    config = _broken(**{"space.center_mm": (0.0, 0.0, 90_000.0)})
    cameras, _ = experiment.build_cameras(config)
    with pytest.raises(ConfigError, match=r"seen by 0 of 2 cameras"):
        validate_config(config, cameras)


def test_bad_head_proposals_is_rejected():
    config = smoke.get_config()
    cameras, _ = experiment.build_cameras(config)
    with pytest.raises(ConfigError, match="head_proposals"):
        experiment.make_loss_fn(experiment.build_model(config), cameras,
                                head_proposals="oracle")


def test_nan_heatmap_is_a_clear_error():
    import numpy as np

    from vtp_jax import evaluation

    heatmaps = np.zeros((2, 3, 17, 8, 8), np.float32)
    heatmaps[1, 2, 5, 3, 4] = np.nan
    with pytest.raises(evaluation.HeatmapError, match=r"frame index 1, view 2, joint 5"):
        evaluation.predict_batches(None, None, heatmaps, 2)
    with pytest.raises(evaluation.HeatmapError, match=r"\[F, V, J, H, W\]"):
        evaluation.predict_batches(None, None, heatmaps[0], 2)


def test_ablation_script_describes_and_plans_every_variant():
    import importlib.util
    import pathlib

    path = pathlib.Path(__file__).resolve().parents[1] / "scripts" / "ablations.py"
    spec = importlib.util.spec_from_file_location("ablations_script", path)
    script = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(script)
    assert set(script.DESCRIPTIONS) == set(campus_ablation.VARIANTS)
    assert set(script.DEFAULT_VARIANTS) <= set(campus_ablation.VARIANTS)
    plan = script.plan(["both", "emb32"], [0, 1])
    assert plan == [("both", 0), ("both", 1), ("emb32", 0)]
