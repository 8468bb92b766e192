"""The unfolded 3D convolution and its custom backward equal lax.conv_general_dilated
(values, grads of both paths, jit, vmap)."""

import functools
from unittest import mock

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax import lax
from jax.test_util import check_grads

from vtp_jax.ops import conv3d as conv3d_ops
from vtp_jax.ops.conv3d import (MATMUL_MIN_CHANNELS, conv3d_matmuls, conv_general_dilated,
                                conv_general_dilated_autodiff, conv_general_dilated_in)


DN = ("NDHWC", "DHWIO", "NDHWC")


def _reference(x, w, padding):
    return lax.conv_general_dilated(x, w, (1, 1, 1), padding, dimension_numbers=DN,
                                    precision=lax.Precision.HIGHEST)


@pytest.mark.parametrize("kernel", [(1, 1, 1), (3, 3, 3), (7, 7, 7), (2, 2, 2), (3, 1, 5)])
@pytest.mark.parametrize("padding", ["SAME", "VALID", ((1, 2), (0, 1), (2, 0))])
def test_matches_lax(getkey, kernel, padding):
    x = jax.random.normal(getkey(), (2, 9, 8, 7, 5))
    w = jax.random.normal(getkey(), kernel + (5, 4))
    got = conv_general_dilated(x, w, (1, 1, 1), padding, dimension_numbers=DN,
                               precision=lax.Precision.HIGHEST)
    np.testing.assert_allclose(np.asarray(got), np.asarray(_reference(x, w, padding)),
                               rtol=1e-4, atol=1e-4)


def test_flax_dimension_numbers_and_fallbacks(getkey):
    x = jax.random.normal(getkey(), (1, 6, 6, 6, 3))
    w = jax.random.normal(getkey(), (3, 3, 3, 3, 2))
    flax_dn = lax.ConvDimensionNumbers((0, 4, 1, 2, 3), (4, 3, 0, 1, 2), (0, 4, 1, 2, 3))
    np.testing.assert_allclose(
        np.asarray(conv_general_dilated(x, w, (1, 1, 1), "SAME", dimension_numbers=flax_dn)),
        np.asarray(_reference(x, w, "SAME")), rtol=1e-4, atol=1e-4)
    # Strided and dilated convs take lax's path and still agree with it.
    for kwargs in (dict(window_strides=(2, 2, 2)), dict(rhs_dilation=(2, 2, 2))):
        strides = kwargs.pop("window_strides", (1, 1, 1))
        got = conv_general_dilated(x, w, strides, "SAME", dimension_numbers=DN, **kwargs)
        want = lax.conv_general_dilated(x, w, strides, "SAME", dimension_numbers=DN, **kwargs)
        np.testing.assert_array_equal(np.asarray(got), np.asarray(want))


def test_grads_jit_vmap(getkey):
    x = jax.random.normal(getkey(), (1, 5, 4, 6, 2))
    w = jax.random.normal(getkey(), (3, 3, 3, 2, 3))

    def f(x, w):
        return conv_general_dilated(x, w, (1, 1, 1), "SAME", dimension_numbers=DN)

    def f_autodiff(x, w):
        return conv_general_dilated_autodiff(x, w, (1, 1, 1), "SAME", dimension_numbers=DN)

    with jax.enable_x64(True):
        args = (x.astype(jnp.float64), w.astype(jnp.float64))
        # The custom VJP is reverse-mode only (at any order); autodiff's path has both.
        # Jitted: eager check_grads dispatches thousands of small ops one by one.
        check_grads(jax.jit(f), args, order=2, modes=("rev",))
        check_grads(jax.jit(f_autodiff), args, order=2, modes=("fwd", "rev"))
        # Output-side products (C >= 3 O), custom and autodiff backward.
        x8 = jax.random.normal(getkey(), (1, 4, 3, 5, 8), jnp.float64)
        w8 = jax.random.normal(getkey(), (3, 3, 3, 8, 2), jnp.float64)
        check_grads(jax.jit(f), (x8, w8), order=2, modes=("rev",))
        check_grads(jax.jit(f_autodiff), (x8, w8), order=2, modes=("fwd", "rev"))
    np.testing.assert_allclose(np.asarray(jax.jit(f)(x, w)), np.asarray(f(x, w)), rtol=1e-6,
                               atol=1e-6)
    batched = jax.vmap(f, in_axes=(0, None))(jnp.stack([x, 2 * x]), w)
    np.testing.assert_allclose(np.asarray(batched[1]), np.asarray(f(2 * x, w)), rtol=1e-5,
                               atol=1e-5)
    g_ours = jax.grad(lambda w: jnp.sum(f(x, w) ** 2))(w)
    g_ref = jax.grad(lambda w: jnp.sum(_reference(x, w, "SAME") ** 2))(w)
    np.testing.assert_allclose(np.asarray(g_ours), np.asarray(g_ref), rtol=1e-4, atol=1e-3)


