"""Thin Flax modules around ``vtp_jax.ops.attention``: the Sinkhorn self-attention layer, the
pre-LayerNorm transformer block of ``sinkhorn-transformer`` 0.11.4 and a stack of blocks.

Inputs are one sequence ``x [L, dim]`` or a batch ``x [B, L, dim]``: the projections broadcast
over B and the attention op is ``jax.vmap``-ed inside, with an independent Gumbel key per
example (split from the module's ``"gumbel"`` RNG stream). Initialisation mimics PyTorch's
``nn.Linear`` default (uniform +-1/sqrt(fan_in) for kernels and biases), as VTP used it.
"""

from collections.abc import Callable, Mapping

import flax.linen as nn
import jax
import jax.numpy as jnp

from vtp_jax.ops import attention as attention_ops
from vtp_jax.ops.layer_norm import layer_norm
from vtp_jax.ops.mixed_matmul import MATMUL_DTYPES, dense_dot_general


# PyTorch nn.Linear default: kaiming_uniform(a=sqrt(5)) == U(-1/sqrt(fan_in), 1/sqrt(fan_in)).
torch_kernel_init = nn.initializers.variance_scaling(1.0 / 3.0, "fan_in", "uniform")


def torch_bias_init(fan_in: int):
    """U(-1/sqrt(fan_in), 1/sqrt(fan_in)), PyTorch's nn.Linear bias default."""
    bound = fan_in**-0.5

    def init(key, shape, dtype=jnp.float32):
        return jax.random.uniform(key, shape, dtype, -bound, bound)

    return init


def _dense(features: int, fan_in: int, *, use_bias: bool, name: str,
           matmul_dtype: str = "float32") -> nn.Dense:
    return nn.Dense(
        features, use_bias=use_bias, kernel_init=torch_kernel_init,
        bias_init=torch_bias_init(fan_in), name=name,
        dot_general=dense_dot_general(matmul_dtype),
    )


def _options(attention_options) -> dict:
    """A frozen dict / mapping / tuple of (name, value) pairs -> a plain dict."""
    if isinstance(attention_options, Mapping):
        return dict(attention_options)
    return dict(tuple(attention_options))


class LayerNorm(nn.Module):
    """``flax.linen.LayerNorm`` (same parameters ``scale``/``bias``, same checkpoints) on
    ``vtp_jax.ops.layer_norm``, whose hand-written backward is ~10x faster on CPU."""

    epsilon: float = 1e-5

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        """x [..., C] -> [..., C]."""
        channels = x.shape[-1]
        scale = self.param("scale", nn.initializers.ones, (channels,), jnp.float32)
        bias = self.param("bias", nn.initializers.zeros, (channels,), jnp.float32)
        return layer_norm(x, scale.astype(x.dtype), bias.astype(x.dtype), self.epsilon)


def gelu(x: jax.Array) -> jax.Array:
    """Exact GELU as ``torch.nn.GELU()`` computes it, x/2 (1 + erf(x / sqrt 2)).

    Same function as ``nn.gelu(approximate=False)``, which goes through erfc and costs
    4x more on CPU (2.0 vs 0.5 ms forward on [4096, 256])."""
    return 0.5 * x * (1.0 + jax.lax.erf(x * (2.0**-0.5)))


def per_example(fn: Callable, q, k, v, keys):
    """``jax.vmap(fn)(q, k, v, keys)`` over the leading axis; for a batch of one, the same
    call without vmap, whose size-1 batch dimension turns every einsum of the op into a
    batched dot (about 5 ms of a 17 ms forward + backward at L 4096, E 64 on CPU)."""
    if q.shape[0] == 1:
        return fn(q[0], k[0], v[0], None if keys is None else keys[0])[None]
    return jax.vmap(fn)(q, k, v, keys)


