"""Benchmark of the attention ops (sinkhorn, local, dense): forward and forward+backward wall
time and memory (compiled ``memory_analysis()`` temp+args+output, and process RSS growth).

Shapes follow VTP: d = 256 split into 2 heads of 128, bucket 128, L in {4096 ... 32768}.
A configuration whose compiled memory (for dense: at least the 2 * H * L^2 floats of logits
and probabilities, which XLA:CPU's analysis misses for the forward) exceeds ``--max-gib``
(default 8) is reported as infeasible without running (dense at L = 32768, and dense
forward+backward at L >= 16384).

Usage: python benchmarks/bench_attention.py [--json OUT] [--lengths 4096 8192] [--repeats 3]
"""

import argparse
import json
import platform
import resource
import statistics
import time

import jax
import jax.numpy as jnp
import psutil

from vtp_jax.ops import attention as att


GIB = 1024**3


def make_fn(method: str, bucket_size: int, key: jax.Array):
    if method == "sinkhorn":
        return lambda q, k, v: att.sinkhorn_attention(q, k, v, bucket_size=bucket_size, key=key)
    if method == "local":
        return lambda q, k, v: att.local_bucket_attention(q, k, v, bucket_size=bucket_size)
    if method == "dense":
        return att.dense_attention
    raise ValueError(f"bench_attention: unknown method {method!r}")


def compiled_bytes(compiled) -> int | None:
    mem = compiled.memory_analysis()
    if mem is None:
        return None
    return int(mem.temp_size_in_bytes + mem.argument_size_in_bytes + mem.output_size_in_bytes)


def time_it(fn, args, repeats: int) -> float:
    jax.block_until_ready(fn(*args))  # warm-up (also faults in the buffers)
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def bench_one(method, length, heads, dim_head, bucket_size, repeats, max_bytes):
    keys = jax.random.split(jax.random.key(0), 5)
    q, k, v, ct = (jax.random.normal(kk, (length, heads, dim_head)) for kk in keys[:4])
    fn = make_fn(method, bucket_size, keys[4])
    fwd = jax.jit(fn)
    fwd_bwd = jax.jit(jax.grad(lambda q, k, v: jnp.sum(fn(q, k, v) * ct), argnums=(0, 1, 2)))
    row = {"method": method, "L": length, "heads": heads, "dim_head": dim_head,
           "bucket_size": bucket_size}
    proc = psutil.Process()
    for name, f in (("fwd", fwd), ("fwd_bwd", fwd_bwd)):
        t0 = time.perf_counter()
        compiled = f.lower(q, k, v).compile()
        row[f"{name}_compile_s"] = time.perf_counter() - t0
        nbytes = compiled_bytes(compiled)
        row[f"{name}_compiled_gib"] = None if nbytes is None else nbytes / GIB
        # XLA:CPU under-reports the dense forward (its [H, L, L] logits live inside a
        # fusion: 0.22 GiB reported at L = 32768 while RSS grew by 13.7 GiB), so dense is
        # also bounded below by logits + probabilities, 2 * H * L^2 floats.
        floor = 2 * heads * length**2 * q.dtype.itemsize if method == "dense" else 0
        row[f"{name}_estimate_gib"] = max(nbytes or 0, floor) / GIB
        if max(nbytes or 0, floor) > max_bytes:
            row[f"{name}_s"] = None
            row[f"{name}_status"] = "infeasible (memory analysis or dense L^2 floor > max)"
            continue
        rss0 = proc.memory_info().rss
        peak0 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
        row[f"{name}_s"] = time_it(compiled, (q, k, v), repeats)
        row[f"{name}_rss_delta_gib"] = (proc.memory_info().rss - rss0) / GIB
        peak1 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024
        row[f"{name}_peak_rss_growth_gib"] = max(peak1 - peak0, 0) / GIB
        row[f"{name}_status"] = "ok"
        del compiled
    return row


def fmt(x, spec):
    return "-" if x is None else format(x, spec)


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--json", default=None, help="write the results to this JSON file")
    parser.add_argument("--lengths", type=int, nargs="+", default=[4096, 8192, 16384, 32768])
    parser.add_argument("--methods", nargs="+", default=["sinkhorn", "local", "dense"])
    parser.add_argument("--heads", type=int, default=2)
    parser.add_argument("--dim-head", type=int, default=128)
    parser.add_argument("--bucket-size", type=int, default=128)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--max-gib", type=float, default=8.0)
    args = parser.parse_args()

    rows = []
    for method in args.methods:
        for length in args.lengths:
            row = bench_one(method, length, args.heads, args.dim_head, args.bucket_size,
                            args.repeats, args.max_gib * GIB)
            rows.append(row)
            print(json.dumps(row), flush=True)

    header = (f"{'method':9s} {'L':>6s} {'fwd s':>8s} {'f+b s':>8s} {'fwd GiB':>8s} "
              f"{'f+b GiB':>8s} {'f+b RSS+':>8s}  status")
    print("\n" + header + "\n" + "-" * len(header))
    for r in rows:
        print(f"{r['method']:9s} {r['L']:6d} {fmt(r['fwd_s'], '8.3f')} "
              f"{fmt(r['fwd_bwd_s'], '8.3f')} {fmt(r['fwd_compiled_gib'], '8.3f')} "
              f"{fmt(r['fwd_bwd_compiled_gib'], '8.3f')} "
              f"{fmt(r.get('fwd_bwd_peak_rss_growth_gib'), '8.3f')}  "
              f"{r['fwd_status']}/{r['fwd_bwd_status']}")
    if args.json:
        meta = {"device": str(jax.devices()[0]), "backend": jax.default_backend(),
                "cpu_count": psutil.cpu_count(), "platform": platform.platform(),
                "jax": jax.__version__}
        with open(args.json, "w") as f:
            json.dump({"meta": meta, "rows": rows}, f, indent=1)


if __name__ == "__main__":
    main()
