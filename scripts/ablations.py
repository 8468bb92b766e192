"""Trains and evaluates the head ablations of ``configs/campus_ablation.py``.

  .venv/bin/python scripts/ablations.py [--variants both,prn] [--seeds 0,1] [--steps 600] \
      [--cpus 0,1] [--data-dir ../shared/data]

Each (variant, seed) trains in ``runs/ablations/<variant>_s<seed>`` with ``train.py``
(rerunning the same command resumes an interrupted run), then is evaluated once, with
its last checkpoint, on the Campus test frames (350-470, 650-750) with projected
GT + noise input. Results accumulate in ``results/ablations.json``; finished runs are
skipped. By default the main comparison (the VTP head against the PRN baseline) runs
with seeds 0 and 1 and the other variants with seed 0. ``--cpus 0,1``
runs one training per listed core (pinned with ``taskset``): on small models two
single-core processes get more done than one process on two cores.
"""

import argparse
import functools
import json
import os
import pathlib
import subprocess
import sys
import time

REPO = pathlib.Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

from configs import campus_ablation  # noqa: E402

MAIN = ("both", "prn", "released_init")
# Every variant but bucket 96: 12 runs of 600 steps.
DEFAULT_VARIANTS = ("both", "prn", "released_init", "cnn_only", "transformer_only", "emb32", "emb128",
                    "heads4", "bucket24", "bucket96", "local", "dense", "bf16")
DESCRIPTIONS = {
    "both": "conv + transformer branches (cpu-small at {cube}^3: E 64, 2 heads, bucket "
            "{bucket}, Sinkhorn; last BN scale init 0.01)",
    "released_init": "both, with the released init of the last decoder BN (scale 1)",
    "cnn_only": "conv branch only",
    "transformer_only": "transformer branch only",
    "emb32": "embedding 32",
    "emb128": "embedding 128",
    "heads4": "4 attention heads",
    "bucket24": "bucket 24 (72 buckets)",
    "bucket96": "bucket 96 (18 buckets)",
    "local": "local (unsorted) bucket attention",
    "dense": "dense attention over all {tokens} tokens",
    "bf16": "both, Dense products in bfloat16 (float32 sums)",
    "prn": "VoxelPose PRN (V2V) head instead of VTP",
}


def describe(variant: str, cube: int = 12) -> str:
    """``DESCRIPTIONS[variant]`` filled in for a cube of ``cube``^3 voxels."""
    from vtp_jax.models.vtp_head import VTP_HEAD_PRESETS

    # The bucket the config really uses (campus_ablation picks it per cube).
    config = campus_ablation.get_config(f"variant=both,cube={cube}")
    bucket = config.model.head_options.get(
        "bucket_size", VTP_HEAD_PRESETS[config.model.head_preset]["bucket_size"])
    return DESCRIPTIONS[variant].format(cube=cube, bucket=bucket, tokens=cube ** 3)


def plan(variants, seeds):
    runs = []
    for variant in variants:
        for seed in (seeds if variant in MAIN else seeds[:1]):
            runs.append((variant, seed))
    return runs


def _train_command(variant, seed, steps, workdir, cube=12):
    arg = f"variant={variant},seed={seed},steps={steps},cube={cube}"
    return [sys.executable, str(REPO / "train.py"),
            f"--config={REPO / 'configs' / 'campus_ablation.py'}:{arg}",
            f"--workdir={workdir}"]


@functools.cache
def _restored_step(run_dir: str) -> int:
    """The step a run's checkpoint restores to (once per invocation: every variant shares
    the same CPN source)."""
    from vtp_jax.training import experiment

    _, step = experiment.restore_variables(experiment.load_run_config(run_dir), run_dir)
    return step


