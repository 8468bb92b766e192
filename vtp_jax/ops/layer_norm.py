"""LayerNorm over the last axis with a hand-written backward pass.

Same forward as ``torch.nn.LayerNorm`` / ``flax.linen.LayerNorm`` (biased variance, eps
inside the square root, elementwise scale and bias). Why a custom VJP: on XLA's CPU
backend the autodiff backward of a LayerNorm over [4096, 64] tokens takes 3.5-4 ms, 20x
its forward (``benchmarks/bench_block.py``), because the two per-row reductions of the
input gradient land in one multi-output reduction fusion that runs far below memory
speed. Here the row means of the backward are matrix-vector products (XLA emits them
as dots) and the scale/bias gradients are plain column sums, which brings the backward
to about 0.4 ms. The maths is the textbook one:

  xhat = (x - mean) * rstd,  y = xhat * scale + bias,
  dx = rstd * (g' - mean(g') - xhat * mean(g' * xhat)),  g' = g * scale,
  dscale = sum_rows(g * xhat),  dbias = sum_rows(g).

Second derivatives are not defined (``jax.custom_vjp``); nothing in training needs them.
"""

import functools

import jax
import jax.numpy as jnp


def _row_mean(t: jax.Array) -> jax.Array:
    """Mean over the last axis, kept, as a matrix-vector product (see module docstring)."""
    width = t.shape[-1]
    return t @ jnp.full((width, 1), 1.0 / width, t.dtype)


def _per_channel(param: jax.Array, ndim: int) -> jax.Array:
    """[C] -> [1, ..., 1, C] (explicit broadcasting; the tests run rank promotion 'raise')."""
    return param.reshape((1,) * (ndim - 1) + param.shape)


def _normalise(x: jax.Array, eps: float):
    centred = x - jnp.mean(x, axis=-1, keepdims=True)
    rstd = jax.lax.rsqrt(jnp.mean(centred * centred, axis=-1, keepdims=True) + eps)
    return centred * rstd, rstd


@functools.partial(jax.custom_vjp, nondiff_argnums=(3,))
def layer_norm(x: jax.Array, scale: jax.Array, bias: jax.Array, eps: float = 1e-5):
    """LayerNorm of ``x [..., C]`` over C with ``scale [C]`` and ``bias [C]``.

    Args:
      x: [..., C] features (float32; computed in its dtype).
      scale: [C] multiplicative parameter.
      bias: [C] additive parameter.
      eps: added to the variance (1e-5 is PyTorch's default).

    Returns:
      [..., C], the same dtype as ``x``.
    """
    _check(x, scale, bias)
    xhat, _ = _normalise(x, eps)
    return xhat * _per_channel(scale, x.ndim) + _per_channel(bias, x.ndim)


def _check(x, scale, bias):
    channels = x.shape[-1] if x.ndim else None
    if x.ndim < 1 or scale.shape != (channels,) or bias.shape != (channels,):
        raise ValueError(
            f"layer_norm (vtp_jax/ops/layer_norm.py): expected x [..., C] with scale and "
            f"bias [C]; got x {x.shape}, scale {scale.shape}, bias {bias.shape}")


def _forward(x, scale, bias, eps):
    _check(x, scale, bias)
    xhat, rstd = _normalise(x, eps)
    return xhat * _per_channel(scale, x.ndim) + _per_channel(bias, x.ndim), (xhat, rstd, scale)


def _backward(eps, residuals, g):
    del eps
    xhat, rstd, scale = residuals
    channels = xhat.shape[-1]
    g_rows = g.reshape(-1, channels)
    dbias = jnp.sum(g_rows, axis=0)
    dscale = jnp.sum(g_rows * xhat.reshape(-1, channels), axis=0)
    g_scaled = g * _per_channel(scale, g.ndim)
    dx = rstd * (g_scaled - _row_mean(g_scaled) - xhat * _row_mean(g_scaled * xhat))
    return dx, dscale.astype(scale.dtype), dbias.astype(scale.dtype)


layer_norm.defvjp(_forward, _backward)
