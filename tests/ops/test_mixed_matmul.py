"""Tests for vtp_jax.ops.mixed_matmul against numpy with ml_dtypes' bfloat16 rounding."""

import jax
import jax.numpy as jnp
import ml_dtypes
import numpy as np
import pytest
from jax.test_util import check_grads

from vtp_jax.ops import mixed_matmul as mm


def _bf16(a) -> np.ndarray:
    """Round to bfloat16 (round-to-nearest-even, as XLA's convert) and back to float64."""
    return np.asarray(a, np.float32).astype(ml_dtypes.bfloat16).astype(np.float64)


@pytest.fixture
def operands(getkey):
    x = jax.random.normal(getkey(), (3, 40, 24))
    w = jax.random.normal(getkey(), (24, 18)) * 0.2
    return x, w


def test_forward_is_a_bfloat16_product_summed_in_float32(operands):
    x, w = operands
    out = jax.jit(lambda x, w: mm.matmul(x, w, dtype="bfloat16"))(x, w)
    assert out.dtype == jnp.float32 and out.shape == (3, 40, 18)
    expected = _bf16(x) @ _bf16(w)
    np.testing.assert_allclose(out, expected, rtol=1e-5, atol=1e-5)
    # and it is not the float32 product: the rounding is really there
    assert np.abs(np.asarray(out) - np.asarray(x, np.float64) @ np.asarray(w)).max() > 1e-3


def test_backward_rounds_the_cotangent_and_uses_the_rounded_operands(operands, getkey):
    x, w = operands
    g = jax.random.normal(getkey(), (3, 40, 18))
    _, vjp = jax.vjp(lambda x, w: mm.matmul(x, w, dtype="bfloat16"), x, w)
    dx, dw = jax.jit(vjp)(g)
    np.testing.assert_allclose(dx, _bf16(g) @ _bf16(w).T, rtol=1e-5, atol=1e-5)
    expected_dw = _bf16(x).reshape(-1, 24).T @ _bf16(g).reshape(-1, 18)
    np.testing.assert_allclose(dw, expected_dw, rtol=1e-5, atol=1e-4)
    assert dx.dtype == x.dtype and dw.dtype == w.dtype


def test_bfloat16_gradients_stay_close_to_float32(operands):
    x, w = operands
    loss = lambda dtype: lambda x, w: jnp.sum(jnp.tanh(mm.matmul(x, w, dtype=dtype)))  # noqa
    g16 = jax.grad(loss("bfloat16"), argnums=(0, 1))(x, w)
    g32 = jax.grad(loss("float32"), argnums=(0, 1))(x, w)
    for a, b in zip(g16, g32):
        assert float(jnp.abs(a - b).max()) <= 0.02 * float(jnp.abs(b).max())


def test_float32_mode_is_the_exact_product_with_autodiff(operands):
    x, w = operands
    np.testing.assert_allclose(mm.matmul(x, w), np.asarray(x, np.float64) @ np.asarray(w),
                               rtol=1e-5, atol=1e-5)
    with jax.enable_x64(True):
        rng = np.random.default_rng(0)
        x64, w64 = jnp.asarray(rng.normal(size=(5, 6))), jnp.asarray(rng.normal(size=(6, 4)))
        check_grads(jax.jit(lambda x, w: mm.matmul(x, w)), (x64, w64), order=2, atol=1e-6,
                    rtol=1e-6)


def test_vmap_equals_loop(operands):
    x, w = operands
    batched = jax.vmap(lambda x: mm.matmul(x, w, dtype="bfloat16"))(x)
    for i in range(x.shape[0]):
        np.testing.assert_allclose(batched[i], mm.matmul(x[i], w, dtype="bfloat16"), atol=1e-6)
    grads = jax.vmap(jax.grad(lambda x: jnp.sum(mm.matmul(x, w, dtype="bfloat16") ** 2)))(x)
    for i in range(x.shape[0]):
        np.testing.assert_allclose(
            grads[i], jax.grad(lambda x: jnp.sum(mm.matmul(x, w, dtype="bfloat16") ** 2))(x[i]),
            rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("shape", [(40, 24), (7, 17), (1, 64), (27, 1)])
def test_materialised_transpose_is_the_transpose(shape, getkey):
    t = jax.random.normal(getkey(), shape)
    np.testing.assert_array_equal(jax.jit(mm.materialised_transpose)(t), np.asarray(t).T)


def test_bad_arguments_are_clear_errors(operands):
    x, w = operands
    with pytest.raises(ValueError, match="dtype must be one of"):
        mm.matmul(x, w, dtype="float16")
    with pytest.raises(ValueError, match=r"x \[..., K\] and w \[K, M\].*\(3, 40, 24\).*\(18, 24\)"):
        mm.matmul(x, w.T)
    dot = mm.dense_dot_general("bfloat16")
    with pytest.raises(ValueError, match="only the Dense pattern"):
        dot(x, w, (((1,), (0,)), ((), ())))