# (kernel, C, O): products for the kernel gradient (O >= 32; >= 125 taps, z-unfold
# forward) and autodiff's (thin output, short taps), with asymmetric padding.
# Output-side products for C >= 3 O ((3, 3, 3), 10, 3); Winograd for k3 'SAME' with
# 16+ channels each way ((3, 3, 3), 16, 16; the unfold with the other paddings).
@pytest.mark.parametrize("kernel,c,o", [((3, 3, 3), 3, 32), ((5, 5, 5), 2, 3),
                                        ((7, 7, 7), 2, 3), ((3, 1, 5), 4, 5),
                                        ((3, 3, 3), 10, 3), ((3, 3, 3), 16, 16)])
@pytest.mark.parametrize("padding", ["SAME", "VALID", ((1, 2), (0, 1), (2, 0))])
def test_custom_backward_matches_lax_grads(getkey, kernel, c, o, padding):
    x = jax.random.normal(getkey(), (2, 9, 8, 7, c))
    w = jax.random.normal(getkey(), kernel + (c, o))
    cot = jax.random.normal(getkey(), _reference(x, w, padding).shape)

    def vjp(conv):
        out, pullback = jax.vjp(lambda a, b: conv(a, b), x, w)
        return (out, *pullback(cot))

    with mock.patch.object(conv3d_ops, "WINOGRAD_MIN_VOXELS", 9 * 8 * 7):  # every branch
        ours = jax.jit(lambda: vjp(lambda a, b: conv_general_dilated(
            a, b, (1, 1, 1), padding, dimension_numbers=DN,
            precision=lax.Precision.HIGHEST)))()
    want = vjp(lambda a, b: _reference(a, b, padding))
    expect_products = o >= conv3d_ops.KERNEL_GRAD_MIN_OUT or \
        np.prod(kernel) >= conv3d_ops.KERNEL_GRAD_MIN_TAPS
    assert conv3d_ops._use_kernel_grad_products(w.shape) == expect_products
    assert conv3d_ops._use_output_products(w.shape) == (c >= 3 * o)
    pads = conv3d_ops._pads(x, w, padding)
    winograd = kernel == (3, 3, 3) and min(c, o) >= 16 and padding == "SAME"
    with mock.patch.object(conv3d_ops, "WINOGRAD_MIN_VOXELS", 9 * 8 * 7):
        assert conv3d_ops._use_winograd(x, w, pads, None) == winograd
    assert not conv3d_ops._use_winograd(x, w, pads, None)  # 9x8x7 < WINOGRAD_MIN_VOXELS
    for got, ref, name in zip(ours, want, ("output", "d_lhs", "d_rhs")):
        scale = float(jnp.max(jnp.abs(ref)))
        np.testing.assert_allclose(np.asarray(got), np.asarray(ref), rtol=1e-4,
                                   atol=1e-5 * scale, err_msg=name)
    # The kernel-gradient products alone, against lax's transpose.
    np.testing.assert_allclose(
        np.asarray(conv3d_ops._kernel_grad_products(x, cot, w.shape, pads)),
        np.asarray(want[2]), rtol=1e-4, atol=1e-5 * float(jnp.max(jnp.abs(want[2]))))


