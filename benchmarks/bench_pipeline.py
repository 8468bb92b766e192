"""Whole-frame inference (one Shelf frame, 5 views), JAX VTPNet vs the eager PyTorch reference.

Usage:
  .venv/bin/python benchmarks/bench_pipeline.py --json benchmarks/out/pipeline.json
  .venv/bin/python benchmarks/bench_pipeline.py --big   # adds the `paper` head (32^3 cubes)

One frame = aggregation of the 5 Shelf views' heatmaps [5, 17, 152, 200] (input 800x608)
onto the CPN grid (80x80x20 over 8x8x2 m), the CPN V2V (default widths), 3x3x3 NMS +
top-10, aggregation of 10 proposal cubes (2 m, the head preset's cube shape) and the
heads + soft-argmax. By default all 10 proposals count as valid (the worst case; the
heatmaps are random and the weights untrained, so the proposal scores mean nothing).
``--valid N`` times a frame with N valid proposals instead (a Shelf frame holds up to
4 people): the JAX threshold is set between this frame's N-th and (N+1)-th scores, and
both frameworks run the head for those N only, as the reference does at inference.
The JAX heads' Dense products run in the precision the project's configs train the
preset with (``--matmul-dtype``, as in ``bench_head.py``), PyTorch's in float32.

JAX: ``vtp_jax.models.detector.VTPNet`` jitted in eval mode (``frame``), and each stage
jitted on its own to give its share; the convs' transformed kernels (the CPN's FFT
spectrum, the Winograd kernels of the CPN and the heads) are computed once before the
timed frames and stages (``vtp_jax.models.kernel_cache``), as in a frame loop with fixed
weights. PyTorch (``--framework both|torch``): the reference
structure of ``torch_reference.TorchFramePipeline``, eager, 2 threads, proposals one at a
time; stage shares from timers inside it. With both, the frameworks alternate run by
run, each timed run once the previous one's threads have gone idle (``_timing.settle``;
``--no-settle`` times them back to back), and ``speedup`` is the median per-run ratio of
frame times torch / jax.
"""

import argparse
import json
import os
import pathlib
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))
import _cpu_load  # noqa: E402
import _timing  # noqa: E402

from vtp_jax.data.calibration import load_calibration  # noqa: E402
from vtp_jax.geometry.cameras import stack_cameras  # noqa: E402
from vtp_jax.geometry.projection import aggregate_views  # noqa: E402
from vtp_jax.geometry.voxels import VoxelGrid  # noqa: E402
from vtp_jax.models.detector import VTPNet  # noqa: E402
from vtp_jax.models.kernel_cache import KERNEL_CACHE, with_kernel_cache  # noqa: E402
from vtp_jax.models.v2v import V2VNet  # noqa: E402
from vtp_jax.models.vtp_head import VTP_HEAD_PRESETS, vtp_head_preset  # noqa: E402
from vtp_jax.ops.nms3d import nms_topk  # noqa: E402
from vtp_jax.ops.soft_argmax import soft_argmax  # noqa: E402


DATA_DIR = pathlib.Path(os.environ.get(
    "VTP_DATA_DIR", pathlib.Path(__file__).resolve().parents[2] / "shared" / "data"))
CALIBRATION = "calibration/calibration_shelf.json"
NUM_JOINTS = 17
INPUT_WH = (800, 608)  # px, Shelf network input
HEATMAP_SHAPE = (5, NUM_JOINTS, 152, 200)  # [V, J, H, W]
CAPTURE = dict(center_mm=(450.0, -320.0, 800.0), size_mm=(8000.0, 8000.0, 2000.0),
               shape=(80, 80, 20))
CUBE_SIZE_MM = (2000.0, 2000.0, 2000.0)
MAX_PROPOSALS = 10
STAGES = ("aggregate_cpn", "cpn", "nms", "aggregate_cubes", "heads")
TARGET_SPEEDUP = 2.0  # issue 7: whole frame >= 2x the reference frames/s


