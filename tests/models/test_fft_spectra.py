"""Cached kernel spectra of the FFT convolutions (vtp_jax.models.fft_spectra): the same
parameters and values as flax.linen.Conv, the same outputs and gradients with the
spectra as without, under jit and vmap; init and training never store them."""

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from vtp_jax.models import fft_spectra
from vtp_jax.models.layers import conv3d, torch_bias_init, torch_kernel_init
from vtp_jax.models.v2v import V2VNet
from vtp_jax.ops import conv3d as conv3d_ops
from vtp_jax.ops import fft_conv


pytestmark = pytest.mark.usefixtures("fast_compiles")

TINY = (4, 8, 8, 8)
SHAPE = (1, 12, 12, 8, 3)  # [B, X, Y, Z, C]: divisible by 4 for V2V's two poolings


def _close(a, b, rtol=1e-4):
    scale = max(float(jnp.max(jnp.abs(b))), 1e-30)
    np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=rtol, atol=5e-6 * scale)


def test_conv3d_keeps_flax_conv_parameters_and_values(getkey):
    """layers.conv3d is still an nn.Conv: same parameter tree and initial values as a
    plain nn.Conv with the same inits, and the same outputs (lax's convolution)."""
    x = jax.random.normal(getkey(), SHAPE)
    for k in (1, 3, 7):
        ours = conv3d(5, k, 3, init="torch")
        plain = nn.Conv(5, (k,) * 3, padding="SAME", kernel_init=torch_kernel_init(),
                        bias_init=torch_bias_init(3 * k ** 3))
        key = getkey()
        v_ours, v_plain = ours.init(key, x), plain.init(key, x)
        assert jax.tree.structure(v_ours) == jax.tree.structure(v_plain)
        for a, b in zip(jax.tree.leaves(v_ours), jax.tree.leaves(v_plain)):
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
        _close(jax.jit(ours.apply)(v_ours, x), plain.apply(v_plain, x))


def _v2v(getkey, front_kernel=7):
    net = V2VNet(2, widths=TINY, front_kernel=front_kernel)
    x = jax.random.uniform(getkey(), SHAPE)
    variables = jax.jit(lambda k: net.init(k, x, train=False))(getkey())
    # Non-trivial weights: V2V's N(0, 0.001) init would make every output tiny.
    variables = jax.tree.map(lambda a: a + 0.1 * jax.random.normal(getkey(), a.shape),
                             variables)
    variables["batch_stats"] = jax.tree.map(jnp.abs, variables["batch_stats"])
    return net, x, variables


def test_spectra_are_those_of_the_fft_convs_only_and_init_stores_none(getkey):
    net, x, variables = _v2v(getkey)
    assert set(variables) == {"params", "batch_stats"}  # init: no spectra in checkpoints
    with_spectra = fft_spectra.with_fft_spectra(net, variables, x, train=False)
    spectra = with_spectra[fft_spectra.FFT_SPECTRA]
    kernel = variables["params"]["Conv3DBlock_0"]["Conv_0"]["kernel"]  # the k7 front conv
    pads = conv3d_ops.fft_pads(x, kernel, (1, 1, 1), "SAME",
                               dimension_numbers=("NDHWC", "DHWIO", "NDHWC"))
    assert pads == ((3, 3),) * 3
    leaves = jax.tree_util.tree_leaves_with_path(spectra)
    assert len(leaves) == 1
    path, spectrum = leaves[0]
    assert jax.tree_util.keystr(path) == (
        "['Conv3DBlock_0']['Conv_0']['SpectrumCachingConv_0']['spectrum']")
    np.testing.assert_allclose(np.asarray(spectrum), np.asarray(
        fft_conv.kernel_spectrum(x.shape, kernel, pads)), rtol=1e-6, atol=1e-6)
    # Without FFT convolutions, nothing to cache: the variables come back as they were.
    net3, x3, v3 = _v2v(getkey, front_kernel=3)
    assert set(fft_spectra.with_fft_spectra(net3, v3, x3, train=False)) == set(v3)


def test_outputs_and_grads_with_spectra_equal_those_without(getkey):
    net, x, variables = _v2v(getkey)
    with_spectra = fft_spectra.with_fft_spectra(net, variables, x, train=False)
    apply = jax.jit(lambda v, a: net.apply(v, a, train=False))
    plain, cached = apply(variables, x), apply(with_spectra, x)
    _close(cached, plain)
    # Several inputs under vmap share one set of spectra.
    xs = jax.random.uniform(getkey(), (3, *SHAPE))
    batched = jax.jit(jax.vmap(lambda a: net.apply(with_spectra, a, train=False)))(xs)
    for i in range(3):
        _close(batched[i], apply(variables, xs[i]))

    def loss(params, v, a):
        out, _ = net.apply({**v, "params": params}, a, train=True, mutable=["batch_stats"])
        return jnp.sum(out ** 2)

    grad = jax.jit(jax.grad(loss))
    want = grad(variables["params"], variables, x)
    got = grad(variables["params"], with_spectra, x)
    for a, b in zip(jax.tree.leaves(got), jax.tree.leaves(want)):
        _close(a, b, rtol=1e-3)
    # A training step never writes spectra (only batch_stats is mutable).
    _, mutated = net.apply(variables, x, train=True, mutable=["batch_stats"])
    assert set(mutated) == {"batch_stats"}


def test_stale_spectra_of_another_grid_are_refused(getkey):
    net, x, variables = _v2v(getkey)
    bigger = jnp.zeros((1, 16, 12, 8, 3))
    stale = fft_spectra.with_fft_spectra(net, variables, bigger, train=False)
    with pytest.raises(ValueError, match="spectrum must be .* other shapes"):
        net.apply(stale, x, train=False)


def test_no_spectrum_where_the_bfloat16_products_take_the_conv(getkey):
    """With matmul_dtype="bfloat16", wide convs run as conv3d_matmuls, not by FFT: no
    spectrum is cached for them, so the cached and the uncached model run the same path."""
    x = jax.random.normal(getkey(), (1, 4, 4, 4, conv3d_ops.MATMUL_MIN_CHANNELS))
    for dtype, cached in (("float32", True), ("bfloat16", False)):
        conv = conv3d(conv3d_ops.MATMUL_MIN_CHANNELS, 5, x.shape[-1], init="torch",
                      matmul_dtype=dtype)
        variables = conv.init(getkey(), x)
        with_spectra = fft_spectra.with_fft_spectra(conv, variables, x)
        assert (fft_spectra.FFT_SPECTRA in with_spectra) == cached, dtype
        _close(jax.jit(conv.apply)(with_spectra, x), jax.jit(conv.apply)(variables, x))