def test_conv_transpose_2x_matches_flax(getkey):
    import flax.linen as nn

    from vtp_jax.ops.conv3d import conv_transpose_2x

    x = jax.random.normal(getkey(), (2, 5, 4, 3, 6))
    module = nn.ConvTranspose(7, (2, 2, 2), strides=(2, 2, 2), padding="VALID", use_bias=False)
    variables = module.init(getkey(), x)
    kernel = variables["params"]["kernel"]
    np.testing.assert_allclose(np.asarray(conv_transpose_2x(x, kernel)),
                               np.asarray(module.apply(variables, x)), rtol=1e-5, atol=1e-5)
    with jax.enable_x64(True):
        check_grads(jax.jit(conv_transpose_2x), (x.astype(jnp.float64), kernel.astype(jnp.float64)),
                    order=2, modes=("fwd", "rev"))


def _bf16_reference(x, w, padding):
    """The float32 convolution of the bfloat16-rounded operands (what the products see)."""
    r = lambda t: t.astype(jnp.bfloat16).astype(jnp.float32)  # noqa: E731
    return _reference(r(x), r(w), padding)


@pytest.mark.parametrize("kernel", [(3, 3, 3), (1, 1, 1), (3, 1, 5)])
@pytest.mark.parametrize("padding", ["SAME", "VALID", ((1, 2), (0, 1), (2, 0))])
def test_matmul_conv_matches_lax(getkey, kernel, padding):
    x = jax.random.normal(getkey(), (2, 9, 8, 7, 5))
    w = jax.random.normal(getkey(), kernel + (5, 4))
    f32 = conv3d_matmuls(x, w, padding, dtype="float32")
    np.testing.assert_allclose(f32, _reference(x, w, padding), rtol=1e-4, atol=1e-4)
    bf16 = jax.jit(lambda x, w: conv3d_matmuls(x, w, padding))(x, w)
    np.testing.assert_allclose(bf16, _bf16_reference(x, w, padding), rtol=1e-4, atol=1e-4)


def test_matmul_conv_grads_vmap_and_switch(getkey):
    x = jax.random.normal(getkey(), (2, 6, 5, 4, 3))
    w = jax.random.normal(getkey(), (3, 3, 3, 3, 4))
    loss = lambda f: lambda x, w: jnp.sum(jnp.sin(f(x, w)))  # noqa: E731
    with jax.enable_x64(True):
        x64, w64 = (jnp.asarray(np.asarray(t), jnp.float64) for t in (x, w))
        check_grads(jax.jit(lambda x, w: conv3d_matmuls(x, w, "SAME", dtype="float32")),
                    (x64, w64),
                    order=1, modes=["rev"], atol=1e-5, rtol=1e-5)
    g16 = jax.jit(jax.grad(loss(lambda x, w: conv3d_matmuls(x, w)), argnums=(0, 1)))(x, w)
    g32 = jax.grad(loss(lambda x, w: _reference(x, w, "SAME")), argnums=(0, 1))(x, w)
    for a, b in zip(g16, g32):
        assert float(jnp.abs(a - b).max()) <= 0.03 * float(jnp.abs(b).max())
    batched = jax.vmap(lambda x: conv3d_matmuls(x[None], w)[0])(x)
    np.testing.assert_allclose(batched, conv3d_matmuls(x, w), atol=1e-5)
    # float32 keeps the unfolded conv; bfloat16 takes the products only for wide convs
    assert conv_general_dilated_in("float32") is conv_general_dilated
    conv = conv_general_dilated_in("bfloat16")
    narrow = conv(x, w, (1, 1, 1), "SAME", dimension_numbers=DN)
    np.testing.assert_allclose(narrow, _reference(x, w, "SAME"), rtol=1e-4, atol=1e-4)
    wide_x = jax.random.normal(getkey(), (1, 3, 3, 3, MATMUL_MIN_CHANNELS))
    wide_w = jax.random.normal(getkey(), (3, 3, 3, MATMUL_MIN_CHANNELS, MATMUL_MIN_CHANNELS))
    wide = conv(wide_x, wide_w, (1, 1, 1), "SAME", dimension_numbers=DN)
    np.testing.assert_allclose(wide, _bf16_reference(wide_x, wide_w, "SAME"), rtol=1e-3,
                               atol=1e-3)
    with pytest.raises(ValueError, match="must have C = 3"):
        conv3d_matmuls(x, jnp.ones((3, 3, 3, 4, 4)))


