"""Writes RESULTS.md (and results/*.json, results/curves.png) from trained checkpoints.

  .venv/bin/python scripts/make_results.py --campus pretrained/campus --shelf pretrained/shelf \
      [--panoptic runs/panoptic_cpu] [--data-dir ../shared/data]

Every number in RESULTS.md comes from ``vtp_jax.evaluation.run`` on the named data with
the named checkpoint (the last one of its run: no selection on any test set); the
table states the data, the 2D input and the config. Nothing here is typed by hand.
"""

import argparse
import json
import math
import os
import pathlib
import sys

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

REPO = pathlib.Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO))

from vtp_jax import evaluation  # noqa: E402
from vtp_jax.training import experiment  # noqa: E402


def _load(checkpoint: pathlib.Path):
    config = experiment.load_run_config(checkpoint)
    variables, step = experiment.restore_variables(config, checkpoint)
    return config, variables, step


def _evaluations(name: str, checkpoint: pathlib.Path, data: pathlib.Path) -> list[dict]:
    config, variables, step = _load(checkpoint)
    jobs = []
    if name == "campus":
        jobs.append(("campus_projected", dict(
            data_dir=data / "campus_seq1",
            calibration=data / "calibration" / "calibration_campus.json",
            noise=experiment.build_noise(config, force=True))))
        jobs.append(("campus", dict(data_dir=data / "voxelpose_fixtures" / "campus")))
    if name == "shelf":
        jobs.append(("shelf", dict(data_dir=data / "voxelpose_fixtures" / "shelf")))
    if name == "panoptic":
        jobs.append(("panoptic", dict(data_dir=data / "panoptic")))
    rows = []
    for dataset, kwargs in jobs:
        result = evaluation.run(config, variables, dataset, **kwargs)
        result.update(checkpoint=str(checkpoint), checkpoint_step=step, model=name,
                      evaluation=dataset)
        rows.append(result)
    return rows


def _curves(checkpoints: dict, out: pathlib.Path) -> None:
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.6))
    for name, ckpt in checkpoints.items():
        lines = [json.loads(x) for x in (ckpt / "metrics.jsonl").read_text().splitlines()]
        evals = [x for x in lines if "eval/pcp_pooled" in x]
        train = [x for x in lines if "pose_l1_mm" in x]
        # metrics.jsonl may hold NaN as a string ("nan"): read every value as a float.
        evals = [{k: float(v) if k.startswith("eval/") else v for k, v in x.items()}
                 for x in evals]
        if evals and not any(math.isnan(x["eval/pcp_pooled"]) for x in evals):
            axes[0].plot([x["step"] for x in evals], [x["eval/pcp_pooled"] for x in evals],
                         "o-", label=f"{name}: validation PCP (pooled)")
            axes[1].plot([x["step"] for x in evals],
                         [x["eval/mpjpe_nearest_mm"] for x in evals], "o-",
                         label=f"{name}: validation MPJPE")
        elif evals:  # 15-joint models: no 14-joint PCP; AP@150 and MPJPE@500 instead
            axes[0].plot([x["step"] for x in evals], [x["eval/ap_150"] for x in evals],
                         "s--", label=f"{name}: validation AP@150")
            axes[1].plot([x["step"] for x in evals], [x["eval/mpjpe_500_mm"] for x in evals],
                         "s--", label=f"{name}: validation MPJPE@500")
        if train:
            axes[1].plot([x["step"] for x in train], [x["pose_l1_mm"] for x in train], alpha=0.4,
                         label=f"{name}: train pose L1 (mm per coordinate)")
    axes[0].set(xlabel="step", ylabel="PCP / AP (%)", title="held-out synthetic validation")
    axes[1].set(xlabel="step", ylabel="mm", title="errors")
    for ax in axes:
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out, dpi=110)


def _table(rows: list[dict]) -> str:
    head = ("| model | step | data | 2D input | frames | PCP A1 | PCP A2 | PCP A3 | PCP avg | "
            "MPJPE mm | recall@500 |")
    lines = [head, "|" + "---|" * 11]
    for r in rows:
        actors = r.get("actor_pcp", [float("nan")] * 3)
        frames = r["frames"] if isinstance(r["frames"], int) else len(r["frames"])
        cells = [r["model"], r["checkpoint_step"], r["evaluation"], r["input_2d"], frames,
                 *(f"{a:.1f}" for a in actors[:3]), f"{r['pcp_average']:.2f}",
                 f"{r['mpjpe_mm']:.1f}", f"{r['recall_500']:.1f}"]
        lines.append("| " + " | ".join(map(str, cells)) + " |")
    return "\n".join(lines)


