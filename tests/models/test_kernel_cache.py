"""Cached transformed kernels of the FFT and Winograd convolutions
(vtp_jax.models.kernel_cache): the same parameters and values as flax.linen.Conv, the
same outputs and gradients with the cache as without, under jit and vmap, also in the
VTP head's proposal scan; init and training never store it."""

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from vtp_jax.models import kernel_cache
from vtp_jax.models.layers import conv3d, torch_bias_init, torch_kernel_init
from vtp_jax.models.v2v import V2VNet
from vtp_jax.models.vtp_head import vtp_head_preset
from vtp_jax.ops import conv3d as conv3d_ops
from vtp_jax.ops import fft_conv, winograd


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


def _noisy(getkey, variables):
    """Non-trivial weights: V2V's N(0, 0.001) init would make every output tiny."""
    variables = jax.tree.map(lambda a: a + 0.1 * jax.random.normal(getkey(), a.shape),
                             variables)
    variables["batch_stats"] = jax.tree.map(jnp.abs, variables["batch_stats"])
    return variables


def _v2v(getkey, front_kernel=7):
    net = V2VNet(2, widths=TINY, front_kernel=front_kernel)
    x = jax.random.uniform(getkey(), SHAPE)
    variables = jax.jit(lambda k: net.init(k, x, train=False))(getkey())
    return net, x, _noisy(getkey, variables)


def test_spectra_are_those_of_the_fft_convs_only_and_init_stores_none(getkey):
    net, x, variables = _v2v(getkey)
    assert set(variables) == {"params", "batch_stats"}  # init: no cache in checkpoints
    with_cache = kernel_cache.with_kernel_cache(net, variables, x, train=False)
    spectra = with_cache[kernel_cache.KERNEL_CACHE]
    kernel = variables["params"]["Conv3DBlock_0"]["Conv_0"]["kernel"]  # the k7 front conv
    pads = conv3d_ops.fft_pads(x, kernel, (1, 1, 1), "SAME",
                               dimension_numbers=("NDHWC", "DHWIO", "NDHWC"))
    assert pads == ((3, 3),) * 3
    leaves = jax.tree_util.tree_leaves_with_path(spectra)
    assert len(leaves) == 1
    path, spectrum = leaves[0]
    assert jax.tree_util.keystr(path) == (
        "['Conv3DBlock_0']['Conv_0']['KernelCachingConv_0']['spectrum']")  # TINY: no Winograd
    np.testing.assert_allclose(np.asarray(spectrum), np.asarray(
        fft_conv.kernel_spectrum(x.shape, kernel, pads)), rtol=1e-6, atol=1e-6)
    # Without FFT convolutions, nothing to cache: the variables come back as they were.
    net3, x3, v3 = _v2v(getkey, front_kernel=3)
    assert set(kernel_cache.with_kernel_cache(net3, v3, x3, train=False)) == set(v3)


def test_outputs_and_grads_with_the_cache_equal_those_without(getkey):
    net, x, variables = _v2v(getkey)
    with_cache = kernel_cache.with_kernel_cache(net, variables, x, train=False)
    apply = jax.jit(lambda v, a: net.apply(v, a, train=False))
    _close(apply(with_cache, x), apply(variables, x))
    # Several inputs under vmap share one set of spectra.
    xs = jax.random.uniform(getkey(), (3, *SHAPE))
    batched = jax.jit(jax.vmap(lambda a: net.apply(with_cache, a, train=False)))(xs)
    for i in range(3):
        _close(batched[i], apply(variables, xs[i]))

    def loss(params, v, a):
        out, _ = net.apply({**v, "params": params}, a, train=True, mutable=["batch_stats"])
        return jnp.sum(out ** 2)

    grad = jax.jit(jax.grad(loss))
    want = grad(variables["params"], variables, x)
    got = grad(variables["params"], with_cache, x)
    for a, b in zip(jax.tree.leaves(got), jax.tree.leaves(want)):
        _close(a, b, rtol=1e-3)
    # A training step never writes the cache (only batch_stats is mutable).
    _, mutated = net.apply(variables, x, train=True, mutable=["batch_stats"])
    assert set(mutated) == {"batch_stats"}


def test_stale_spectra_of_another_grid_are_refused(getkey):
    net, x, variables = _v2v(getkey)
    bigger = jnp.zeros((1, 16, 12, 8, 3))
    stale = kernel_cache.with_kernel_cache(net, variables, bigger, train=False)
    with pytest.raises(ValueError, match="spectrum must be .* other shapes"):
        net.apply(stale, x, train=False)


def test_no_spectrum_where_the_bfloat16_products_take_the_conv(getkey):
    """With matmul_dtype="bfloat16", wide convs run as conv3d_matmuls, not by FFT or
    Winograd: nothing is cached for them, so the cached and the uncached model run the
    same path."""
    x = jax.random.normal(getkey(), (1, 4, 4, 4, conv3d_ops.MATMUL_MIN_CHANNELS))
    for dtype, expected in (("float32", True), ("bfloat16", False)):
        conv = conv3d(conv3d_ops.MATMUL_MIN_CHANNELS, 5, x.shape[-1], init="torch",
                      matmul_dtype=dtype)
        variables = conv.init(getkey(), x)
        with_cache = kernel_cache.with_kernel_cache(conv, variables, x)
        assert (kernel_cache.KERNEL_CACHE in with_cache) == expected, dtype
        _close(jax.jit(conv.apply)(with_cache, x), jax.jit(conv.apply)(variables, x))


