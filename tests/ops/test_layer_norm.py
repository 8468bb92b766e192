"""Tests for vtp_jax.ops.layer_norm: forward against numpy, backward against autodiff of the
plain formula and against numerical differences."""

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax.test_util import check_grads

from vtp_jax.ops.layer_norm import layer_norm


def _numpy_layer_norm(x, scale, bias, eps):
    x = x.astype(np.float64)
    mean = x.mean(-1, keepdims=True)
    var = ((x - mean) ** 2).mean(-1, keepdims=True)  # biased, as torch.nn.LayerNorm
    return (x - mean) / np.sqrt(var + eps) * scale + bias


def _autodiff_layer_norm(x, scale, bias, eps):
    mean = x.mean(-1, keepdims=True)
    var = ((x - mean) ** 2).mean(-1, keepdims=True)
    return (x - mean) * jax.lax.rsqrt(var + eps) * scale[None, None] + bias[None, None]


@pytest.fixture
def inputs(getkey):
    x = 3.0 * jax.random.normal(getkey(), (2, 37, 16)) + 1.5
    scale = jax.random.uniform(getkey(), (16,), minval=0.5, maxval=1.5)
    bias = jax.random.normal(getkey(), (16,))
    return x, scale, bias


def test_forward_matches_numpy_and_flax(inputs):
    x, scale, bias = inputs
    out = jax.jit(layer_norm)(x, scale, bias)
    np.testing.assert_allclose(out, _numpy_layer_norm(*map(np.asarray, inputs), 1e-5),
                               rtol=1e-5, atol=1e-5)
    flax_out = nn.LayerNorm(epsilon=1e-5).apply({"params": {"scale": scale, "bias": bias}}, x)
    np.testing.assert_allclose(out, flax_out, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(layer_norm(x, scale, bias, 0.5),
                               _numpy_layer_norm(*map(np.asarray, inputs), 0.5), atol=1e-5)


def test_backward_matches_autodiff_of_the_formula(inputs, getkey):
    x, scale, bias = inputs
    weights = jax.random.normal(getkey(), x.shape)

    def loss(fn):
        return lambda x, s, b: jnp.sum(fn(x, s, b, 1e-5) * weights)

    ours = jax.jit(jax.grad(loss(layer_norm), argnums=(0, 1, 2)))(x, scale, bias)
    ref = jax.grad(loss(_autodiff_layer_norm), argnums=(0, 1, 2))(x, scale, bias)
    for name, a, b in zip(("dx", "dscale", "dbias"), ours, ref):
        np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-5, err_msg=name)


def test_check_grads_reverse_mode():
    rng = np.random.default_rng(0)
    with jax.enable_x64(True):
        x = jnp.asarray(rng.normal(size=(5, 8)) * 2.0 + 1.0)
        scale = jnp.asarray(1.0 + 0.1 * rng.normal(size=8))
        bias = jnp.asarray(rng.normal(size=8))
        # Reverse mode only: the custom VJP defines no forward-mode rule.
        check_grads(jax.jit(lambda x, s, b: layer_norm(x, s, b, 1e-5)), (x, scale, bias),
                    order=1, modes=["rev"], atol=1e-6, rtol=1e-6)


def test_vmap_equals_loop(inputs):
    x, scale, bias = inputs
    batched = jax.vmap(layer_norm, in_axes=(0, None, None))(x, scale, bias)
    for i in range(x.shape[0]):
        np.testing.assert_allclose(batched[i], layer_norm(x[i], scale, bias), atol=1e-6)
    grads = jax.vmap(jax.grad(lambda x: jnp.sum(layer_norm(x, scale, bias) ** 3)))(x)
    for i in range(x.shape[0]):
        np.testing.assert_allclose(
            grads[i], jax.grad(lambda x: jnp.sum(layer_norm(x, scale, bias) ** 3))(x[i]),
            rtol=1e-5, atol=1e-5)


def test_constant_rows_stay_finite():
    # A constant row has zero variance: eps keeps rstd finite and the output at bias.
    x = jnp.full((3, 8), 2.0)
    scale, bias = jnp.ones(8), jnp.arange(8.0)
    out = layer_norm(x, scale, bias)
    np.testing.assert_allclose(out, jnp.broadcast_to(bias[None], (3, 8)), atol=1e-6)
    grads = jax.grad(lambda x: jnp.sum(layer_norm(x, scale, bias) * jnp.arange(8.0)[None]))(x)
    assert np.all(np.isfinite(grads))


def test_shape_mismatch_is_a_clear_error():
    with pytest.raises(ValueError, match="scale and bias \\[C\\].*scale \\(7,\\)"):
        layer_norm(jnp.ones((4, 8)), jnp.ones(7), jnp.zeros(8))