@pytest.mark.parametrize("spatial,c,winograd_expected", [
    ((20, 20, 5), 128, True),  # the V2V's lowest level at 80x80x20
    ((20, 20, 6), 16, True),  # the CPU-scale CPN's middle level at 40x40x12
    ((8, 8, 8), 32, False),  # cpu-tiny's head cube: the transforms cost more there
])
def test_winograd_voxel_floor(getkey, spatial, c, winograd_expected):
    """Which volumes are big enough for Winograd (``WINOGRAD_MIN_VOXELS``), and the
    Winograd result equals lax's on the smallest one that takes it."""
    from vtp_jax.ops import winograd

    x = jax.random.normal(getkey(), (1, *spatial, c))
    w = jax.random.normal(getkey(), (3, 3, 3, c, 32)) * 0.1
    pads = conv3d_ops._pads(x, w, "SAME")
    assert conv3d_ops._use_winograd(x, w, pads, None) == winograd_expected
    with mock.patch.object(winograd, "conv3x3", wraps=winograd.conv3x3) as spy:
        got = jax.jit(lambda a, b: conv_general_dilated(a, b, (1, 1, 1), "SAME",
                                                        dimension_numbers=DN))(x, w)
    assert spy.called == winograd_expected
    want = _reference(x, w, "SAME")
    np.testing.assert_allclose(np.asarray(got), np.asarray(want), rtol=1e-4,
                               atol=5e-5 * float(jnp.max(jnp.abs(want))))
    # winograd_tiles says where a transformed kernel can be cached; passed back, it
    # gives the same conv, and where the conv is not Winograd's it is refused.
    tiles = conv3d_ops.winograd_tiles(x, w, (1, 1, 1), "SAME", dimension_numbers=DN)
    assert (tiles is not None) == winograd_expected
    cached = functools.partial(conv_general_dilated, window_strides=(1, 1, 1),
                               padding="SAME", dimension_numbers=DN)
    if winograd_expected:
        u = winograd.kernel_transform(w, tiles)
        np.testing.assert_allclose(
            np.asarray(jax.jit(lambda a, b, c: cached(a, b, winograd_kernel=c))(x, w, u)),
            np.asarray(want), rtol=1e-4, atol=5e-5 * float(jnp.max(jnp.abs(want))))
    else:
        with pytest.raises(ValueError, match="winograd_kernel was given for a convolution "
                                             "that does not run as Winograd"):
            cached(x, w, winograd_kernel=jnp.zeros((6, 6, 6, c, 32)))


def test_winograd_tiles_only_where_winograd_runs(getkey):
    """No Winograd kernel to cache for the FFT's k7 conv, for the bfloat16 products of a
    wide conv, or off the rewrites' backends; per-axis tiles where Winograd runs."""
    x = jnp.zeros((1, 20, 20, 5, 128))
    w3, w7 = jnp.zeros((3, 3, 3, 128, 128)), jnp.zeros((7, 7, 7, 128, 16))
    args = ((1, 1, 1), "SAME")
    assert conv3d_ops.winograd_tiles(x, w3, *args, dimension_numbers=DN) == (4, 4, 2)
    assert conv3d_ops.winograd_tiles(x, w7, *args, dimension_numbers=DN) is None
    assert conv3d_ops.winograd_tiles(x, w3, *args, dimension_numbers=DN,
                                     matmul_dtype="bfloat16") is None
    with mock.patch.object(conv3d_ops, "REWRITE_BACKENDS", ()):
        assert conv3d_ops.winograd_tiles(x, w3, *args, dimension_numbers=DN) is None


@pytest.mark.parametrize("c,winograd_expected", [(128, True), (96, False)])
def test_thin_output_convs_take_winograd_from_128_inputs(getkey, c, winograd_expected):
    """128 -> 17 (the cpu-small decoder) runs as Winograd, 96 -> 17 (>= 3 O, < 128) as
    output products; both equal lax."""
    from vtp_jax.ops import winograd

    x = jax.random.normal(getkey(), (1, 16, 16, 16, c))
    w = jax.random.normal(getkey(), (3, 3, 3, c, 17)) * 0.1
    with mock.patch.object(winograd, "conv3x3", wraps=winograd.conv3x3) as spy:
        got = conv_general_dilated(x, w, (1, 1, 1), "SAME", dimension_numbers=DN)
    assert spy.called == winograd_expected
    assert conv3d_ops._use_output_products(w.shape)
    want = _reference(x, w, "SAME")
    np.testing.assert_allclose(np.asarray(got), np.asarray(want), rtol=1e-4,
                               atol=5e-5 * float(jnp.max(jnp.abs(want))))


