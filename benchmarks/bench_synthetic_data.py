"""Synthetic-data throughput: per-sample time and batch-iterator rates (CPU, numpy).

Shelf preset: 5 real Shelf cameras (or the built-in 5-camera rig when the data folder
is missing), 800x608 input, 200x152 heatmaps, 80x80x20 CPN grid, P_max = 10, the
procedural pose bank. Prints a table and optionally writes JSON.

    .venv/bin/python benchmarks/bench_synthetic_data.py --json benchmarks/out/synthetic.json
"""

import argparse
import json
import os
import pathlib
import platform
import time

import numpy as np

from vtp_jax.data import pipeline, rigs, synthetic
from vtp_jax.data.detector_noise import DetectorNoise
from vtp_jax.data.procedural_poses import procedural_pose_bank
from vtp_jax.geometry.cameras import stack_cameras


def _cameras():
    data = pathlib.Path(os.environ.get("VTP_DATA_DIR",
                                       pathlib.Path(__file__).resolve().parents[2] / "shared"
                                       / "data"))
    path = data / "calibration" / "calibration_shelf.json"
    if path.exists():
        from vtp_jax.data.calibration import load_calibration
        return stack_cameras(list(load_calibration(path).values())), "shelf calibration"
    return rigs.default_rig(5), "default_rig(5)"


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--samples", type=int, default=60)
    parser.add_argument("--batch_size", type=int, default=4)
    parser.add_argument("--batches", type=int, default=15)
    parser.add_argument("--workers", type=int, nargs="*", default=[2])
    parser.add_argument("--json", type=str, default=None)
    args = parser.parse_args()

    cams, cam_source = _cameras()
    bank = procedural_pose_bank(2000)
    rows = []
    for noise_name, noise in (("none", None), ("default", DetectorNoise())):
        ds = pipeline.SyntheticDataset(bank, cams, synthetic.SHELF_SCENE, rigs.SHELF_SPACE,
                                       (800, 608), (200, 152), 10, noise=noise, seed=0)
        ds.sample(0)
        times, cpu = [], []
        for i in range(args.samples):
            t, c = time.perf_counter(), time.process_time()
            ds.sample(i)
            times.append(time.perf_counter() - t)
            cpu.append(time.process_time() - c)
        # CPU time is the load-independent number on a shared machine.
        rows.append(dict(case=f"sample (noise={noise_name})", ms_per_sample=1e3 * np.mean(times),
                         p90_ms=1e3 * np.percentile(times, 90), cpu_ms=1e3 * np.mean(cpu)))
    ds = pipeline.SyntheticDataset(bank, cams, synthetic.SHELF_SCENE, rigs.SHELF_SPACE,
                                   (800, 608), (200, 152), 10, noise=DetectorNoise(), seed=0)
    configs = [("serial", 0, False)] + [(f"{n} threads", n, False) for n in args.workers] + \
        [(f"{n} processes", n, True) for n in args.workers]
    for name, workers, processes in configs:
        it = pipeline.batch_iterator(ds, args.batch_size, num_workers=workers,
                                     use_processes=processes)
        next(it)  # start-up (process spawn) is not counted
        t = time.perf_counter()
        for _ in range(args.batches):
            next(it)
        dt = time.perf_counter() - t
        it.close()
        n = args.batches * args.batch_size
        rows.append(dict(case=f"batch_iterator {name}, B={args.batch_size}",
                         ms_per_sample=1e3 * dt / n, p90_ms=float("nan"), cpu_ms=float("nan")))

    print(f"cameras: {cam_source}; cpu cores: {os.cpu_count()}; {platform.processor()}")
    print(f"load average: {os.getloadavg()[0]:.1f}")
    print(f"{'case':45s} {'ms/sample':>10s} {'p90 ms':>8s} {'cpu ms':>8s}")
    for r in rows:
        print(f"{r['case']:45s} {r['ms_per_sample']:10.2f} {r['p90_ms']:8.2f} "
              f"{r['cpu_ms']:8.2f}")
    if args.json:
        pathlib.Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        pathlib.Path(args.json).write_text(json.dumps(
            dict(cameras=cam_source, cpu_count=os.cpu_count(), rows=rows), indent=2))


if __name__ == "__main__":
    main()
