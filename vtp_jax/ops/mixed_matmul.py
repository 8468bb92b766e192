"""Matrix product with bfloat16 operands and float32 accumulation, forward and backward.

Why: on CPUs with AMX/AVX512-BF16 (e.g. Sapphire Rapids), XLA runs a dot of bfloat16
operands with a float32 result about 4x faster than the float32 dot (a 4096^2 matmul:
~385 vs ~105 GFLOP/s on one core of this project's machine), but only when both operands
are in canonical layout (lhs contracting its last axis, rhs its first). Autodiff of such a
dot (a) computes the two backward products in float32 and (b) expresses them as dots of
transposed operands, which the fast path does not take (x^T g: 207 ms vs 47 ms on
[27000, 256] x [27000, 1024]). The custom VJP below rounds the cotangent to bfloat16 and
materialises the transposes (see ``materialised_transpose``), so all three products take the fast
path.

Numerics: the operands (and, in the backward, the cotangent) are rounded to bfloat16 (8
significant bits); products are summed in float32. This is the usual mixed-precision
recipe for transformer matmuls (no loss scaling needed: bfloat16 has float32's range).
``dtype=jnp.float32`` is the plain float32 product with autodiff.
"""

import math

import jax
import jax.numpy as jnp

def _factor(n: int) -> int:
    """The largest divisor of n in [2, sqrt(n)], or 1."""
    return max((d for d in range(2, math.isqrt(n) + 1) if n % d == 0), default=1)


def materialised_transpose(t: jax.Array) -> jax.Array:
    """``t.T`` for t [A, B], as an array XLA must materialise in row-major order.

    A plain transpose (even behind an optimisation barrier, which the CPU pipeline
    removes early) becomes a layout change folded into the dot, whose bfloat16 operands
    are then upcast to float32. Splitting B into (b1, b2), permuting [A, b1, b2] to
    [b1, b2, A] and merging back cannot be a layout change, so the copy is real.
    """
    rows, cols = t.shape
    b1 = _factor(cols)
    if b1 == 1:  # prime width: no split, the product may fall back to float32
        return jnp.transpose(t)
    split = t.reshape(rows, b1, cols // b1)
    return jnp.transpose(split, (1, 2, 0)).reshape(cols, rows)

def _dot(a, b):
    return jnp.dot(a, b, preferred_element_type=jnp.float32)

@jax.custom_vjp
def _bf16_matmul(x: jax.Array, w: jax.Array) -> jax.Array:
    return _dot(x.astype(jnp.bfloat16), w.astype(jnp.bfloat16))

def _bf16_forward(x, w):
    x16, w16 = x.astype(jnp.bfloat16), w.astype(jnp.bfloat16)
    # zero-size carriers of the primal dtypes (residuals must be arrays)
    return _dot(x16, w16), (x16, w16, jnp.zeros((0,), x.dtype), jnp.zeros((0,), w.dtype))

def _bf16_backward(residuals, g):
    x16, w16, x_like, w_like = residuals
    g16 = g.astype(jnp.bfloat16)
    dx = _dot(g16, materialised_transpose(w16))  # [N, M] @ [M, K]
    dw = _dot(materialised_transpose(x16), g16)  # [K, N] @ [N, M]
    return dx.astype(x_like.dtype), dw.astype(w_like.dtype)

_bf16_matmul.defvjp(_bf16_forward, _bf16_backward)

MATMUL_DTYPES = ("float32", "bfloat16")

def matmul(x: jax.Array, w: jax.Array, *, dtype: str = "float32") -> jax.Array:
    """``x [..., K] @ w [K, M]`` -> ``[..., M]``, computed in ``dtype``.

    Args:
      x: [..., K] inputs (any leading shape; flattened to rows for the product).
      w: [K, M] weights.
      dtype: "float32" (exact float32 product) or "bfloat16" (bfloat16 operands and
        cotangent, float32 accumulation; see the module docstring).

    Returns:
      [..., M]: float32 for "bfloat16"; the operands' result type for "float32".
    """
    if dtype not in MATMUL_DTYPES:
        raise ValueError(f"matmul (vtp_jax/ops/mixed_matmul.py): dtype must be one of "
                         f"{MATMUL_DTYPES}, got {dtype!r}")
    if w.ndim != 2 or x.ndim < 1 or x.shape[-1] != w.shape[0]:
        raise ValueError(f"matmul (vtp_jax/ops/mixed_matmul.py): expected x [..., K] and w "
                         f"[K, M]; got x {x.shape}, w {w.shape}")
    if dtype == "float32":
        return jnp.dot(x, w)
    rows = x.reshape(-1, x.shape[-1])
    return _bf16_matmul(rows, w).reshape(*x.shape[:-1], w.shape[1])

def dense_dot_general(dtype: str):
    """A ``dot_general`` for ``flax.linen.Dense``: Flax's own ``lax.dot_general`` for
    "float32", else one that runs the product through ``matmul(..., dtype=dtype)``
    (Dense contracts the input's last axis with the kernel's first, the only pattern
    supported)."""
    if dtype == "float32":
        return jax.lax.dot_general

    def dot_general(lhs, rhs, dimension_numbers, precision=None, preferred_element_type=None,
                    **unused):
        del precision, preferred_element_type, unused
        (lhs_contract, rhs_contract), (lhs_batch, rhs_batch) = dimension_numbers
        if (tuple(lhs_contract) != (lhs.ndim - 1,) or tuple(rhs_contract) != (0,)
                or lhs_batch or rhs_batch or rhs.ndim != 2):
            raise ValueError(f"dense_dot_general (vtp_jax/ops/mixed_matmul.py): only the "
                             f"Dense pattern x[..., K] . w[K, M] is supported, got "
                             f"{dimension_numbers} for {lhs.shape} and {rhs.shape}")
        return matmul(lhs, rhs, dtype=dtype)

    return dot_general