def valid_threshold(scores, valid: int) -> float:
    """A proposal threshold under which exactly the ``valid`` best of ``scores``
    (descending) are valid: -inf for all, else midway between the valid-th score and the
    next."""
    scores = np.asarray(scores, np.float64)
    if not 0 <= valid <= len(scores):
        raise SystemExit(f"bench_pipeline: --valid must be in [0, {len(scores)}], got {valid}")
    if valid == len(scores):
        return float("-inf")
    if valid == 0:
        return float(scores[0]) + 1.0
    if not scores[valid - 1] > scores[valid]:
        raise SystemExit(f"bench_pipeline: scores {valid} and {valid + 1} tie "
                         f"({scores[valid]}); no threshold keeps exactly {valid} valid")
    return float(0.5 * (scores[valid - 1] + scores[valid]))


def _jax_frame(preset, heatmaps_np, cameras, runs, warmup, settle_fn, valid,
               matmul_dtype="float32"):
    """Builds the jitted frame and stage functions; returns (info, frame_fn, stage_fns)."""
    capture = VoxelGrid(CAPTURE["center_mm"], CAPTURE["size_mm"], CAPTURE["shape"])
    head = vtp_head_preset(preset, NUM_JOINTS, matmul_dtype=matmul_dtype)
    cube = VoxelGrid(CAPTURE["center_mm"], CUBE_SIZE_MM, tuple(head.cube_shape))
    net = VTPNet(head=head, capture_grid=capture, cube_grid=cube, input_wh=INPUT_WH,
                 max_proposals=MAX_PROPOSALS, threshold=float("-inf"))
    heatmaps = jnp.asarray(heatmaps_np)
    variables = jax.jit(lambda k: net.init(k, heatmaps, cameras, train=False))(
        jax.random.key(0))
    info = {"params": sum(x.size for x in jax.tree_util.tree_leaves(variables["params"]))}
    # As a frame loop with fixed weights would: the convs' transformed kernels are
    # computed once, not per frame (vtp_jax.models.kernel_cache).
    variables = with_kernel_cache(net, variables, heatmaps, cameras, train=False)
    info["kernel_cache"] = sorted({path[-1].key for path, _ in
                                   jax.tree_util.tree_leaves_with_path(
                                       variables.get(KERNEL_CACHE, {}))})
    threshold = float("-inf")
    if valid < MAX_PROPOSALS:  # this frame's scores decide the threshold
        scores = jax.jit(lambda v: net.apply(v, heatmaps, cameras, train=False)["scores"])(
            variables)
        threshold = valid_threshold(scores, valid)
        net = net.clone(threshold=threshold)
    # None: every proposal valid (-inf, which strict JSON cannot hold).
    info["threshold"] = threshold if np.isfinite(threshold) else None
    info["valid_proposals"] = valid

    # Timed through the jitted function, as a frame loop calls it (its C++ dispatch);
    # the executable compiled here is the one it finds in JAX's compilation cache.
    frame = jax.jit(lambda v, hm, cams: net.apply(v, hm, cams, train=False))
    start = time.perf_counter()
    frame.lower(variables, heatmaps, cameras).compile()
    info["compile_frame_s"] = time.perf_counter() - start
    frame_fn = lambda: jax.block_until_ready(frame(variables, heatmaps, cameras))  # noqa: E731
    info["first_frame_s"] = _timing.time_once(frame_fn)
    got = int(frame_fn()["valid"].sum())
    if got != valid:
        raise SystemExit(f"bench_pipeline: the JAX frame has {got} valid proposals at "
                         f"threshold {threshold}, expected {valid}")

    # Stages, each jitted on its own, fed with the previous stage's real outputs.
    v2v = V2VNet(1)
    volume_like = jnp.zeros((1, *capture.shape, NUM_JOINTS))
    v2v_vars = jax.jit(lambda k: v2v.init(k, volume_like, train=False))(jax.random.key(1))
    v2v_vars = with_kernel_cache(v2v, v2v_vars, volume_like, train=False)
    cubes_like = jnp.zeros((MAX_PROPOSALS, *cube.shape, NUM_JOINTS))
    all_valid = jnp.ones(MAX_PROPOSALS, bool)
    head_vars = jax.jit(lambda k: head.init(k, cubes_like, all_valid, train=False))(
        jax.random.key(2))
    # The heads' stage reads the cache too, as the frame's proposal scan does.
    head_vars = with_kernel_cache(head, head_vars, cubes_like, all_valid, train=False)
    agg_cpn = jax.jit(lambda hm, cams: aggregate_views(hm, cams, capture, input_wh=INPUT_WH,
                                                       channels_last=True))
    cpn = jax.jit(lambda v, vol: v2v.apply(v, vol[None], train=False)[0, ..., 0])
    nms = jax.jit(lambda root: nms_topk(root, capture, k=MAX_PROPOSALS, threshold=threshold))
    agg_cubes = jax.jit(lambda hm, cams, centers: jax.vmap(
        lambda c: aggregate_views(hm, cams, cube, input_wh=INPUT_WH, center_mm=c,
                                  channels_last=True))(centers))

    def heads_fn(v, cubes, centers):  # cubes [K, X, Y, Z, J]
        vol = head.apply(v, cubes, jnp.arange(MAX_PROPOSALS) < valid,
                         train=False)  # [K, X, Y, Z, J]
        return jax.vmap(lambda x, c: soft_argmax(x.transpose(3, 0, 1, 2), cube, center_mm=c))(
            vol, centers)  # [K, J, 3]
    heads = jax.jit(heads_fn)

    volume = agg_cpn(heatmaps, cameras)
    root = cpn(v2v_vars, volume)
    centers = nms(root)[0]
    cubes = agg_cubes(heatmaps, cameras, centers)
    block = jax.block_until_ready
    stage_fns = {
        "aggregate_cpn": lambda: block(agg_cpn(heatmaps, cameras)),
        "cpn": lambda: block(cpn(v2v_vars, volume)),
        "nms": lambda: block(nms(root)),
        "aggregate_cubes": lambda: block(agg_cubes(heatmaps, cameras, centers)),
        "heads": lambda: block(heads(head_vars, cubes, centers)),
    }
    # Alternated like the frames, so that rounds other processes disturbed are dropped
    # too: timed one after the other, a slow spell of the host once put the stages' sum
    # at twice the frame's time.
    measured = _timing.alternate(stage_fns, runs=runs, warmup=max(warmup, 1),
                                 settle_fn=settle_fn)
    stages = {name: _timing.median(t) for name, t in measured.times.items()}
    info["stages_s"], info["stage_rounds"] = stages, measured.summary()
    total = sum(stages.values())
    info["stage_shares"] = {name: t / total for name, t in stages.items()}
    return info, frame_fn


