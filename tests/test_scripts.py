"""The result scripts' bookkeeping: ablation commands and the generated ablation table."""

import functools
import importlib.util
import json
import pathlib

from configs import campus_ablation

SCRIPTS = pathlib.Path(__file__).resolve().parents[1] / "scripts"


def _load(name):
    spec = importlib.util.spec_from_file_location(f"{name}_script", SCRIPTS / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_ablation_command_carries_the_cube_to_the_config():
    command = _load("ablations")._train_command("prn", 1, 1500, "runs/x", 16)
    arg = next(c for c in command if c.startswith("--config=")).split(":", 1)[1]
    config = campus_ablation.get_config(arg)
    assert tuple(config.cube.shape) == (16, 16, 16) and config.train.steps == 1500
    assert config.seed == 1 and config.model.name == "voxelpose"


def _run(tmp_path, variant, seed, pcp, **extra):
    return dict(variant=variant, seed=seed, pcp_average=pcp, mpjpe_mm=100.0 + seed,
                recall_500=99.0, checkpoint_step=1500, head_params=1234,
                description=f"{variant} head", train_steps_per_sec=1.0,
                cpn_from="pretrained/campus", cpn_from_step=2000,
                checkpoint=str(tmp_path / "none"), **extra)


def test_ablation_table_states_cube_steps_and_seeds(tmp_path):
    run = functools.partial(_run, tmp_path)

    path = tmp_path / "ablations_16.json"
    path.write_text(json.dumps({"both_s0": run("both", 0, 80.0, cube=16),
                                "both_s1": run("both", 1, 82.0, cube=16),
                                "prn_s0": run("prn", 0, 70.0, cube=16)}))
    lines = _load("make_results")._ablation_table(path, "The main comparison")
    text = "\n".join(lines)
    assert lines[0].startswith("## The main comparison (CPU scale")
    assert "16^3 cube" in text and "1500 steps" in text and "(step 2000)" in text
    assert "| both | both head | 1,234 | 2 | 81.00 (80.00, 82.00) |" in text
    assert "| prn | prn head | 1,234 | 1 | 70.00 |" in text
    assert "against the PRN baseline at this budget: PCP 81.0 vs 70.0" in text


def test_precision_table_compares_bfloat16_with_float32(tmp_path):
    path = tmp_path / "precision_16.json"
    path.write_text(json.dumps({
        f"{v}_s{s}": _run(tmp_path, v, s, pcp, cube=16)
        for v, s, pcp in (("both", 0, 90.0), ("bf16", 0, 91.0), ("both", 1, 92.0),
                          ("bf16", 1, 94.0))}))
    text = "\n".join(_load("make_results")._ablation_table(
        path, "Mixed precision at the shipped scale"))
    assert text.startswith("## Mixed precision at the shipped scale (CPU scale")
    assert "| both | both head | 1,234 | 2 | 91.00 (90.00, 92.00) |" in text
    assert "| bf16 | bf16 head | 1,234 | 2 | 92.50 (91.00, 94.00) |" in text
    assert "PCP 92.5 against 91.0 in float32 at the same budget" in text
    assert "PRN baseline" not in text
    assert _load("make_results")._ablation_table(tmp_path / "missing.json") == []


def test_ablation_descriptions_follow_the_cube():
    script = _load("ablations")
    assert "at 12^3" in script.describe("both") and "bucket 48" in script.describe("both")
    assert "at 16^3" in script.describe("both", 16) and "bucket 64" in script.describe("both", 16)
    assert "4096 tokens" in script.describe("dense", 16)
