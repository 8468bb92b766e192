"""VTP head, JAX vs the PyTorch reference: forward and train-step time, FLOP/s, memory.

Usage:
  .venv/bin/python benchmarks/bench_head.py --preset cpu-tiny cpu-small --framework both \
      --json benchmarks/out/head.json
  .venv/bin/python benchmarks/bench_head.py --preset released --framework jax --runs 1 \
      --warmup 0 --forward-only

Per preset (``vtp_jax.models.vtp_head.VTP_HEAD_PRESETS``; J = 17, ``--batch`` P
proposals): ``forward`` = eval-mode head + soft-argmax (beta 100); ``train`` = forward +
weighted L1 loss + backward + Adam (lr 1e-4) with batch statistics, dropout and Gumbel
noise. Times are the median of ``--runs`` (>= 5 for a report) runs after ``--warmup``;
with ``--framework both`` the two frameworks alternate run by run and ``speedup`` is the
median of the per-run ratios torch / jax. Each timed run starts once the previous one's
threads have gone idle (``_timing.settle``; ``--no-settle`` times them back to back).
Also reported: JAX compile time (lower + compile) and XLA's compiled memory analysis
(arguments + outputs + temporaries - aliases), torch's first-call time, the process
RSS, parameter counts (they must agree: the script fails otherwise), FLOPs from XLA's
cost analysis of the JAX programs, and achieved FLOP/s as a fraction of a float32
4096^2 matmul measured in the same run in each framework, on two counts (used for both
frameworks: same computation):
- ``GFLOP`` / ``%peak``: what the compiled JAX program executes (Winograd and FFT
  convolutions execute fewer FLOPs than a direct convolution);
- ``model GFLOP`` / ``model %peak``: the model's FLOPs, the same programs with direct
  convolutions (``_timing.model_flops``), which is how issue 7 counts the reference's
  work (349 GFLOP per ``released`` train step, "about 60 %" of the matmul rate):
  model-FLOP utilisation, which can pass 100 % where a fast algorithm saves work.
%peak is the median over rounds of step FLOP/s over the matmul rate; for the presets
with a %peak target (``released``, ``paper``) each round times the matmul too, in each
framework, and the step is set against its own round's rate (the JSON keeps them).
torch uses 2 threads. The JAX head's Dense products run in the precision the project's
configs train the preset with (``--matmul-dtype config``: bfloat16 operands with float32
sums at cpu-small, ``configs/common.apply_cpu_scale``; float32 for the others), PyTorch's
in float32, the released code's precision.

The PyTorch side needs the ``bench-torch`` extra (torch 2.13.0 CPU,
sinkhorn-transformer 0.11.4); ``--framework jax`` runs without it.
"""

import argparse
import json
import pathlib
import platform
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np
import optax

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))
import _cpu_load  # noqa: E402
import _timing  # noqa: E402

from vtp_jax.geometry.voxels import VoxelGrid  # noqa: E402
from vtp_jax.losses import pose_l1_loss  # noqa: E402
from vtp_jax.models.layers import count_params  # noqa: E402
from vtp_jax.models.vtp_head import VTP_HEAD_PRESETS, vtp_head_preset  # noqa: E402
from vtp_jax.ops.soft_argmax import soft_argmax  # noqa: E402


NUM_JOINTS = 17
CUBE_SIZE_MM = (2000.0, 2000.0, 2000.0)
LEARNING_RATE = 1e-4
# Issue 7 targets: minimum torch/jax speed-up per preset, and minimum fraction of the
# matmul FLOP/s (released/paper only).
TARGETS = {"cpu-tiny": (2.0, None), "cpu-small": (2.0, None), "released": (1.25, 0.75),
           "paper": (1.25, 0.75)}


def _peak_mb(compiled) -> float:
    mem = compiled.memory_analysis()
    if mem is None:
        return float("nan")
    return (mem.argument_size_in_bytes + mem.output_size_in_bytes + mem.temp_size_in_bytes
            - mem.alias_size_in_bytes) / 2**20


def _inputs(preset: str, batch: int):
    """Shared inputs (numpy): cubes [P, X, Y, Z, J] in [0, 1], GT joints [P, J, 3] mm."""
    shape = VTP_HEAD_PRESETS[preset]["cube_shape"]
    rng = np.random.default_rng(0)
    cubes = rng.uniform(size=(batch, *shape, NUM_JOINTS)).astype(np.float32)
    gt = (rng.normal(size=(batch, NUM_JOINTS, 3)) * 300.0).astype(np.float32)
    return cubes, gt


