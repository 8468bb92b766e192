"""Benchmark of the pose heads: forward and train-step time, compile time, peak memory.

Usage:
  .venv/bin/python benchmarks/bench_models.py --json benchmarks/out/models.json
  .venv/bin/python benchmarks/bench_models.py --big   # adds released/paper (~5 s/step CPU)

Per preset (batch 1 frame = P proposals, default 1): ``forward`` is the jitted eval
forward of the head + soft-argmax, ``train_step`` is fwd + bwd + Adam (lr 1e-4) of the
L1 pose loss with batch statistics. Times are the median of ``--repeats`` (>= 5) runs
after one warm-up; ``compile_s`` is lower + compile time; ``peak_mb`` is XLA's compiled
memory analysis (arguments + outputs + temporaries - aliased). The V2V PRN on the same
cube is listed as "prn@<preset>" for comparison.
"""

import argparse
import json
import time

import jax
import jax.numpy as jnp
import optax

import _timing  # noqa: E402  (benchmarks/ is on sys.path when run as a script)
from vtp_jax.geometry.voxels import VoxelGrid
from vtp_jax.losses import pose_l1_loss
from vtp_jax.models.layers import count_params
from vtp_jax.models.prn import PoseRegressionNet
from vtp_jax.models.vtp_head import VTP_HEAD_PRESETS, vtp_head_preset
from vtp_jax.ops.soft_argmax import soft_argmax


def _peak_mb(compiled) -> float:
    mem = compiled.memory_analysis()
    if mem is None:
        return float("nan")
    total = (mem.argument_size_in_bytes + mem.output_size_in_bytes + mem.temp_size_in_bytes
             - mem.alias_size_in_bytes)
    return total / 2**20


def _time(fn, args, repeats):
    """Median seconds of ``repeats`` calls after one warm-up (``_timing.time_runs``)."""
    call = lambda: jax.block_until_ready(fn(*args))  # noqa: E731
    return _timing.median(_timing.time_runs(call, runs=repeats, warmup=1))


def bench(name, head, cube_shape, num_joints, proposals, repeats):
    grid = VoxelGrid((0.0, 0.0, 0.0), (2000.0, 2000.0, 2000.0), cube_shape)
    key = jax.random.key(0)
    cubes = jax.random.uniform(key, (proposals, *cube_shape, num_joints))
    valid = jnp.ones(proposals, bool)
    gt = jax.random.normal(key, (proposals, num_joints, 3)) * 300.0
    vis = jnp.ones((proposals, num_joints), bool)
    variables = jax.jit(lambda k: head.init(k, cubes, valid, train=False))(key)
    params, stats = variables["params"], variables["batch_stats"]
    tx = optax.adam(1e-4)
    opt_state = tx.init(params)

    def predict(params, stats, cubes):
        vol = head.apply({"params": params, "batch_stats": stats}, cubes, valid, train=False)
        return jax.vmap(lambda v: soft_argmax(v.transpose(3, 0, 1, 2), grid))(vol)

    def train_step(params, stats, opt_state, cubes, key):
        def loss_fn(params):
            dropout, gumbel = jax.random.split(key)
            vol, new = head.apply({"params": params, "batch_stats": stats}, cubes, valid,
                                  train=True, rngs={"dropout": dropout, "gumbel": gumbel},
                                  mutable=["batch_stats"])
            joints = jax.vmap(lambda v: soft_argmax(v.transpose(3, 0, 1, 2), grid))(vol)
            return pose_l1_loss(joints, gt, vis, valid), new["batch_stats"]

        (loss, stats), grads = jax.value_and_grad(loss_fn, has_aux=True)(params)
        updates, opt_state = tx.update(grads, opt_state, params)
        return optax.apply_updates(params, updates), stats, opt_state, loss

    row = dict(name=name, params=count_params(params), proposals=proposals,
               cube=list(cube_shape), joints=num_joints, backend=jax.default_backend())
    for label, fn, args in [
        ("forward", predict, (params, stats, cubes)),
        ("train_step", train_step, (params, stats, opt_state, cubes, key)),
    ]:
        start = time.perf_counter()
        compiled = jax.jit(fn).lower(*args).compile()
        row[f"{label}_compile_s"] = time.perf_counter() - start
        row[f"{label}_s"] = _time(compiled, args, repeats)
        row[f"{label}_peak_mb"] = _peak_mb(compiled)
    return row


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--json", default=None, help="write the rows to this JSON file")
    parser.add_argument("--big", action="store_true", help="also released and paper presets")
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--proposals", type=int, default=1)
    parser.add_argument("--joints", type=int, default=17)
    parser.add_argument("--no-prn", action="store_true", help="skip the V2V PRN rows")
    args = parser.parse_args()
    names = ["cpu-tiny", "cpu-small"] + (["released", "paper"] if args.big else [])
    rows = []
    for name in names:
        cube = VTP_HEAD_PRESETS[name]["cube_shape"]
        heads = [(f"vtp@{name}", vtp_head_preset(name, args.joints))]
        if not args.no_prn:
            heads.append((f"prn@{name}", PoseRegressionNet(args.joints)))
        for label, head in heads:
            rows.append(bench(label, head, cube, args.joints, args.proposals,
                              max(args.repeats, 5)))
            r = rows[-1]
            print(f"{r['name']:<16} params {r['params'] / 1e6:6.3f} M | fwd "
                  f"{r['forward_s'] * 1e3:9.2f} ms (compile {r['forward_compile_s']:5.1f} s, "
                  f"peak {r['forward_peak_mb']:8.1f} MB) | train "
                  f"{r['train_step_s'] * 1e3:9.2f} ms (compile {r['train_step_compile_s']:5.1f} s, "
                  f"peak {r['train_step_peak_mb']:8.1f} MB)", flush=True)
    if args.json:
        with open(args.json, "w") as f:
            json.dump(rows, f, indent=2)


if __name__ == "__main__":
    main()
