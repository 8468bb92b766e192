"""Toy model, data and a runnable training script for the training-machinery tests.

A tiny conv net with BatchNorm and dropout on random data, with parameter collections named
``cpn_*`` and ``prn_*`` so the CPN loss schedule can be exercised. Run as a script
(``python _toy_train.py --workdir W --num_steps N --out params.npz``) it trains through
``vtp_jax.training.loop.train`` and writes the final state as flat arrays; the tests kill,
signal and rerun it.
"""

import argparse
import sys
import time

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np


SEED = 7
IMAGE = 6  # px, toy input side


class ToyNet(nn.Module):
    """Conv -> BatchNorm -> ReLU -> Dropout -> mean pool -> two heads ("cpn" and "prn")."""

    @nn.compact
    def __call__(self, x, *, train: bool):
        # No conv bias: BatchNorm cancels it, and Adam would blow its ~0 gradient up to +-lr.
        h = nn.Conv(4, (3, 3), use_bias=False, name="cpn_conv")(x)  # [B, H, W, 4]
        h = nn.BatchNorm(use_running_average=not train, momentum=0.9, name="cpn_bn")(h)
        h = nn.Dropout(0.25, deterministic=not train)(nn.relu(h))
        h = jnp.mean(h, axis=(1, 2))  # [B, 4]
        root = nn.Dense(1, name="cpn_head")(h)[:, 0]  # [B]
        pose = nn.Dense(2, name="prn_head")(h)  # [B, 2]
        return root, pose


MODEL = ToyNet()


def init_fn(key):
    return MODEL.init({"params": key}, jnp.zeros((1, IMAGE, IMAGE, 1)), train=False)


def make_loss_fn(cpn_schedule: str = "summed", n: int = 4):
    from vtp_jax.training.optim import cpn_loss_weight

    def loss_fn(params, batch_stats, batch, key, step):
        (root, pose), updates = MODEL.apply(
            {"params": params, "batch_stats": batch_stats}, batch["x"], train=True,
            rngs={"dropout": key}, mutable=["batch_stats"],
        )
        cpn = jnp.mean((root - batch["root"]) ** 2)
        prn = jnp.mean((pose - batch["pose"]) ** 2)
        loss = prn + cpn_loss_weight(step, cpn_schedule, n) * cpn
        return loss, (updates["batch_stats"], {"cpn_loss": cpn, "prn_loss": prn})

    return loss_fn


def make_batch_fn(batch_size: int = 4, *, nan_from: int | None = None, sleep: float = 0.0):
    def batch_fn(step: int) -> dict:
        if sleep:
            time.sleep(sleep)
        rng = np.random.default_rng((SEED, step))
        x = rng.normal(size=(batch_size, IMAGE, IMAGE, 1)).astype(np.float32)
        if nan_from is not None and step >= nan_from:
            x[0, 0, 0, 0] = np.nan
        return {
            "x": x,
            "root": x.mean(axis=(1, 2, 3)),
            "pose": np.stack([x[:, 0, 0, 0], x[:, -1, -1, 0]], axis=-1),
        }

    return batch_fn


def flat_state(state) -> dict:
    """``{"path": np.ndarray}`` for params, batch_stats and opt_state (for comparisons)."""
    tree = {"params": state.params, "batch_stats": state.batch_stats,
            "opt_state": state.opt_state, "step": state.step}
    leaves = jax.tree_util.tree_flatten_with_path(jax.device_get(tree))[0]
    return {jax.tree_util.keystr(path): np.asarray(x) for path, x in leaves}


def run(workdir, *, num_steps, checkpoint_every=2, batch_size=4, sleep=0.0, devices=None,
        progress=False, **kwargs):
    from vtp_jax.training import loop, optim, parallel

    mesh = parallel.make_mesh(None if devices is None else jax.devices()[:devices])
    return loop.train(
        workdir=workdir, init_fn=init_fn, loss_fn=kwargs.pop("loss_fn", make_loss_fn()),
        batch_fn=kwargs.pop("batch_fn", make_batch_fn(batch_size, sleep=sleep)),
        tx=kwargs.pop("tx", optim.make_optimizer()), num_steps=num_steps,
        batch_size=batch_size, seed=SEED, checkpoint_every=checkpoint_every, keep=3,
        max_consecutive_skips=3, log_every=kwargs.pop("log_every", 1), mesh=mesh,
        progress=progress, **kwargs,
    )


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--workdir", required=True)
    parser.add_argument("--num_steps", type=int, required=True)
    parser.add_argument("--checkpoint_every", type=int, default=2)
    parser.add_argument("--batch_size", type=int, default=4)
    parser.add_argument("--sleep", type=float, default=0.0, help="seconds per batch")
    parser.add_argument("--devices", type=int, default=None)
    parser.add_argument("--out", default=None, help="npz of the final state")
    args = parser.parse_args(argv)
    state = run(args.workdir, num_steps=args.num_steps, checkpoint_every=args.checkpoint_every,
                batch_size=args.batch_size, sleep=args.sleep, devices=args.devices,
                progress=True)
    step = int(state.step)
    if args.out:
        np.savez(args.out, num_devices=len(jax.devices()), **flat_state(state))
    print(("DONE" if step == args.num_steps else "INTERRUPTED") + f" step={step}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