def _compile(fn, *args, donate=()):
    """Returns (jitted fn, its compiled executable for these args, compile seconds).

    The runs call the jitted function, as a training loop does: its C++ dispatch path
    costs less per call than the ``Compiled`` object's (cpu-tiny's train step 9.3
    against 10.1 ms, session 14), and the executable compiled here is the one it
    finds in JAX's compilation cache, so nothing compiles twice."""
    jitted = jax.jit(fn, donate_argnums=donate)
    start = time.perf_counter()
    compiled = jitted.lower(*args).compile()
    return jitted, compiled, time.perf_counter() - start


def build_jax(preset: str, cubes_np, gt_np, forward_only: bool, matmul_dtype="float32"):
    """Compiled JAX forward/train step for one preset; returns (info, fwd_fn, train_fn)."""
    head = vtp_head_preset(preset, NUM_JOINTS, matmul_dtype=matmul_dtype)
    grid = VoxelGrid((0.0, 0.0, 0.0), CUBE_SIZE_MM, tuple(head.cube_shape))
    cubes, gt = jnp.asarray(cubes_np), jnp.asarray(gt_np)
    p = cubes.shape[0]
    valid, vis = jnp.ones(p, bool), jnp.ones((p, NUM_JOINTS), bool)
    variables = jax.jit(lambda k: head.init(k, cubes, valid, train=False))(jax.random.key(0))
    params, stats = variables["params"], variables["batch_stats"]
    tx = optax.adam(LEARNING_RATE)

    def joints_of(volumes):  # [P, X, Y, Z, J] -> [P, J, 3]
        return jax.vmap(lambda v: soft_argmax(v.transpose(3, 0, 1, 2), grid))(volumes)

    def forward(params, stats, cubes):
        vol = head.apply({"params": params, "batch_stats": stats}, cubes, valid, train=False)
        return joints_of(vol)

    def loss_fn(params, stats, cubes, gt, key):
        k_drop, k_gumbel = jax.random.split(key)
        vol, upd = head.apply({"params": params, "batch_stats": stats}, cubes, valid,
                              train=True, rngs={"dropout": k_drop, "gumbel": k_gumbel},
                              mutable=["batch_stats"])
        return pose_l1_loss(joints_of(vol), gt, vis, valid), upd["batch_stats"]

    def train_step(params, stats, opt_state, cubes, gt, key, step):
        # The step's key is folded in inside the step, as vtp_jax.training.loop does.
        (loss, stats), grads = jax.value_and_grad(loss_fn, has_aux=True)(
            params, stats, cubes, gt, jax.random.fold_in(key, step))
        updates, opt_state = tx.update(grads, opt_state, params)
        return optax.apply_updates(params, updates), stats, opt_state, loss

    info = {"params": count_params(params)}
    fwd, compiled, info["compile_forward_s"] = _compile(forward, params, stats, cubes)
    info["flops_forward"] = _timing.xla_flops(compiled)
    info["model_flops_forward"] = _timing.model_flops(forward, params, stats, cubes)
    info["xla_peak_mb_forward"] = _peak_mb(compiled)
    fwd_fn = lambda: jax.block_until_ready(fwd(params, stats, cubes))  # noqa: E731
    info["first_forward_s"] = _timing.time_once(fwd_fn)
    train_fn = None
    if not forward_only:
        opt_state = tx.init(params)
        key = jax.random.key(1)
        step, compiled, info["compile_train_s"] = _compile(
            train_step, params, stats, opt_state, cubes, gt, key, np.int32(0),
            donate=(0, 1, 2))
        info["flops_train"] = _timing.xla_flops(compiled)
        info["model_flops_train"] = _timing.model_flops(
            train_step, params, stats, opt_state, cubes, gt, key, np.int32(0))
        info["xla_peak_mb_train"] = _peak_mb(compiled)
        # The state is carried (and donated) from step to step, as in a training loop.
        state = [jax.tree.map(jnp.copy, (params, stats, opt_state)), 0]

        def train_fn():
            state[1] += 1
            out = step(*state[0], cubes, gt, key, np.int32(state[1]))
            state[0] = jax.block_until_ready(out[:3])

        info["first_train_s"] = _timing.time_once(train_fn)
    info["rss_mb_after_build"] = _timing.rss_mb()
    return info, fwd_fn, train_fn