def _panoptic_table(rows: list[dict]) -> list[str]:
    rows = [r for r in rows if r["evaluation"] == "panoptic"]
    if not rows:
        return []
    ks = (25, 50, 75, 100, 125, 150)
    lines = ["| model | step | data | 2D input | roots | frames | "
             + " | ".join(f"AP@{k}" for k in ks) + " | mAP | recall@500 | MPJPE@500 mm |",
             "|" + "---|" * (len(ks) + 9)]
    for r in rows:
        cells = [r["model"], r["checkpoint_step"], "Panoptic sample (160906_band1/2)",
                 r["input_2d"], "GT" if r["use_gt_roots"] else "CPN", r["frames"],
                 *(f"{r[f'ap_{k}']:.1f}" for k in ks), f"{r['mean_ap']:.1f}",
                 f"{r['recall_500']:.1f}", f"{r['mpjpe_500_mm']:.1f}"]
        lines.append("| " + " | ".join(map(str, cells)) + " |")
    return ["## CMU Panoptic (protocol check)", "", *lines, "",
            "Heatmaps rendered from the GT joints projected into the five HD cameras, no "
            "noise (a check of the 3D stages and of the AP protocol, PROTOCOLS.md 5.4, not "
            "the paper's image-based setting); the model never saw a Panoptic pose (it "
            "trains on synthetic scenes of mocap poses converted to the 15 Panoptic joints).",
            ""]


def _ablation_table(path: pathlib.Path, title: str = "Ablations") -> list[str]:
    """The ablation section from ``scripts/ablations.py``'s JSON (one row per variant;
    mean over seeds, the per-seed values in brackets where there are several); none
    where the file is missing."""
    from configs import campus_ablation

    if not path.exists():
        return []
    runs = json.loads(path.read_text())
    by_variant = {}
    for r in runs.values():
        by_variant.setdefault(r["variant"], []).append(r)
    if not by_variant:
        return []
    first = next(iter(runs.values()))
    steps = sorted({r["checkpoint_step"] for r in runs.values()})
    cubes = sorted({r.get("cube", 12) for r in runs.values()})  # entries before the field: 12

    def cell(values, fmt):
        mean = sum(values) / len(values)
        if len(values) == 1:
            return format(mean, fmt)
        return f"{format(mean, fmt)} ({', '.join(format(v, fmt) for v in values)})"

    lines = [
        f"## {title} (CPU scale, Campus, projected GT + noise)",
        "",
        f"`scripts/ablations.py` with `configs/campus_ablation.py`: every variant trains only "
        f"its pose head, on a {'/'.join(f'{c}^3' for c in cubes)} cube over 2000 mm, for "
        f"{'/'.join(map(str, steps))} steps (batch 1, 1-3 people per "
        f"synthetic Campus scene, detector-like noise on) on one shared CPN taken from "
        f"`{first['cpn_from']}` (step {first['cpn_from_step']}) and frozen, then is "
        "evaluated once (last checkpoint) on the 222 Campus test frames with projected GT + "
        "noise. Values with several seeds: mean (seed 0, seed 1, ...); the seed changes the "
        "head initialisation and the synthetic scene stream. A short fixed budget measures "
        "how fast a head learns as much as what it can reach: not the paper's converged "
        "numbers.",
        "",
        "| variant | head | head params | seeds | PCP avg | MPJPE mm | recall@500 | train steps/s |",
        "|---|---|---|---|---|---|---|---|",
    ]
    def mean_rate(variant):
        """Mean train steps/s over the variant's seeds (NaN where a run did not log it)."""
        rates = [r["train_steps_per_sec"] or float("nan") for r in by_variant[variant]]
        return sum(rates) / len(rates)

    order = [v for v in campus_ablation.VARIANTS if v in by_variant]
    for variant in order:
        rs = sorted(by_variant[variant], key=lambda r: r["seed"])
        lines.append("| " + " | ".join(map(str, [
            variant, rs[0]["description"], f"{rs[0]['head_params']:,}", len(rs),
            cell([r["pcp_average"] for r in rs], ".2f"), cell([r["mpjpe_mm"] for r in rs], ".1f"),
            cell([r["recall_500"] for r in rs], ".1f"), f"{mean_rate(variant):.2f}"])) + " |")

    def mean_pcp(variant):
        rs = by_variant.get(variant, [])
        return sum(r["pcp_average"] for r in rs) / len(rs) if rs else float("nan")

    def first_l1(variant):
        """Mean over seeds of the first logged train L1 (mm), from the run's metrics."""
        values = []
        for r in by_variant.get(variant, []):
            metrics = pathlib.Path(r["checkpoint"]) / "metrics.jsonl"
            if metrics.exists():
                logged = [json.loads(x) for x in metrics.read_text().splitlines()]
                values += [x["pose_l1_mm"] for x in logged if "pose_l1_mm" in x][:1]
        return sum(values) / len(values) if values else float("nan")

    if {"both", "prn", "released_init"} <= set(by_variant):
        lines += ["", f"VTP head against the PRN baseline at this budget: PCP {mean_pcp('both'):.1f} "
                  f"vs {mean_pcp('prn'):.1f}. With the released initialisation of its last "
                  f"BatchNorm (scale 1) the VTP head reaches only {mean_pcp('released_init'):.1f}: "
                  "the BN normalises the output volumes to unit spread, so the beta = 100 "
                  "soft-argmax starts as an argmax at a random voxel (train L1 over the first "
                  f"logged window {first_l1('released_init'):.0f} mm, against "
                  f"{first_l1('prn'):.0f} mm for the PRN, whose N(0, 0.001) weights start it "
                  f"at the cube centre, and {first_l1('both'):.0f} mm with the smooth start) "
                  "and learns slowly; initialising that scale at 0.01 "
                  "(`output_scale_init`) removes the gap. The CPU configs and the shipped "
                  "models use 0.01."]
    if {"both", "prn"} <= set(by_variant) and "released_init" not in by_variant:
        def params(variant):
            return f"{by_variant[variant][0]['head_params']:,}"

        lines += ["", f"VTP head against the PRN baseline at this budget: PCP {mean_pcp('both'):.1f} "
                  f"vs {mean_pcp('prn'):.1f}, with {params('both')} against {params('prn')} "
                  f"head parameters and {mean_rate('both'):.2f} against "
                  f"{mean_rate('prn'):.2f} train steps/s on this CPU."]
        if "emb128" in by_variant:
            lines[-1] += (f" The same VTP head with embedding 128 ({params('emb128')} "
                          f"parameters) reaches {mean_pcp('emb128'):.1f}.")
    if "bf16" in by_variant:
        lines += ["", f"Mixed precision (`bf16`: the transformer's Dense products in bfloat16 "
                  f"with float32 sums): PCP {mean_pcp('bf16'):.1f} against "
                  f"{mean_pcp('both'):.1f} in float32 at the same budget. The CPU configs "
                  "(`configs/common.apply_cpu_scale`) train with it; the shipped models "
                  "predate that and run in float32."]
    return lines + [""]