def _cached_names(tree) -> dict[str, str]:
    """{module path: cached name} of a kernel cache."""
    return {jax.tree_util.keystr(path[:-2]): path[-1].key
            for path, _ in jax.tree_util.tree_leaves_with_path(tree)}


def test_winograd_kernels_are_cached_where_the_convs_run_in_the_winograd_domain(getkey):
    """At a level with >= 16 channels on >= 2000 voxels the 3x3x3 convs run as Winograd:
    their transformed kernels are cached (beside the front conv's spectrum), equal to
    winograd.kernel_transform, and outputs and gradients are those without the cache."""
    net = V2VNet(2, widths=(16, 16, 16, 16))
    x = jax.random.uniform(getkey(), (1, 16, 16, 8, 3))  # 2048 voxels at level 0 only
    variables = _noisy(getkey, jax.jit(lambda k: net.init(k, x, train=False))(getkey()))
    with_cache = kernel_cache.with_kernel_cache(net, variables, x, train=False)
    names = _cached_names(with_cache[kernel_cache.KERNEL_CACHE])
    # Level 0 (16x16x8) only: level 1 (8x8x4, where Res3DBlock_7 runs) is under 2000.
    assert names == {"['Conv3DBlock_0']['Conv_0']": "spectrum",
                     "['Res3DBlock_0']['Conv_0']": "winograd_kernel",
                     "['Res3DBlock_0']['Conv_1']": "winograd_kernel",
                     "['Res3DBlock_1']['Conv_0']": "winograd_kernel",
                     "['Res3DBlock_1']['Conv_1']": "winograd_kernel"}
    kernel = variables["params"]["Res3DBlock_0"]["Conv_0"]["kernel"]
    u = with_cache[kernel_cache.KERNEL_CACHE]["Res3DBlock_0"]["Conv_0"]["KernelCachingConv_0"]
    tiles = conv3d_ops.winograd_tiles(x[..., :1].repeat(16, -1), kernel, (1, 1, 1), "SAME",
                                      dimension_numbers=("NDHWC", "DHWIO", "NDHWC"))
    np.testing.assert_allclose(np.asarray(u["winograd_kernel"]),
                               np.asarray(winograd.kernel_transform(kernel, tiles)),
                               rtol=1e-6, atol=1e-6)
    apply = jax.jit(lambda v, a: net.apply(v, a, train=False))
    _close(apply(with_cache, x), apply(variables, x))

    def loss(params, v, a):
        return jnp.sum(net.apply({**v, "params": params}, a, train=False) ** 2)

    grad = jax.jit(jax.grad(loss))
    for a, b in zip(jax.tree.leaves(grad(variables["params"], with_cache, x)),
                    jax.tree.leaves(grad(variables["params"], variables, x))):
        _close(a, b, rtol=1e-3)


def test_a_winograd_kernel_holds_for_every_extent_with_its_tiles(getkey):
    """The transformed kernel depends on the tiles only: one cached at 16x16x12 serves
    16x16x8 (F(4) on every axis both), one cached at 16x16x10 (F(2) on z) is refused."""
    conv = conv3d(16, 3, 16, init="torch")
    x = jax.random.normal(getkey(), (1, 16, 16, 8, 16))
    variables = conv.init(getkey(), x)
    other = kernel_cache.with_kernel_cache(conv, variables, jnp.zeros((1, 16, 16, 12, 16)))
    assert _cached_names(other[kernel_cache.KERNEL_CACHE]) == {"": "winograd_kernel"}
    _close(jax.jit(conv.apply)(other, x), jax.jit(conv.apply)(variables, x))
    stale = kernel_cache.with_kernel_cache(conv, variables, jnp.zeros((1, 16, 16, 10, 16)))
    with pytest.raises(ValueError, match=r"u must be \(6, 6, 6, 16, 16\).*another kernel "
                                         "or input extent"):
        conv.apply(stale, x)


def test_the_heads_proposal_scan_reads_the_cached_kernels(getkey):
    """The eval head scans its proposals one at a time (and skips invalid ones): with the
    cache made once for the batch, every step reads the same transformed kernels and
    the volumes are those without it."""
    head = vtp_head_preset("cpu-small", 17, depth=1, embed_dim=32)
    cubes = jax.random.uniform(getkey(), (3, 16, 16, 16, 17))
    valid = jnp.array([True, False, True])
    variables = _noisy(getkey, jax.jit(
        lambda k: head.init(k, cubes, valid, train=False))(getkey()))
    with_cache = kernel_cache.with_kernel_cache(head, variables, cubes, valid, train=False)
    names = _cached_names(with_cache[kernel_cache.KERNEL_CACHE])
    # The decoder's 96 -> 17 (64 conv + 32 embedding channels) runs as output products.
    assert sorted(names) == ["['Conv3DBlock_0']['Conv_0']", "['Conv3DBlock_1']['Conv_0']",
                             "['Conv3DBlock_3']['Conv_0']"]
    assert set(names.values()) == {"winograd_kernel"}
    apply = jax.jit(lambda v, c: head.apply(v, c, valid, train=False))
    got, want = apply(with_cache, cubes), apply(variables, cubes)
    _close(got, want)
    np.testing.assert_array_equal(np.asarray(got[1]), 0.0)  # the invalid proposal
    # The scan reads the cache rather than transforming the kernels itself: a doubled
    # cached kernel moves the volumes.
    doubled = {**with_cache, kernel_cache.KERNEL_CACHE: jax.tree.map(
        lambda a: 2 * a, with_cache[kernel_cache.KERNEL_CACHE])}
    assert not np.allclose(np.asarray(apply(doubled, cubes)), np.asarray(want))