class SinkhornSelfAttention(nn.Module):
    """Multi-head self-attention with a pluggable attention op (default: Sinkhorn buckets).

    Q = x W_q (no bias), [K, V] = x W_kv (no bias), out = O W_o + b_o (PROTOCOLS 3.2).

    Attributes:
      dim: model width (input and output channels).
      heads: number of heads H.
      dim_head: head width D (default dim // heads).
      attention: a name of ``ATTENTION_FNS`` or a callable
        ``fn(q, k, v, *, key=None, deterministic=False)``.
      attention_options: options bound to the named op (a FrozenDict or a tuple of
        (name, value) pairs, e.g. ``(("bucket_size", 120),)``). With
        ``sort_net="simple"`` the module owns the learned ``sort_weight`` [H, 2D, L/T]
        (N(0, 1) init as the library), so L is fixed at init.
      matmul_dtype: "float32" | "bfloat16": the Q/KV/out projections' products
        (``vtp_jax.ops.mixed_matmul``); the attention op itself stays float32.
    """

    dim: int
    heads: int
    dim_head: int | None = None
    attention: str | Callable = "sinkhorn"
    attention_options: Mapping | tuple = ()
    matmul_dtype: str = "float32"

    @nn.compact
    def __call__(self, x: jax.Array, *, deterministic: bool) -> jax.Array:
        """x [L, dim] or [B, L, dim] -> same shape. Gumbel noise only if not deterministic."""
        if x.ndim not in (2, 3) or x.shape[-1] != self.dim:
            raise ValueError(
                f"SinkhornSelfAttention: x must be [L, {self.dim}] or [B, L, {self.dim}], "
                f"got {x.shape}"
            )
        if self.matmul_dtype not in MATMUL_DTYPES:
            raise ValueError(f"SinkhornSelfAttention: matmul_dtype must be one of "
                             f"{MATMUL_DTYPES}, got {self.matmul_dtype!r}")
        dim_head = self.dim_head or self.dim // self.heads
        inner = self.heads * dim_head
        # Projections on [B*L, dim] rows: XLA's CPU backward of a Dense over [B, L, dim]
        # (two contracting dims for the kernel gradient) is slower than over a matrix.
        rows = x.reshape(-1, self.dim)
        q = _dense(inner, self.dim, use_bias=False, name="to_q",
                   matmul_dtype=self.matmul_dtype)(rows)
        kv = _dense(2 * inner, self.dim, use_bias=False, name="to_kv",
                    matmul_dtype=self.matmul_dtype)(rows)
        k, v = jnp.split(kv, 2, axis=-1)  # torch chunk(2): first half keys
        split_heads = lambda t: t.reshape(*x.shape[:-1], self.heads, dim_head)  # noqa: E731
        q, k, v = map(split_heads, (q, k, v))  # [..., L, H, D]

        options = _options(self.attention_options)
        if self.attention == "sinkhorn" and options.get("sort_net") == "simple":
            buckets = x.shape[-2] // options["bucket_size"]
            options["sort_weight"] = self.param(
                "sort_weight", nn.initializers.normal(1.0), (self.heads, 2 * dim_head, buckets)
            )
        fn = attention_ops.get_attention_fn(self.attention, **options)
        key = None
        if not deterministic and self._wants_key(options):
            if not self.has_rng("gumbel"):
                raise ValueError(
                    "SinkhornSelfAttention: Gumbel noise needs rngs={'gumbel': key} in "
                    "init/apply, or deterministic=True"
                )
            key = self.make_rng("gumbel")

        def one(q, k, v, key):
            return fn(q, k, v, key=key, deterministic=deterministic)

        if x.ndim == 3:
            keys = None if key is None else jax.random.split(key, x.shape[0])
            out = per_example(one, q, k, v, keys)  # [B, L, H, D]
        else:
            out = one(q, k, v, key)  # [L, H, D]
        out = _dense(self.dim, inner, use_bias=True, name="to_out",
                     matmul_dtype=self.matmul_dtype)(out.reshape(-1, inner))
        return out.reshape(x.shape)

    def _wants_key(self, options: dict) -> bool:
        if callable(self.attention):
            return self.has_rng("gumbel")  # hand user ops a key when one is available
        return (
            self.attention == "sinkhorn"
            and options.get("noise", True)
            and not options.get("non_permutative", False)
        )


class SinkhornTransformerBlock(nn.Module):
    """Pre-norm block: X += Attn(LN X); X += FF(LN X), FF = W2 GELU(W1 x) (PROTOCOLS 3.1).

    LayerNorm eps 1e-5 (PyTorch default), exact erf GELU, hidden ``ff_mult * dim``, no
    dropout (all zero in VTP), no final norm. For dim 256 this is 0.789 M parameters.
    """

    dim: int
    heads: int
    dim_head: int | None = None
    ff_mult: int = 4
    attention: str | Callable = "sinkhorn"
    attention_options: Mapping | tuple = ()
    matmul_dtype: str = "float32"

    @nn.compact
    def __call__(self, x: jax.Array, *, deterministic: bool) -> jax.Array:
        """x [L, dim] or [B, L, dim] -> same shape."""
        h = LayerNorm(epsilon=1e-5, name="attn_norm")(x)
        x = x + SinkhornSelfAttention(
            self.dim, self.heads, self.dim_head, self.attention, self.attention_options,
            self.matmul_dtype, name="attn",
        )(h, deterministic=deterministic)
        # Token-wise layers on [B*L, dim] rows (see SinkhornSelfAttention).
        rows = x.reshape(-1, self.dim)
        h = LayerNorm(epsilon=1e-5, name="ff_norm")(rows)
        hidden = self.ff_mult * self.dim
        h = _dense(hidden, self.dim, use_bias=True, name="ff_in",
                   matmul_dtype=self.matmul_dtype)(h)
        h = gelu(h)
        out = _dense(self.dim, hidden, use_bias=True, name="ff_out",
                     matmul_dtype=self.matmul_dtype)(h)
        return (rows + out).reshape(x.shape)


class _RematBlock(SinkhornTransformerBlock):
    """The same block with a positional ``deterministic`` so nn.remat can mark it static."""

    def __call__(self, x, deterministic):  # noqa: D102
        return super().__call__(x, deterministic=deterministic)


class SinkhornTransformer(nn.Module):
    """``depth`` stacked ``SinkhornTransformerBlock``s (the library's SinkhornTransformer).

    Attributes:
      depth: number of blocks (VTP: 1).
      remat: rematerialise each block in the backward pass (nn.remat), trading compute
        for activation memory (see PROTOCOLS 3.10).
      matmul_dtype: "float32" (default) or "bfloat16" for the blocks' Dense products.
      Others: as ``SinkhornTransformerBlock``.
    """

    depth: int
    dim: int
    heads: int
    dim_head: int | None = None
    ff_mult: int = 4
    attention: str | Callable = "sinkhorn"
    attention_options: Mapping | tuple = ()
    remat: bool = False
    matmul_dtype: str = "float32"

    @nn.compact
    def __call__(self, x: jax.Array, *, deterministic: bool) -> jax.Array:
        """x [L, dim] or [B, L, dim] -> same shape."""
        args = (self.dim, self.heads, self.dim_head, self.ff_mult, self.attention,
                self.attention_options, self.matmul_dtype)
        for i in range(self.depth):
            if self.remat:
                block = nn.remat(_RematBlock, static_argnums=(2,))(*args, name=f"block_{i}")
                x = block(x, deterministic)
            else:
                x = SinkhornTransformerBlock(*args, name=f"block_{i}")(
                    x, deterministic=deterministic
                )
        return x
