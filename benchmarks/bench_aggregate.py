"""Benchmark of geometry.projection.aggregate_views (the project layer) on CPU/GPU.

5 Shelf views, 17 x 152 x 200 heatmaps, the CPN grid 80 x 80 x 20 over the Shelf space and a
32^3 person cube; forward and forward + gradient w.r.t. the heatmaps. Reports compile time
(first call) and the median of repeated calls after warm-up.

    .venv/bin/python benchmarks/bench_aggregate.py [--repeats 7] [--json OUT.json]
"""

import argparse
import json
import os
import pathlib
import statistics
import time

import jax
import jax.numpy as jnp

from vtp_jax.data.calibration import load_calibration
from vtp_jax.geometry.cameras import stack_cameras
from vtp_jax.geometry.projection import aggregate_views
from vtp_jax.geometry.voxels import VoxelGrid


DATA_DIR = pathlib.Path(os.environ.get(
    "VTP_DATA_DIR", pathlib.Path(__file__).resolve().parents[2] / "shared" / "data"))
INPUT_WH = (800, 608)  # px, Shelf network input
HEATMAP_SHAPE = (5, 17, 152, 200)  # [V, J, H, W]
GRIDS = {
    "cpn_80x80x20": VoxelGrid((450.0, -320.0, 800.0), (8000.0, 8000.0, 2000.0), (80, 80, 20)),
    "person_32^3": VoxelGrid((450.0, -320.0, 900.0), (2000.0, 2000.0, 2000.0), (32, 32, 32)),
}


def time_fn(fn, args, repeats):
    start = time.perf_counter()
    jax.block_until_ready(fn(*args))
    first = time.perf_counter() - start
    jax.block_until_ready(fn(*args))  # warm-up
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        jax.block_until_ready(fn(*args))
        times.append(time.perf_counter() - start)
    return first, statistics.median(times), times


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=7)
    parser.add_argument("--json", type=pathlib.Path, default=None)
    args = parser.parse_args()

    cams = stack_cameras(list(load_calibration(DATA_DIR / "calibration/calibration_shelf.json")
                              .values()))
    heatmaps = jax.random.uniform(jax.random.key(0), HEATMAP_SHAPE)
    rows = []
    for grid_name, grid in GRIDS.items():
        def forward(hm, cameras, grid=grid):
            return aggregate_views(hm, cameras, grid, input_wh=INPUT_WH)

        def loss(hm, cameras, grid=grid):
            return jnp.sum(aggregate_views(hm, cameras, grid, input_wh=INPUT_WH) ** 2)

        for mode, fn in (("forward", jax.jit(forward)),
                         ("forward+grad", jax.jit(jax.value_and_grad(loss)))):
            first, median, times = time_fn(fn, (heatmaps, cams), args.repeats)
            rows.append({"grid": grid_name, "mode": mode, "first_call_s": first,
                         "median_s": median, "min_s": min(times), "repeats": len(times)})

    device = jax.devices()[0]
    print(f"device: {device.platform} ({device.device_kind}), jax {jax.__version__}, "
          f"heatmaps {HEATMAP_SHAPE}")
    print(f"{'grid':<14} {'mode':<13} {'compile+1st (s)':>16} {'median (s)':>11} {'min (s)':>9}")
    for r in rows:
        print(f"{r['grid']:<14} {r['mode']:<13} {r['first_call_s']:>16.3f} {r['median_s']:>11.4f} "
              f"{r['min_s']:>9.4f}")
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps({"device": str(device), "jax": jax.__version__,
                                         "heatmap_shape": HEATMAP_SHAPE, "rows": rows}, indent=1))


if __name__ == "__main__":
    main()