def _torch_frame(preset, heatmaps_np, cameras, valid):
    import torch

    import torch_reference as tr

    torch.manual_seed(0)
    head = tr.torch_head_preset(preset, NUM_JOINTS)
    pipe = tr.TorchFramePipeline(
        head, tr.cameras_to_torch(cameras), num_joints=NUM_JOINTS,
        capture_center=CAPTURE["center_mm"], capture_size=CAPTURE["size_mm"],
        capture_shape=CAPTURE["shape"], cube_shape=VTP_HEAD_PRESETS[preset]["cube_shape"],
        cube_size=CUBE_SIZE_MM, input_wh=INPUT_WH, max_proposals=MAX_PROPOSALS,
        valid_slots=valid).eval()
    heatmaps = torch.from_numpy(heatmaps_np)
    stage_times = {}

    def frame_fn():
        with torch.inference_mode():
            return pipe(heatmaps, stage_times)

    info = {"params": tr.count_params(pipe), "threads": torch.get_num_threads(),
            "first_frame_s": _timing.time_once(frame_fn)}
    stage_times.clear()
    return info, frame_fn, stage_times


def bench_preset(preset, args, heatmaps, cameras):
    frameworks = ["jax", "torch"] if args.framework == "both" else [args.framework]
    result = {"preset": preset, "cube_shape": VTP_HEAD_PRESETS[preset]["cube_shape"],
              "valid_proposals": args.valid,
              "jax_matmul_dtype": _timing.matmul_dtype_of(preset, args)}
    fns = {}
    torch_stages = None
    if "jax" in frameworks:
        print(f"[{preset}] JAX heads' Dense products: {result['jax_matmul_dtype']}")
        result["jax"], fns["jax"] = _jax_frame(preset, heatmaps, cameras, args.runs,
                                               args.warmup, _timing.settle_fn(args),
                                               args.valid, result["jax_matmul_dtype"])
    if "torch" in frameworks:
        result["torch"], fns["torch"], torch_stages = _torch_frame(preset, heatmaps, cameras,
                                                                   args.valid)
    if len(frameworks) == 2 and result["jax"]["params"] != result["torch"]["params"]:
        raise SystemExit(f"bench_pipeline: parameter counts differ for {preset}: jax "
                         f"{result['jax']['params']} vs torch {result['torch']['params']}")
    for _ in range(args.warmup):
        for fn in fns.values():
            fn()
    if torch_stages is not None:
        torch_stages.clear()  # only the timed runs below count
    measured = _timing.alternate(fns, runs=args.runs, warmup=0,
                                 settle_fn=_timing.settle_fn(args))
    times = measured.times
    result["rounds"] = measured.summary()
    for fw in frameworks:
        t = _timing.median(times[fw])
        result[fw].update(frame_s=t, frames_per_s=1.0 / t, frame_runs_s=times[fw])
    if torch_stages is not None:
        # Every round run adds to the stage clocks, the discarded ones too.
        stages = {name: torch_stages.get(name, 0.0) / measured.rounds for name in STAGES}
        total = sum(stages.values())
        result["torch"]["stages_s"] = stages
        result["torch"]["stage_shares"] = {n: s / total for n, s in stages.items()}
    if len(frameworks) == 2:
        ratios = _timing.pair_ratios(times["torch"], times["jax"])
        result["speedup"], result["speedup_runs"] = _timing.median(ratios), ratios
    return result


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--preset", nargs="+", default=["cpu-small"],
                        choices=sorted(VTP_HEAD_PRESETS))
    parser.add_argument("--big", action="store_true", help="also the `paper` preset")
    parser.add_argument("--framework", choices=("jax", "torch", "both"), default="both")
    parser.add_argument("--runs", type=int, default=5)
    parser.add_argument("--valid", type=int, default=MAX_PROPOSALS,
                        help="valid proposals of the frame (default all: the worst case)")
    parser.add_argument("--warmup", type=int, default=1)
    parser.add_argument("--torch-threads", type=int, default=2)
    _timing.add_matmul_dtype_flag(parser)
    _timing.add_run_setting_flags(parser)
    parser.add_argument("--json", type=pathlib.Path, default=None)
    args = parser.parse_args()
    settings = _timing.apply_run_setting_flags(args)
    presets = list(args.preset) + (["paper"] if args.big and "paper" not in args.preset else [])
    if args.framework != "jax":
        import torch

        torch.set_num_threads(args.torch_threads)
    cameras = stack_cameras(list(load_calibration(DATA_DIR / CALIBRATION).values()))
    rng = np.random.default_rng(0)
    heatmaps = rng.uniform(size=HEATMAP_SHAPE).astype(np.float32)  # [V, J, H, W]
    load_before = _timing.load_average()
    results = [bench_preset(p, args, heatmaps, cameras) for p in presets]

    rows = []
    for r in results:
        row = {"preset": r["preset"], "valid": r["valid_proposals"],
               "speedup": r.get("speedup"), "target": TARGET_SPEEDUP,
               "pairs IQR": _timing.format_range(r.get("speedup_runs", [])),
               "dropped": _timing.dropped_cell(r.get("rounds"))}
        for fw in ("jax", "torch"):
            if fw in r:
                row[f"{fw} frame ms"] = 1e3 * r[fw]["frame_s"]
                row[f"{fw} fps"] = r[fw]["frames_per_s"]
                for stage, share in r[fw].get("stage_shares", {}).items():
                    row[f"{fw} {stage} %"] = 100 * share
        row["jax compile s"] = r.get("jax", {}).get("compile_frame_s")
        rows.append(row)
    columns = ["preset", "valid", "jax frame ms", "jax fps", "torch frame ms", "torch fps",
               "speedup", "pairs IQR", "dropped", "target", "jax compile s"]
    _timing.print_table(rows, columns)
    share_cols = ["preset"] + [f"{fw} {s} %" for fw in ("jax", "torch") for s in STAGES]
    _timing.print_table(rows, [c for c in share_cols if c == "preset" or any(c in r for r in rows)])
    print(_timing.DROPPED_LEGEND)
    print(f"peak RSS {_timing.peak_rss_mb():.0f} MiB; load average before {load_before}, "
          f"after {_timing.load_average()}")
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps({
            "jax": jax.__version__, "device": str(jax.devices()[0]),
            **settings, "max_foreign_share": _cpu_load.MAX_FOREIGN_SHARE,
            "load_average_before": load_before, "load_average_after": _timing.load_average(),
            "rss_peak_mb": _timing.peak_rss_mb(), "runs": args.runs, "results": results},
            indent=2))
        print(f"wrote {args.json}")


if __name__ == "__main__":
    main()