def _conv_spatial_dims(fn, *args) -> list[int]:
    """Spatial rank of every convolution in ``fn``'s lowered program (2: a rewrite's
    2D conv, 3: XLA's own 3D conv)."""
    text = jax.jit(fn).lower(*args).as_text()
    return [line.split("dim_numbers = [b, ")[1].split(", f]")[0].count(",") + 1
            for line in text.splitlines() if "stablehlo.convolution" in line]


def test_rewrites_only_on_listed_backends(getkey, monkeypatch):
    """On a backend outside REWRITE_BACKENDS (an accelerator) the conv is XLA's own, bit
    for bit and with autodiff's gradients; on the CPU it is rewritten."""
    x = jax.random.normal(getkey(), (1, 6, 5, 4, 3))
    w = jax.random.normal(getkey(), (3, 3, 3, 3, 4))
    assert jax.default_backend() == "cpu" and conv3d_ops.rewrites_apply()
    # A fresh function per trace: jit caches traces per function, and the switch is read
    # when the conv is traced.
    conv = lambda: lambda x, w: conv_general_dilated(x, w, (1, 1, 1), "SAME",  # noqa: E731
                                                     dimension_numbers=DN)
    assert 3 not in _conv_spatial_dims(conv(), x, w)  # the unfold's 2D conv
    monkeypatch.setattr(conv3d_ops, "REWRITE_BACKENDS", ("gpu", "tpu"))
    assert not conv3d_ops.rewrites_apply()
    assert _conv_spatial_dims(conv(), x, w) == [3]
    want = lax.conv_general_dilated(x, w, (1, 1, 1), "SAME", dimension_numbers=DN)
    np.testing.assert_array_equal(np.asarray(jax.jit(conv())(x, w)), np.asarray(want))
    loss = lambda f: lambda x, w: jnp.sum(f(x, w) ** 2)  # noqa: E731
    ref = lambda x, w: lax.conv_general_dilated(x, w, (1, 1, 1), "SAME",  # noqa: E731
                                                dimension_numbers=DN)
    for got, exp in zip(jax.grad(loss(conv()), (0, 1))(x, w), jax.grad(loss(ref), (0, 1))(x, w)):
        np.testing.assert_array_equal(np.asarray(got), np.asarray(exp))


def test_parts_are_convolved_apart_where_each_runs_in_the_winograd_domain():
    """The decoder's [conv | transformer] -> J: apart where each part's conv runs as
    Winograd (128 + 128 -> 17 at 16^3; the paper decoder's 256 + 256 at 32^3 is the same
    case, larger), concatenated where a part would take the output products (64 + 64 ->
    17, cpu-small), for a wide output, for one part and off the rewrites' backends.
    (With bfloat16 products a thin conv stays float32 Winograd, so its parts stay apart
    too.)"""
    parts = [jnp.zeros((1, 16, 16, 16, 128))] * 2
    thin, wide = jnp.zeros((3, 3, 3, 256, 17)), jnp.zeros((3, 3, 3, 256, 256))
    assert conv3d_ops.convolves_parts_apart(parts, thin)
    assert not conv3d_ops.convolves_parts_apart(parts, wide)
    assert not conv3d_ops.convolves_parts_apart(
        [jnp.zeros((1, 16, 16, 16, 64))] * 2, jnp.zeros((3, 3, 3, 128, 17)))
    assert not conv3d_ops.convolves_parts_apart(parts[:1], jnp.zeros((3, 3, 3, 128, 17)))
    assert conv3d_ops.convolves_parts_apart(parts, thin, matmul_dtype="bfloat16")
    with mock.patch.object(conv3d_ops, "REWRITE_BACKENDS", ()):
        assert not conv3d_ops.convolves_parts_apart(parts, thin)
    with pytest.raises(ValueError, match="parts have 256 channels in all, the kernel 255"):
        conv3d_ops.convolves_parts_apart(parts, jnp.zeros((3, 3, 3, 255, 17)))