def build_torch(preset: str, cubes_np, gt_np, forward_only: bool):
    """Eager PyTorch forward/train step for one preset; returns (info, fwd_fn, train_fn)."""
    import torch

    import torch_reference as tr

    torch.manual_seed(0)
    head = tr.torch_head_preset(preset, NUM_JOINTS)
    shape = tuple(VTP_HEAD_PRESETS[preset]["cube_shape"])
    cubes = torch.from_numpy(np.ascontiguousarray(cubes_np.transpose(0, 4, 1, 2, 3)))
    gt = torch.from_numpy(gt_np)
    vis = torch.ones(gt.shape[:2], dtype=torch.bool)
    coords = tr.grid_coordinates((0.0, 0.0, 0.0), CUBE_SIZE_MM, shape)[None].expand(
        cubes.shape[0], -1, -1).contiguous()  # [P, L, 3]
    opt = torch.optim.Adam(head.parameters(), lr=LEARNING_RATE)

    def fwd_fn():
        head.eval()
        with torch.inference_mode():
            return tr.soft_argmax(head(cubes), coords)

    def train_fn():
        head.train()
        opt.zero_grad(set_to_none=True)
        loss = tr.pose_l1_loss(tr.soft_argmax(head(cubes), coords), gt, vis)
        loss.backward()
        opt.step()
        return loss

    info = {"params": tr.count_params(head), "threads": torch.get_num_threads()}
    info["first_forward_s"] = _timing.time_once(fwd_fn)
    if not forward_only:
        info["first_train_s"] = _timing.time_once(train_fn)
    info["rss_mb_after_build"] = _timing.rss_mb()
    return info, fwd_fn, (None if forward_only else train_fn)


def bench_preset(preset, args, peaks):
    cubes, gt = _inputs(preset, args.batch)
    frameworks = ["jax", "torch"] if args.framework == "both" else [args.framework]
    built = {}
    matmul_dtype = _timing.matmul_dtype_of(preset, args)
    for fw in frameworks:
        if fw == "jax":
            print(f"[{preset}] JAX Dense products: {matmul_dtype}")
            built[fw] = build_jax(preset, cubes, gt, args.forward_only, matmul_dtype)
        else:
            built[fw] = build_torch(preset, cubes, gt, args.forward_only)
    result = {"preset": preset, "batch": args.batch, "num_joints": NUM_JOINTS,
              "jax_matmul_dtype": matmul_dtype,
              **{fw: built[fw][0] for fw in frameworks}}
    if len(frameworks) == 2:
        pj, pt = built["jax"][0]["params"], built["torch"][0]["params"]
        print(f"[{preset}] parameters: jax {pj:,}  torch {pt:,}")
        if pj != pt:
            raise SystemExit(f"bench_head: parameter counts differ for {preset}: jax {pj} "
                             f"vs torch {pt}")
    phases = ["forward"] if args.forward_only else ["forward", "train"]
    # Where the matmul rate is a target's yardstick, each round also times the matmul
    # in each framework, so that every step time is set against the rate of its own
    # round: the host's rate swings within minutes (120-200 GFLOP/s within the hour).
    matmuls = {}
    if TARGETS.get(preset, (None, None))[1] is not None and args.matmul_runs > 0:
        matmuls = {f"{fw} matmul": (_timing.jax_matmul if fw == "jax"
                                    else _timing.torch_matmul)() for fw in frameworks}
    for phase in phases:
        fns = {fw: built[fw][1 if phase == "forward" else 2] for fw in frameworks}
        fns.update({name: fn for name, (fn, _) in matmuls.items()})
        measured = _timing.alternate(fns, runs=args.runs, warmup=args.warmup,
                                     settle_fn=_timing.settle_fn(args))
        times = measured.times
        result[f"{phase}_rounds"] = measured.summary()
        jax_info = built["jax"][0] if "jax" in built else {}
        counts = {"": jax_info.get(f"flops_{phase}"),
                  "model_": jax_info.get(f"model_flops_{phase}")}
        for fw in frameworks:
            t = _timing.median(times[fw])
            entry = result[fw]
            entry[f"{phase}_s"], entry[f"{phase}_runs_s"] = t, times[fw]
            if f"{fw} matmul" in matmuls:
                mm_flops = matmuls[f"{fw} matmul"][1]
                rates = [mm_flops / s for s in times[f"{fw} matmul"]]
                entry[f"{phase}_matmul_runs_flops_per_s"] = rates
                entry[f"{phase}_matmul_flops_per_s"] = _timing.median(rates)
            else:
                rates = [peaks[fw]] * len(times[fw]) if peaks.get(fw) else None
            for prefix, flops in counts.items():
                if flops is not None and rates:
                    entry[f"{phase}_{prefix}flops_per_s"] = flops / t
                    entry[f"{phase}_{prefix}frac_of_matmul"] = _timing.utilisation(
                        flops, times[fw], rates)
        if matmuls:
            print(f"[{preset}] {phase}: matmul in the rounds " + ", ".join(
                f"{fw} {result[fw][f'{phase}_matmul_flops_per_s'] / 1e9:.1f}"
                for fw in frameworks) + " GFLOP/s")
        if len(frameworks) == 2:
            ratios = _timing.pair_ratios(times["torch"], times["jax"])
            result[f"{phase}_speedup"] = _timing.median(ratios)
            result[f"{phase}_speedup_runs"] = ratios
    result["rss_peak_mb"] = _timing.peak_rss_mb()
    return result


