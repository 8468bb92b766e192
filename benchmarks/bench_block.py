"""Where the transformer branch's backward goes: forward vs forward+backward of its parts.

Usage:
  taskset -c 0 .venv/bin/python benchmarks/bench_block.py [--tokens 4096] [--dim 64] \
      [--json benchmarks/out/block.json]

Times (median of ``--runs`` after warm-up, one jitted call each) the Sinkhorn attention
op, LayerNorm (Flax's with autodiff, and the model's ``vtp_jax.ops.layer_norm`` with its
hand-written backward), the feed-forward (LN + Dense + exact GELU + Dense, and without
the LN), the attention layer (Q/KV/out projections + op) and one whole
``SinkhornTransformerBlock`` at the ``cpu-small`` shape (L tokens, E channels, 2 heads,
bucket 64), forward and forward + backward (gradient of a sum of squares with respect
to inputs and parameters). A healthy backward costs about 2-3x its forward; the ratio
column shows which part does not. Run it once as is and once with
``XLA_FLAGS=--xla_cpu_experimental_ynn_fusion_type=`` to see the effect of XLA's YNN
reduction fusions.
"""

import argparse
import json
import os
import pathlib
import sys

import flax.linen as nn
import jax
import jax.numpy as jnp

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))
sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent.parent))
import _timing  # noqa: E402

from vtp_jax.models.attention import (LayerNorm, SinkhornSelfAttention, gelu,  # noqa: E402
                                      SinkhornTransformerBlock)
from vtp_jax.ops.attention import sinkhorn_attention  # noqa: E402


class _FeedForward(nn.Module):
    """The block's FF half: LN (the model's, or none), Dense(4E), exact GELU, Dense(E),
    residual."""

    dim: int
    norm: bool = True

    @nn.compact
    def __call__(self, x):
        h = LayerNorm(epsilon=1e-5)(x) if self.norm else x
        h = gelu(nn.Dense(4 * self.dim)(h))
        return x + nn.Dense(self.dim)(h)


def _cases(tokens: int, dim: int, heads: int, bucket: int):
    key = jax.random.key(0)
    x = jax.random.normal(key, (1, tokens, dim))  # [B, L, E]
    d = dim // heads
    q, k, v = (jax.random.normal(jax.random.fold_in(key, i), (tokens, heads, d))
               for i in range(3))  # [L, H, D]
    attn = lambda q, k, v: sinkhorn_attention(q, k, v, bucket_size=bucket, key=key)  # noqa
    yield "sinkhorn attention op", attn, (q, k, v)
    options = (("bucket_size", bucket),)
    block = SinkhornTransformerBlock(dim, heads, attention_options=options)
    layer = SinkhornSelfAttention(dim, heads, attention_options=options)
    stochastic = ("attention layer (projections + op)", "transformer block")
    for name, module in (("LayerNorm (flax.linen, autodiff)", nn.LayerNorm(epsilon=1e-5)),
                         ("LayerNorm (vtp_jax, custom VJP)", LayerNorm(epsilon=1e-5)),
                         ("Dense + GELU + Dense", _FeedForward(dim, norm=False)),
                         ("feed-forward (LN + FF)", _FeedForward(dim)),
                         (stochastic[0], layer), (stochastic[1], block)):
        rngs = {"params": key, "gumbel": key}
        if name in stochastic:
            params = module.init(rngs, x, deterministic=True)
            fn = lambda p, x, m=module: m.apply(p, x, deterministic=False,  # noqa: E731
                                                rngs={"gumbel": key})
        else:
            params = module.init(rngs, x)
            fn = module.apply
        yield name, fn, (params, x)


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--tokens", type=int, default=4096)
    parser.add_argument("--dim", type=int, default=64)
    parser.add_argument("--heads", type=int, default=2)
    parser.add_argument("--bucket", type=int, default=64)
    parser.add_argument("--runs", type=int, default=20)
    parser.add_argument("--json", type=pathlib.Path, default=None)
    args = parser.parse_args()
    rows = []
    for name, fn, inputs in _cases(args.tokens, args.dim, args.heads, args.bucket):
        fwd = jax.jit(fn)
        grad = jax.jit(jax.grad(lambda *a, f=fn: jnp.sum(f(*a) ** 2),
                                argnums=tuple(range(len(inputs)))))
        t_fwd = _timing.median(_timing.time_runs(
            lambda: jax.block_until_ready(fwd(*inputs)), runs=args.runs, warmup=2))
        t_bwd = _timing.median(_timing.time_runs(
            lambda: jax.block_until_ready(grad(*inputs)), runs=args.runs, warmup=2))
        rows.append(dict(part=name, forward_ms=1e3 * t_fwd, forward_backward_ms=1e3 * t_bwd,
                         ratio=t_bwd / t_fwd))
    print(f"L={args.tokens} E={args.dim} H={args.heads} bucket={args.bucket}; "
          f"XLA_FLAGS={os.environ.get('XLA_FLAGS', '')!r}; load {os.getloadavg()[0]:.2f}")
    print("| part | fwd ms | fwd+bwd ms | ratio |\n|---|---|---|---|")
    for r in rows:
        print(f"| {r['part']} | {r['forward_ms']:.2f} | {r['forward_backward_ms']:.2f} | "
              f"{r['ratio']:.1f} |")
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(dict(vars(args), json=str(args.json), rows=rows,
                                             xla_flags=os.environ.get("XLA_FLAGS", "")),
                                        indent=2))


if __name__ == "__main__":
    main()