def _evaluate(workdir: pathlib.Path, data_dir: pathlib.Path) -> dict:
    import jax
    import numpy as np

    from vtp_jax import evaluation
    from vtp_jax.training import experiment

    config = experiment.load_run_config(workdir)
    variables, step = experiment.restore_variables(config, workdir)
    result = evaluation.run(config, variables, "campus_projected",
                            data_dir=data_dir / "campus_seq1",
                            calibration=data_dir / "calibration" / "calibration_campus.json",
                            noise=experiment.build_noise(config, force=True))
    lines = [json.loads(x) for x in (workdir / "metrics.jsonl").read_text().splitlines()]
    rates = [x["steps_per_sec"] for x in lines if "steps_per_sec" in x]
    head_params = sum(int(np.prod(x.shape)) for x in jax.tree.leaves(variables["params"]["head"]))
    return dict(result, checkpoint=str(workdir), checkpoint_step=step, head_params=head_params,
                cube=int(config.cube.shape[0]), cpn_from=config.train.init_from,
                cpn_from_step=_restored_step(config.train.init_from),
                train_steps_per_sec=float(np.median(rates)) if rates else None)


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--variants", default=",".join(DEFAULT_VARIANTS))
    parser.add_argument("--seeds", default="0,1")
    parser.add_argument("--steps", type=int, default=600)
    parser.add_argument("--cube", type=int, default=12,
                        help="voxels per cube axis (12; 16 = the shipped models' scale: "
                             "give it its own --workroot and --out)")
    parser.add_argument("--cpus", default="", help="one training per listed core, e.g. 0,1")
    parser.add_argument("--workroot", default=str(REPO / "runs" / "ablations"))
    parser.add_argument("--out", default=str(REPO / "results" / "ablations.json"))
    parser.add_argument("--data-dir", default=os.environ.get("VTP_DATA_DIR", "../shared/data"))
    args = parser.parse_args()

    variants = [v for v in args.variants.split(",") if v]
    unknown = sorted(set(variants) - set(campus_ablation.VARIANTS))
    if unknown:
        sys.exit(f"ablations.py: unknown variants {unknown}; expected some of "
                 f"{sorted(campus_ablation.VARIANTS)}")
    seeds = [int(s) for s in args.seeds.split(",") if s]
    out = pathlib.Path(args.out)
    results = json.loads(out.read_text()) if out.exists() else {}
    todo = [(v, s) for v, s in plan(variants, seeds)
            if results.get(f"{v}_s{s}", {}).get("checkpoint_step") != args.steps]
    cpus = [c for c in args.cpus.split(",") if c] or [None]
    root = pathlib.Path(args.workroot)
    root.mkdir(parents=True, exist_ok=True)
    print(f"{len(todo)} runs to do: {', '.join(f'{v}_s{s}' for v, s in todo)}", flush=True)

    running = {}  # cpu -> (variant, seed, Popen, log file, t0)
    queue = list(todo)
    while queue or running:
        for cpu in cpus:
            if cpu in running or not queue:
                continue
            variant, seed = queue.pop(0)
            name = f"{variant}_s{seed}"
            workdir = root / name
            workdir.mkdir(exist_ok=True)
            command = _train_command(variant, seed, args.steps, workdir, args.cube)
            if cpu is not None:
                command = ["taskset", "-c", cpu] + command
            log = open(workdir / "train.log", "a")
            print(f"[{time.strftime('%H:%M:%S')}] start {name} (cpu {cpu})", flush=True)
            running[cpu] = (variant, seed, subprocess.Popen(
                command, stdout=log, stderr=log, cwd=REPO), log, time.perf_counter())
        time.sleep(5)
        for cpu, (variant, seed, proc, log, t0) in list(running.items()):
            if proc.poll() is None:
                continue
            name = f"{variant}_s{seed}"
            log.close()
            del running[cpu]
            if proc.returncode != 0:
                print(f"{name}: train.py exited {proc.returncode}; see "
                      f"{root / name / 'train.log'}", flush=True)
                continue
            result = _evaluate(root / name, pathlib.Path(args.data_dir))
            result.update(variant=variant, seed=seed, description=describe(variant, args.cube),
                          train_wall_s=round(time.perf_counter() - t0, 1))
            results[name] = result
            out.parent.mkdir(parents=True, exist_ok=True)
            out.write_text(json.dumps(results, indent=2, default=str))
            print(f"[{time.strftime('%H:%M:%S')}] {name}: PCP {result['pcp_average']:.2f} "
                  f"MPJPE {result['mpjpe_mm']:.1f} mm", flush=True)


if __name__ == "__main__":
    main()