def _rows(results, phases):
    rows = []
    for r in results:
        target_speedup, target_frac = TARGETS.get(r["preset"], (None, None))
        for phase in phases:
            row = {"preset": r["preset"], "P": r["batch"], "phase": phase,
                   "speedup": r.get(f"{phase}_speedup"), "target": target_speedup,
                   "pairs IQR": _timing.format_range(r.get(f"{phase}_speedup_runs", [])),
                   "dropped": _timing.dropped_cell(r.get(f"{phase}_rounds"))}
            for fw in ("jax", "torch"):
                if fw in r:
                    row[f"{fw} ms"] = 1e3 * r[fw][f"{phase}_s"]
                    row[f"{fw} %peak"] = 100 * r[fw].get(f"{phase}_frac_of_matmul", np.nan)
                    row[f"{fw} model %peak"] = 100 * r[fw].get(
                        f"{phase}_model_frac_of_matmul", np.nan)
                    row[f"{fw} params"] = r[fw]["params"]
            if "jax" in r:
                row["GFLOP"] = r["jax"].get(f"flops_{phase}", np.nan) / 1e9
                row["model GFLOP"] = r["jax"].get(f"model_flops_{phase}", np.nan) / 1e9
                row["compile s"] = r["jax"].get(f"compile_{phase}_s")
                row["XLA MB"] = r["jax"].get(f"xla_peak_mb_{phase}")
            if target_frac is not None:
                row["target %peak"] = 100 * target_frac
            rows.append(row)
    return rows


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--preset", nargs="+", default=["cpu-tiny"],
                        choices=sorted(VTP_HEAD_PRESETS))
    parser.add_argument("--framework", choices=("jax", "torch", "both"), default="both")
    parser.add_argument("--batch", type=int, default=1, help="proposals P per call")
    parser.add_argument("--runs", type=int, default=5)
    parser.add_argument("--warmup", type=int, default=1)
    parser.add_argument("--forward-only", action="store_true")
    parser.add_argument("--matmul-runs", type=int, default=3,
                        help="timed 4096^2 matmuls per framework at the start (0: skip them "
                             "and the matmuls in released's and paper's rounds)")
    parser.add_argument("--torch-threads", type=int, default=2)
    _timing.add_matmul_dtype_flag(parser)
    _timing.add_run_setting_flags(parser)
    parser.add_argument("--json", type=pathlib.Path, default=None)
    args = parser.parse_args()
    settings = _timing.apply_run_setting_flags(args)
    if args.runs < 1 or args.batch < 1:
        parser.error("--runs and --batch must be >= 1")

    frameworks = ["jax", "torch"] if args.framework == "both" else [args.framework]
    versions = {"jax": jax.__version__, "device": str(jax.devices()[0])}
    if "torch" in frameworks:
        import torch

        torch.set_num_threads(args.torch_threads)
        versions["torch"] = torch.__version__
    load_before = _timing.load_average()
    peaks = {}
    if args.matmul_runs > 0:
        for fw in frameworks:
            fn = _timing.jax_matmul_flops if fw == "jax" else _timing.torch_matmul_flops
            peaks[fw] = fn(runs=args.matmul_runs)
            print(f"{fw} float32 {_timing.MATMUL_N}^2 matmul: {peaks[fw] / 1e9:.1f} GFLOP/s")
    results = [bench_preset(preset, args, peaks) for preset in args.preset]
    phases = ["forward"] if args.forward_only else ["forward", "train"]
    columns = ["preset", "P", "phase", "jax ms", "torch ms", "speedup", "pairs IQR", "dropped",
               "target", "GFLOP", "jax %peak", "torch %peak", "model GFLOP",
               "jax model %peak", "torch model %peak", "target %peak", "compile s", "XLA MB"]
    _timing.print_table(_rows(results, phases), [
        c for c in columns if c not in ("torch ms", "pairs IQR") or "torch" in frameworks])
    print(_timing.DROPPED_LEGEND)
    print(f"peak RSS {_timing.peak_rss_mb():.0f} MiB; load average before {load_before}, "
          f"after {_timing.load_average()}")
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps({
            "versions": versions, "platform": platform.platform(), "cpu_count": _cpu_count(),
            "max_foreign_share": _cpu_load.MAX_FOREIGN_SHARE,
            "load_average_before": load_before, "load_average_after": _timing.load_average(),
            "matmul_flops_per_s": peaks, "runs": args.runs, "warmup": args.warmup,
            **settings, "results": results}, indent=2))
        print(f"wrote {args.json}")


def _cpu_count():
    import os

    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()


if __name__ == "__main__":
    main()