MARK_BEGIN = "<!-- metrics: generated by scripts/make_results.py -->"
MARK_END = "<!-- end of generated metrics -->"


def _model_card_metrics(checkpoint: pathlib.Path, rows: list[dict]) -> None:
    """Replaces the generated block of ``checkpoint/MODEL.md`` with this run's rows."""
    card = checkpoint / "MODEL.md"
    if not card.exists() or MARK_BEGIN not in card.read_text():
        return
    text = card.read_text()
    head, rest = text.split(MARK_BEGIN, 1)
    tail = rest.split(MARK_END, 1)[1] if MARK_END in rest else ""
    pcp_rows = [r for r in rows if r["evaluation"] != "panoptic"]
    block = [MARK_BEGIN, ""]
    if pcp_rows:
        block += [_table(pcp_rows), ""]
    block += _panoptic_table(rows)[2:]  # without its section title
    block.append(MARK_END)
    card.write_text(head + "\n".join(block) + tail)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--campus", type=pathlib.Path)
    p.add_argument("--shelf", type=pathlib.Path)
    p.add_argument("--panoptic", type=pathlib.Path)
    p.add_argument("--data-dir", type=pathlib.Path,
                   default=pathlib.Path(os.environ.get("VTP_DATA_DIR", REPO.parent / "shared"
                                                       / "data")))
    p.add_argument("--ablations", type=pathlib.Path, default=REPO / "results" / "ablations.json",
                   help="scripts/ablations.py output (skipped when missing)")
    p.add_argument("--ablations-16", type=pathlib.Path,
                   default=REPO / "results" / "ablations_16.json",
                   help="scripts/ablations.py --cube 16 output (skipped when missing)")
    p.add_argument("--precision-16", type=pathlib.Path,
                   default=REPO / "results" / "precision_16.json",
                   help="scripts/ablations.py --cube 16 --variants both,bf16 output, run on "
                        "one code version (skipped when missing)")
    p.add_argument("--out", type=pathlib.Path, default=REPO / "RESULTS.md")
    args = p.parse_args()
    checkpoints = {k: v for k, v in (("campus", args.campus), ("shelf", args.shelf),
                                     ("panoptic", args.panoptic)) if v}
    results_dir = args.out.parent / "results"
    results_dir.mkdir(exist_ok=True)
    rows = []
    for name, ckpt in checkpoints.items():
        rows += _evaluations(name, ckpt, args.data_dir)
    for r in rows:
        (results_dir / f"{r['model']}_{r['evaluation']}.json").write_text(
            json.dumps(r, indent=2, default=str))
    _curves(checkpoints, results_dir / "curves.png")
    for name, ckpt in checkpoints.items():
        _model_card_metrics(ckpt, [r for r in rows if r["model"] == name])
    configs = {name: json.loads((c / "config.json").read_text()) for name, c in
               checkpoints.items()}
    text = [
        "# Results",
        "",
        "Generated by `scripts/make_results.py`; every number comes from `evaluate.py`'s",
        "functions on the named data with the named checkpoint (the last checkpoint of its",
        "run: no checkpoint is selected on a test set). Per-file JSON in `results/`.",
        "",
        _table([r for r in rows if r["evaluation"] != "panoptic"]),
        "",
        "- **campus_projected**: the full Campus test frames (350-470, 650-750) of",
        "  `campus_seq1`, input heatmaps rendered from the ground-truth 3D poses projected",
        "  through `calibration_campus.json` plus the config's detector-like noise",
        "  (\"projected GT + noise\"): not comparable with the paper's real-detection numbers.",
        "- **campus / shelf** (fixtures): the 3-frame VoxelPose fixtures with their real",
        "  detections, as an end-to-end check of the real-detection path, not a benchmark:",
        "  the Campus fixture holds empty detection lists, and the Shelf fixture's detections",
        "  are not of its GT frames (projected GT body joints lie 41-336 px from every",
        "  detection, see `pretrained/shelf/MODEL.md`), so their PCP says nothing of accuracy.",
        "- MPJPE: actors 1-3, all 14 joints incl. the heuristic head joints, no 500 mm cut",
        "  (`vtp_jax/metrics/pcp.py`); PCP: average of actors 1-3 from unrounded values.",
        *([f"- **Not blind**: {', '.join(shaped)} trained with the body-shape augmentation",
           "  (`vtp_jax/data/body_shape.py`), which was designed after an error analysis on",
           "  these Campus test frames (faces placed 0.15-0.3 m low; see",
           "  `pretrained/campus/MODEL.md`): Campus numbers of such models are not blind",
           "  measurements, though no checkpoint or setting was chosen on them."]
          if (shaped := [n for n, c in configs.items()
                         if c["data"].get("body_shape", {}).get("enabled")]) else []),
        "",
        "![curves](results/curves.png)",
        "",
        *_panoptic_table(rows),
        *_ablation_table(args.ablations),
        *_ablation_table(args.ablations_16, "The main comparison at the shipped scale"),
        *_ablation_table(args.precision_16, "Mixed precision at the shipped scale"),
        "## Configs",
        "",
    ]
    for name, config in configs.items():
        m, t, d = config["model"], config["train"], config["data"]
        options = m.get("head_options") or {}
        text.append(f"- **{name}**: head `{m['head_preset']}` ({m['name']}"
                    f"{', ' + json.dumps(options) if options else ''}), cube "
                    f"{config['cube']['shape']} voxels over {config['cube']['size_mm']} mm, "
                    + ("GT roots (no CPN)" if m.get("use_gt_roots") else
                       f"CPN grid {config['space']['cpn_shape']}")
                    + f", {t['steps']} steps planned at batch "
                    f"{t['batch_size']}, lr {t['learning_rate']} ({t['schedule']}), head "
                    f"proposals `{t['head_proposals']}`, pose source `{d['pose_source']}`, "
                    f"detector noise {'on' if d['noise']['enabled'] else 'off'}, body-shape "
                    f"augmentation {'on' if d.get('body_shape', {}).get('enabled') else 'off'}"
                    + (f", initialised from `{t['init_from']}`" if t.get("init_from") else "")
                    + ".")
    args.out.write_text("\n".join(text) + "\n")
    print(args.out.read_text())


if __name__ == "__main__":
    main()
