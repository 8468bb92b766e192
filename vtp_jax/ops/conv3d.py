"""3D convolution as an unfold plus a 2D convolution, with a hand-written backward
(a drop-in for ``lax.conv_general_dilated``).

Why: on CPU, XLA's 3D convolution path runs the small-channel convolutions of V2V and
the VTP head at a few GFLOP/s (a k7, 17 -> 16 conv on an 80x80x20 grid took ~2.6 s, about
10x slower than the same FLOPs as a 2D conv). Unfolding one axis's taps into channels
turns the 3D conv into one 2D conv with a [k, k, k*C, O] kernel, which XLA runs far
faster, at the cost of a k-times larger input buffer:

* x-unfold (kernels up to 5): ``[B, X, Y, Z, C] -> [B*X', Y, Z, kx*C]`` needs no
  transpose of the activations in or out (x is already the outer axis), which the
  z-unfold's moving of z in front cost (a 14 ms copy of the VTP decoder's input);
* z-unfold (kernels of 7 and more, V2V's front conv): ``[B*Z', X, Y, kz*C]``, faster
  there (608 against 764 ms forward at 80x80x20, 17 -> 16, 2-core AMD EPYC).

The backward is a ``custom_vjp``: the input gradient is autodiff's (a 2D conv), but
autodiff's kernel gradient is a 2D convolution whose window is the whole image (16x16 for
a head cube, 80x80 for the CPN), which XLA's CPU path runs slowly. Where that loses, the
kernel gradient is instead ky*kz matrix products, ``dW[:, j, k] = U_jk^T G`` with U_jk the
[N, kx*C] x-unfolded input shifted by (j, k) and G the [N, O] output gradient
(``_kernel_grad_products``): fwd + bwd of a 128 -> 256 conv at 30^3 5.7 -> 2.4 s, of
32 -> 32 at 80x80x20 1.5 -> 0.6 s. Thin outputs with short taps (17 -> 17) keep
autodiff's, which wins there (``_use_kernel_grad_products``).

Thin outputs from wide inputs (C >= 3 O: the VTP decoders' 512 / 128 / 64 -> 17)
run as output-side products instead (``_output_products_conv``): one [N, C] x
[C, k^3 O] matrix product gives every tap's contribution, and the output sums k^3
shifted slices of it, 27x as many floats as the output but few, since O is small. Its
custom backward is two products with an input-side unfold of the thin gradient:
fwd + bwd of 512 -> 17 at 30^3 2035 -> 768 ms, 128 -> 17 at 16^3 62 -> 47 ms.

3x3x3 'SAME' convolutions of at least 16 channels in and out on volumes of at least 16^3
voxels (V2V's, the VTP conv branch's, and the thin-output ones with at least
``WINOGRAD_THIN_MIN_IN`` input channels, the decoder's) run in the Winograd domain instead
(``vtp_jax.ops.winograd``: tiles of 4 outputs, F(4, 3), on the axes that tile in 4s
with little padding, else tiles of 2, F(2, 3): up to 8x fewer multiplies; its own backward;
``WINOGRAD_MIN_CHANNELS``, ``WINOGRAD_MIN_VOXELS``, ``WINOGRAD_TILE4_MAX_PAD``).

A conv of a channel concatenation whose parts each run in the Winograd domain (the VTP
decoder's [conv | transformer] input) is cheaper as one conv per part, summed
(``convolves_parts_apart``; ``vtp_jax.models.layers.ConcatConv3d`` builds it).

Kernels of at least 5x5x5 taps (V2V's 7x7x7 front conv) run through the FFT
(``vtp_jax.ops.fft_conv``: one complex multiply-add per frequency and channel pair
instead of k^3 per voxel; autodiff's backward, forward mode included) while the
kernel's spectrum stays small (``FFT_MIN_TAPS``, ``FFT_MAX_SPECTRUM_BYTES``).

These rewrites are tuned for CPUs: on other backends (GPU, TPU: XLA's own convolutions
call cuDNN or the TPU's matrix units, and the rewrites' many small ops would only add
launches and memory) ``conv_general_dilated`` is ``lax.conv_general_dilated`` unless the
backend is listed in ``REWRITE_BACKENDS``. The backend is ``jax.default_backend()`` when
the conv is traced: a CPU run on a machine with an accelerator should set
``JAX_PLATFORMS=cpu`` to get the rewrites. (Unmeasured on accelerators here; add "gpu"
to ``REWRITE_BACKENDS`` to compare.) ``conv_general_dilated_in("bfloat16")``'s matrix
products for convs of ``MATMUL_MIN_CHANNELS`` channels are the mixed-precision choice,
not a CPU rewrite: they run on every backend.

The result is the same convolution (same kernel layout and values): only the order of
the floating-point sums (and, for Winograd and the FFT, float32 round-off) differs. Only
the case the models use is rewritten (NDHWC / DHWIO, stride 1, no dilation, one feature
group); anything else falls through to ``lax.conv_general_dilated``. The custom
backward supports reverse mode at any order (``grad`` of ``grad``) but not forward mode
(``jvp``); ``conv_general_dilated_autodiff`` is the same forward with autodiff's
backward, for forward-mode users.
"""

import functools
import math

import jax
import jax.numpy as jnp
from jax import lax

from vtp_jax.ops import fft_conv, winograd
from vtp_jax.ops.mixed_matmul import matmul


_NDHWC = lax.ConvDimensionNumbers(lhs_spec=(0, 4, 1, 2, 3), rhs_spec=(4, 3, 0, 1, 2),
                                  out_spec=(0, 4, 1, 2, 3))
# Kernels at least this long in x run as a z-unfold, shorter ones as an x-unfold.
Z_UNFOLD_MIN_KERNEL = 7
# The kernel gradient runs as products when the output has at least this many channels
# or the kernel at least this many taps (2-core AMD EPYC, fwd + bwd, x-unfold forward:
# 32 -> 32 at 80x80x20 2352 -> 611 ms, k7 17 -> 16 kernel gradient 1697 -> 1111 ms, but
# 512 -> 17 at 30^3 1772 -> 2582 ms and 128 -> 17 at 16^3 56 -> 75 ms, which now run
# as output-side products anyway).
KERNEL_GRAD_MIN_OUT = 32
KERNEL_GRAD_MIN_TAPS = 125
# Convolutions with at least this many times more input than output channels run as
# output-side products (17 -> 17 does not: 12 -> 29 ms fwd + bwd at 16^3). 3, not 4,
# for cpu-tiny's 64 -> 17 decoder conv at 8^3: 1.55 -> 1.05 ms forward, fwd + bwd even
# to 1.3x faster (at 10 x 8^3 and 16^3 forward 1.8x faster, fwd + bwd even); the head's
# forward 4.39 -> 3.90 ms, train step 12.72 -> 12.35 (one process, six alternations).
OUTPUT_PRODUCTS_MIN_RATIO = 3
# 3x3x3 'SAME' convolutions with at least this many input and output channels (and not
# thin-output, below) run as Winograd F(2x2x2, 3x3x3) (``vtp_jax.ops.winograd``); fwd + bwd on
# the 2-core AMD EPYC, unfold -> Winograd: 32 -> 32 at 80x80x20 982 -> 638 ms, 64 -> 64
# at 40x40x10 434 -> 144 ms, 128 -> 256 at 30^3 2459 -> 1221 ms, 32 -> 64 at 16^3 40 ->
# 30 ms; 17 -> 32 at 16^3 is even (16 ms).
WINOGRAD_MIN_CHANNELS = 16
# ... and at least this many voxels per volume: on small cubes the transforms' many
# small kernels cost more than the products save (cpu-tiny head, 8^3: forward 3.9 ->
# 6.1 ms, train step 12.4 -> 17.2 ms with Winograd in session 9, train 0.92x in session
# 16; cpu-small, 16^3: 67.7 -> 62.8 and 240 -> 221 ms). 2000, not 16^3, takes in the V2V's
# lowest level at 80x80x20 (20x20x5, 64 -> 128 and 128 -> 128): CPN forward 1.04x, its
# gradient 1.065x; and the CPU-scale CPN's middle level (20x20x6 at 40x40x12, 16 -> 32
# and 32 -> 32): its gradient 1.14-1.15x (session 16, in-process A/Bs).
WINOGRAD_MIN_VOXELS = 2000
# Per axis, Winograd tiles of 4 outputs (F(4, 3)) where tiling that axis in 4s pads it to
# at most this many times its tiling in 2s, else tiles of 2 (F(2, 3)); 0 keeps F(2) on
# every axis (round-off ~5e-7 of the largest output, against ~3e-5 with F(4) on all
# three). Timings in benchmarks/RESULTS.md "session 7".
WINOGRAD_TILE4_MAX_PAD = 1.1
# Thin-output convolutions (output products) with at least this many input channels run
# as Winograd instead, where it applies; fwd / fwd + bwd ms, products -> Winograd: 128 ->
# 17 at 16^3 10.4 / 38.2 -> 10.3 / 26.3, at 10 x 16^3 136 / 454 -> 103 / 197, 512 -> 17
# at 32^3 337 / 1129 -> 289 / 726, at 30^3 even. Between 3 O and this (cpu-tiny's 64
# -> 17, at 8^3 under the Winograd floor) the products stay, unmeasured against Winograd.
WINOGRAD_THIN_MIN_IN = 128


# Kernels with at least this many taps run through the FFT, if their spectrum [C, O, Nx,
# Ny, Nz / 2 + 1] (complex) fits FFT_MAX_SPECTRUM_BYTES; 0 taps would send every conv,
# 10**9 none. Forward / fwd + bwd on the 2-core AMD EPYC, unfold -> FFT: k7 17 -> 16 at
# 80x80x20 622 / 2907 -> 234 / 556 ms, k7 15 -> 16 at 64^3 1318 / 5480 -> 347 / 831 ms,
# k5 32 -> 32 at 16^3 34 / 92 -> 18 / 50 ms.
FFT_MIN_TAPS = 125
FFT_MAX_SPECTRUM_BYTES = 2 ** 30


# Backends (``jax.default_backend()`` names) on which the rewrites above replace XLA's
# own 3D convolution; elsewhere conv_general_dilated is lax.conv_general_dilated.
REWRITE_BACKENDS = ("cpu",)


def rewrites_apply() -> bool:
    """Whether ``conv_general_dilated`` rewrites convolutions on the default backend."""
    return jax.default_backend() in REWRITE_BACKENDS


def _use_fft(lhs, rhs, pads, preferred_element_type) -> bool:
    if math.prod(rhs.shape[:3]) < FFT_MIN_TAPS or preferred_element_type is not None:
        return False
    if lhs.dtype not in (jnp.float32, jnp.float64) or lhs.dtype != rhs.dtype:
        return False
    return fft_conv.spectrum_bytes(lhs.shape, rhs.shape, pads) <= FFT_MAX_SPECTRUM_BYTES


def _is_ndhwc(dimension_numbers) -> bool:
    if dimension_numbers is None:
        return False
    if isinstance(dimension_numbers, lax.ConvDimensionNumbers):
        return tuple(map(tuple, dimension_numbers)) == tuple(map(tuple, _NDHWC))
    return tuple(dimension_numbers) == ("NDHWC", "DHWIO", "NDHWC")


def _ones(values) -> bool:
    return values is None or all(v == 1 for v in values)


def _fast_case(lhs, rhs, window_strides, lhs_dilation, rhs_dilation, dimension_numbers,
               feature_group_count, batch_group_count) -> bool:
    return (lhs.ndim == 5 and rhs.ndim == 5 and _is_ndhwc(dimension_numbers)
            and _ones(window_strides) and _ones(lhs_dilation) and _ones(rhs_dilation)
            and feature_group_count == 1 and batch_group_count == 1)


def _pads(lhs, rhs, padding) -> tuple[tuple[int, int], ...]:
    if isinstance(padding, str):
        padding = lax.padtype_to_pads(lhs.shape[1:4], rhs.shape[:3], (1, 1, 1), padding)
    return tuple(tuple(int(v) for v in p) for p in padding)


def _out_extent(lhs, rhs, pads) -> tuple[int, int, int]:
    """Output (X', Y', Z') of the stride-1 conv of lhs [B, X, Y, Z, C] with rhs [kx, ky,
    kz, C, O] under explicit ``pads``."""
    return tuple(n + lo + hi - k + 1 for n, (lo, hi), k in
                 zip(lhs.shape[1:4], pads, rhs.shape[:3]))


def _x_taps(padded, kx: int, x_out: int):
    """The x-unfold [B, X', Y, Z, kx*C] of an x-padded [B, X, Y, Z, C]: tap i of the x
    window on channels in (kx, C) order."""
    return jnp.concatenate([padded[:, i:i + x_out] for i in range(kx)], axis=-1)


def _unfold_conv(lhs, rhs, pads, precision=None, preferred_element_type=None):
    """The 3D conv as one 2D conv over an x- or z-unfolded input (see the module doc).

    Args:
      lhs: [B, X, Y, Z, C]; rhs: [kx, ky, kz, C, O]; pads: ((lo, hi),) * 3.

    Returns:
      [B, X', Y', Z', O].
    """
    b, x, y, z, c = lhs.shape
    kx, ky, kz, _, o = rhs.shape
    x_out, _, z_out = _out_extent(lhs, rhs, pads)
    conv2d = functools.partial(lax.conv_general_dilated, window_strides=(1, 1),
                               dimension_numbers=("NHWC", "HWIO", "NHWC"),
                               precision=precision,
                               preferred_element_type=preferred_element_type)
    if kx >= Z_UNFOLD_MIN_KERNEL:
        px, py, (z_lo, z_hi) = pads
        padded = jnp.pad(lhs, ((0, 0), (0, 0), (0, 0), (z_lo, z_hi), (0, 0)))
        # Tap l of the z window, on channels in (kz, C) order: rhs.reshape(kx, ky, kz*C, O).
        cols = jnp.concatenate([padded[:, :, :, l:l + z_out] for l in range(kz)], axis=-1)
        cols = cols.transpose(0, 3, 1, 2, 4).reshape(b * z_out, x, y, kz * c)
        out = conv2d(cols, rhs.reshape(kx, ky, kz * c, o), padding=(px, py))  # [B*Z',X',Y',O]
        return out.reshape(b, z_out, *out.shape[1:3], o).transpose(0, 2, 3, 1, 4)
    (x_lo, x_hi), py, pz = pads
    padded = jnp.pad(lhs, ((0, 0), (x_lo, x_hi), (0, 0), (0, 0), (0, 0)))
    # (kx, C) channel order to match the kernel below.
    cols = _x_taps(padded, kx, x_out).reshape(b * x_out, y, z, kx * c)  # [B*X', Y, Z, kx*C]
    kernel = rhs.transpose(1, 2, 0, 3, 4).reshape(ky, kz, kx * c, o)  # [ky, kz, kx*C, O]
    out = conv2d(cols, kernel, padding=(py, pz))  # [B*X', Y', Z', O]
    return out.reshape(b, x_out, *out.shape[1:3], o)


def _output_products_conv(lhs, rhs, pads, precision=None, preferred_element_type=None):
    """The 3D conv as output-side products: ``T = x W'`` with W' [C, (kx, ky, kz, O)],
    then ``y[v] = sum_t T[v + t - lo, t]`` over the k^3 taps t (zero outside the input).
    Arguments and result as ``_unfold_conv``'s.
    """
    b, x, y, z, c = lhs.shape
    kx, ky, kz, _, o = rhs.shape
    x_out, y_out, z_out = _out_extent(lhs, rhs, pads)
    per_tap = jnp.dot(lhs.reshape(-1, c), _tap_major(rhs), precision=precision,
                      preferred_element_type=preferred_element_type)
    per_tap = jnp.pad(per_tap.reshape(b, x, y, z, kx * ky * kz, o),
                      ((0, 0), *pads, (0, 0), (0, 0)))  # [B, X+lo+hi, Y.., Z.., k^3, O]
    out, t = None, 0
    for i in range(kx):
        for j in range(ky):
            for k in range(kz):
                term = per_tap[:, i:i + x_out, j:j + y_out, k:k + z_out, t]
                out = term if out is None else out + term
                t += 1
    return out


def _tap_major(rhs):
    """[kx, ky, kz, C, O] -> [C, (kx, ky, kz, O)]."""
    kx, ky, kz, c, o = rhs.shape
    return rhs.transpose(3, 0, 1, 2, 4).reshape(c, kx * ky * kz * o)


@functools.partial(jax.custom_vjp, nondiff_argnums=(2, 3, 4))
def _output_products(lhs, rhs, pads, precision, preferred_element_type):
    return _output_products_conv(lhs, rhs, pads, precision, preferred_element_type)


def _output_products_fwd(lhs, rhs, pads, precision, preferred_element_type):
    return (_output_products_conv(lhs, rhs, pads, precision, preferred_element_type),
            (lhs, rhs))


def _output_products_bwd(pads, precision, preferred_element_type, residuals, g):
    # The gradient of the per-tap products is an input-side unfold of the thin g:
    # dT[w, t] = g[w + lo - t] (zero outside), k^3 slices of one padded g. Autodiff's
    # transpose of the shifted sum instead adds k^3 full-size pads (25 ms against ~3 ms
    # for the 128 -> 17 decoder conv at 16^3).
    lhs, rhs = residuals
    b, x, y, z, c = lhs.shape
    kx, ky, kz, _, o = rhs.shape
    g = g.astype(lhs.dtype)
    padded = lax.pad(g, jnp.zeros((), g.dtype),
                     [(0, 0, 0)] + [(k - 1 - lo, k - 1 - hi, 0)
                                    for (lo, hi), k in zip(pads, (kx, ky, kz))] + [(0, 0, 0)])
    d_tap = jnp.concatenate(
        [padded[:, kx - 1 - i:kx - 1 - i + x, ky - 1 - j:ky - 1 - j + y,
                kz - 1 - k:kz - 1 - k + z] for i in range(kx) for j in range(ky)
         for k in range(kz)], axis=-1).reshape(-1, kx * ky * kz * o)  # [N, (k^3, O)]
    kernel = _tap_major(rhs)  # [C, (k^3, O)]
    d_lhs = jnp.dot(d_tap, kernel.T, precision=precision).reshape(lhs.shape)
    d_kernel = jnp.dot(lhs.reshape(-1, c).T, d_tap, precision=precision)  # [C, (k^3, O)]
    d_rhs = d_kernel.reshape(c, kx, ky, kz, o).transpose(1, 2, 3, 0, 4)
    return d_lhs.astype(lhs.dtype), d_rhs.astype(rhs.dtype)


_output_products.defvjp(_output_products_fwd, _output_products_bwd)


def _use_output_products(rhs_shape) -> bool:
    return rhs_shape[3] >= OUTPUT_PRODUCTS_MIN_RATIO * rhs_shape[4]


def _use_winograd(lhs, rhs, pads, preferred_element_type) -> bool:
    return (winograd.applies(rhs.shape, pads) and lhs.dtype == rhs.dtype == jnp.float32
            and preferred_element_type in (None, jnp.float32)
            and min(rhs.shape[3], rhs.shape[4]) >= WINOGRAD_MIN_CHANNELS
            and math.prod(lhs.shape[1:4]) >= WINOGRAD_MIN_VOXELS
            and (not _use_output_products(rhs.shape)
                 or rhs.shape[3] >= WINOGRAD_THIN_MIN_IN))


def _use_kernel_grad_products(rhs_shape) -> bool:
    kx, ky, kz, _, o = rhs_shape
    return o >= KERNEL_GRAD_MIN_OUT or kx * ky * kz >= KERNEL_GRAD_MIN_TAPS


def _kernel_grad_products(lhs, g, rhs_shape, pads):
    """dL/dW of the stride-1 conv as ky*kz products of [N, kx*C]^T [N, O].

    Args:
      lhs: [B, X, Y, Z, C] conv input; g: [B, X', Y', Z', O] output gradient.

    Returns:
      [kx, ky, kz, C, O].
    """
    kx, ky, kz, c, o = rhs_shape
    _, x_out, y_out, z_out, _ = g.shape
    cols = _x_taps(jnp.pad(lhs, ((0, 0), *pads, (0, 0))), kx, x_out)
    rows_g = g.reshape(-1, o)  # [N, O]
    blocks = [jnp.dot(cols[:, :, j:j + y_out, k:k + z_out].reshape(-1, kx * c).T, rows_g)
              for j in range(ky) for k in range(kz)]  # each [kx*C, O]
    return jnp.stack(blocks).reshape(ky, kz, kx, c, o).transpose(2, 0, 1, 3, 4)


@functools.partial(jax.custom_vjp, nondiff_argnums=(2, 3, 4))
def _conv(lhs, rhs, pads, precision, preferred_element_type):
    return _unfold_conv(lhs, rhs, pads, precision, preferred_element_type)


def _conv_fwd(lhs, rhs, pads, precision, preferred_element_type):
    return _unfold_conv(lhs, rhs, pads, precision, preferred_element_type), (lhs, rhs)


def _conv_bwd(pads, precision, preferred_element_type, residuals, g):
    lhs, rhs = residuals
    forward = functools.partial(_unfold_conv, pads=pads, precision=precision,
                                preferred_element_type=preferred_element_type)
    d_lhs, = jax.vjp(lambda l: forward(l, rhs), lhs)[1](g)
    if _use_kernel_grad_products(rhs.shape):
        d_rhs = _kernel_grad_products(lhs, g.astype(lhs.dtype), rhs.shape, pads)
    else:
        d_rhs, = jax.vjp(lambda w: forward(lhs, w), rhs)[1](g)
    return d_lhs.astype(lhs.dtype), d_rhs.astype(rhs.dtype)


_conv.defvjp(_conv_fwd, _conv_bwd)


def conv_general_dilated(lhs, rhs, window_strides, padding, lhs_dilation=None,
                         rhs_dilation=None, dimension_numbers=None, feature_group_count=1,
                         batch_group_count=1, precision=None, preferred_element_type=None,
                         *, custom_backward: bool = True, point_groups: int = 1,
                         winograd_kernel=None):
    """``lax.conv_general_dilated`` with the NDHWC stride-1 case run as an unfolded 2D
    conv (and, with ``custom_backward``, the module doc's backward), on the backends of
    ``REWRITE_BACKENDS`` (elsewhere: ``lax.conv_general_dilated`` itself).

    Note: B batch, X Y Z spatial, C input and O output channels.

    Args: as ``lax.conv_general_dilated``; the fast path needs lhs [B, X, Y, Z, C], rhs
      [kx, ky, kz, C, O], unit strides and dilations, one group.
      custom_backward: the hand-written VJP (reverse mode only); False keeps autodiff's.
      point_groups: ``winograd.conv3x3``'s, for the convs that take Winograd's path.
      winograd_kernel: None, or for a conv that takes Winograd's path (``winograd_tiles``
        not None) ``winograd.kernel_transform(rhs, tiles)`` computed earlier, used in
        place of ``rhs``'s in the forward pass (derivatives stay those of ``rhs``).

    Returns:
      [B, X', Y', Z', O], identical in layout and (up to summation order) in value to
      ``lax.conv_general_dilated``.
    """
    pads = fft_pads(lhs, rhs, window_strides, padding, lhs_dilation, rhs_dilation,
                    dimension_numbers, feature_group_count, batch_group_count,
                    preferred_element_type)
    winograd_case = custom_backward and _runs_winograd(
        lhs, rhs, window_strides, padding, lhs_dilation, rhs_dilation, dimension_numbers,
        feature_group_count, batch_group_count, preferred_element_type)
    if winograd_kernel is not None and not winograd_case:
        raise ValueError("conv_general_dilated (vtp_jax/ops/conv3d.py): winograd_kernel "
                         "was given for a convolution that does not run as Winograd "
                         f"(lhs {lhs.shape}, rhs {rhs.shape}); see winograd_tiles")
    if pads is not None:
        return fft_conv.conv3d_fft(lhs, rhs, pads)
    if winograd_case:  # _runs_winograd has checked the backend and the fast case
        return winograd.conv3x3(lhs, rhs, winograd.tiles_for(lhs.shape, WINOGRAD_TILE4_MAX_PAD),
                                point_groups, winograd_kernel)
    if not (rewrites_apply() and _fast_case(lhs, rhs, window_strides, lhs_dilation,
                                            rhs_dilation, dimension_numbers,
                                            feature_group_count, batch_group_count)):
        return lax.conv_general_dilated(
            lhs, rhs, window_strides, padding, lhs_dilation=lhs_dilation,
            rhs_dilation=rhs_dilation, dimension_numbers=dimension_numbers,
            feature_group_count=feature_group_count, batch_group_count=batch_group_count,
            precision=precision, preferred_element_type=preferred_element_type)
    pads = _pads(lhs, rhs, padding)
    products = _use_output_products(rhs.shape)
    if custom_backward:
        fn = _output_products if products else _conv
    else:
        fn = _output_products_conv if products else _unfold_conv
    return fn(lhs, rhs, pads, precision, preferred_element_type)


def fft_pads(lhs, rhs, window_strides, padding, lhs_dilation=None, rhs_dilation=None,
             dimension_numbers=None, feature_group_count=1, batch_group_count=1,
             preferred_element_type=None, *, matmul_dtype: str = "float32"):
    """The explicit pads if ``conv_general_dilated_in(matmul_dtype)`` runs this
    convolution through the FFT (``vtp_jax.ops.fft_conv``), else None: where a kernel
    spectrum can be cached."""
    case = (lhs, rhs, window_strides, lhs_dilation, rhs_dilation, dimension_numbers,
            feature_group_count, batch_group_count)
    if not (rewrites_apply() and _fast_case(*case)) or _takes_matmuls(*case, matmul_dtype):
        return None
    pads = _pads(lhs, rhs, padding)
    return pads if _use_fft(lhs, rhs, pads, preferred_element_type) else None


def winograd_tiles(lhs, rhs, window_strides, padding, lhs_dilation=None,
                   rhs_dilation=None, dimension_numbers=None, feature_group_count=1,
                   batch_group_count=1, preferred_element_type=None, *,
                   matmul_dtype: str = "float32"):
    """The (x, y, z) tiles if ``conv_general_dilated_in(matmul_dtype)`` runs this
    convolution in the Winograd domain (``vtp_jax.ops.winograd``), else None: where a
    transformed kernel can be cached (``winograd.kernel_transform``)."""
    case = (lhs, rhs, window_strides, lhs_dilation, rhs_dilation, dimension_numbers,
            feature_group_count, batch_group_count)
    if not _runs_winograd(*case[:3], padding, *case[3:], preferred_element_type):
        return None
    if _takes_matmuls(*case, matmul_dtype):
        return None
    return winograd.tiles_for(lhs.shape, WINOGRAD_TILE4_MAX_PAD)


def convolves_parts_apart(parts, rhs, padding="SAME", *, matmul_dtype: str = "float32"
                          ) -> bool:
    """Whether the 'SAME'-style conv of the channel concatenation of ``parts`` (each [B,
    X, Y, Z, C_i]) with ``rhs`` [kx, ky, kz, sum C_i, O] runs as one conv per part over
    its slice of ``rhs``, summed, instead of on the concatenated copy.

    Where every part's own conv runs in the Winograd domain and the output is thin (the
    VTP decoder's [conv | transformer] -> J), the two forms do the same transforms and
    products: a Winograd product sums over the input channels, and the transforms work
    channel by channel. Apart, the concatenation's copy goes (the paper decoder's 512
    channels at 32^3, 19 ms of a ~960 ms head forward) at the cost of one more thin
    output transform and an O-channel sum: paper head forward 1.030-1.036x, train step
    1.030-1.042x on the 2-core AMD EPYC Zen 4 (benchmarks/RESULTS.md, session 24). A part too thin
    for the Winograd domain would run as output products instead, which lost (train
    0.74x at cpu-small, session 20): then the parts are concatenated.
    """
    if len(parts) < 2 or not _use_output_products(rhs.shape):
        return False
    return all(
        winograd_tiles(part, kernel, (1, 1, 1), padding,
                       dimension_numbers=("NDHWC", "DHWIO", "NDHWC"),
                       matmul_dtype=matmul_dtype) is not None
        for part, kernel in zip(parts, part_kernels(parts, rhs)))


def part_kernels(parts, rhs) -> list:
    """``rhs`` [kx, ky, kz, sum C_i, O] cut along its input channels into one kernel
    [kx, ky, kz, C_i, O] per part [B, X, Y, Z, C_i], in order.

    Raises:
      ValueError: the parts' channels do not add up to the kernel's inputs.
    """
    total = sum(part.shape[-1] for part in parts)
    if total != rhs.shape[3]:
        raise ValueError(f"part_kernels (vtp_jax/ops/conv3d.py): the parts have "
                         f"{total} channels in all, the kernel {rhs.shape[3]} inputs")
    kernels, lo = [], 0
    for part in parts:
        kernels.append(rhs[:, :, :, lo:lo + part.shape[-1]])
        lo += part.shape[-1]
    return kernels


def _runs_winograd(lhs, rhs, window_strides, padding, lhs_dilation, rhs_dilation,
                   dimension_numbers, feature_group_count, batch_group_count,
                   preferred_element_type) -> bool:
    """Whether ``conv_general_dilated`` (custom backward) runs as ``winograd.conv3x3``."""
    if not (rewrites_apply() and _fast_case(lhs, rhs, window_strides, lhs_dilation,
                                            rhs_dilation, dimension_numbers,
                                            feature_group_count, batch_group_count)):
        return False
    pads = _pads(lhs, rhs, padding)
    return (not _use_fft(lhs, rhs, pads, preferred_element_type)
            and _use_winograd(lhs, rhs, pads, preferred_element_type))


conv_general_dilated_autodiff = functools.partial(conv_general_dilated,
                                                  custom_backward=False)


def conv_transpose_2x(x, kernel):
    """Transposed 3D conv with kernel 2, stride 2, 'VALID' (V2V's upsampling) as one
    einsum: every input voxel writes its own 2x2x2 output block, so there is no overlap
    and no dilated convolution to run (XLA's CPU path for that is slow).

    Equals ``flax.linen.ConvTranspose(O, (2, 2, 2), strides=(2, 2, 2), padding="VALID")``
    (whose kernel is applied flipped) without the bias.

    Args:
      x: [B, X, Y, Z, C].
      kernel: [2, 2, 2, C, O] (flax ``ConvTranspose`` layout).

    Returns:
      [B, 2X, 2Y, 2Z, O].
    """
    y = jnp.einsum("bxyzc,ijkco->bxiyjzko", x, kernel[::-1, ::-1, ::-1])  # [B,X,2,Y,2,Z,2,O]
    b, nx, _, ny, _, nz, _, o = y.shape
    return y.reshape(b, 2 * nx, 2 * ny, 2 * nz, o)


def conv3d_matmuls(lhs, rhs, padding="SAME", *, dtype: str = "bfloat16"):
    """Stride-1 3D convolution as k matrix products through ``mixed_matmul.matmul``.

    Why: XLA's CPU convolutions run in float32 only (a bfloat16 conv is no faster), while
    its bfloat16 matmuls with float32 sums use AMX at ~4x the float32 rate. Unfolding the
    y and z taps into channels, ``[B, X+2p, Y, Z, ky*kz*C]``, leaves the x taps: the conv
    is then ``sum_i u[:, i:i+X] @ W[i]`` over kx products of [B*X*Y*Z, ky*kz*C] x
    [ky*kz*C, O]. Backward: autodiff of the unfold (slices, pads, adds in float32) and
    the custom VJP of ``matmul`` for the products. The unfold buffer is ky*kz times the
    input (float32), the price of the faster products.

    Note: B batch, X Y Z spatial, C input and O output channels.

    Args:
      lhs: [B, X, Y, Z, C].
      rhs: [kx, ky, kz, C, O] (DHWIO, as ``flax.linen.Conv``).
      padding: "SAME", "VALID" or ((lo, hi),) * 3.
      dtype: "bfloat16" or "float32" for the products (``mixed_matmul.MATMUL_DTYPES``).

    Returns:
      [B, X', Y', Z', O] float32.
    """
    b, x, y, z, c = lhs.shape
    kx, ky, kz, c_in, o = rhs.shape
    if c_in != c:
        raise ValueError(f"conv3d_matmuls (vtp_jax/ops/conv3d.py): rhs [kx, ky, kz, C, O] must "
                         f"have C = {c} (lhs channels), got rhs {rhs.shape}")
    padding = _pads(lhs, rhs, padding)
    padded = jnp.pad(lhs, ((0, 0), *padding, (0, 0)))
    x_out, y_out, z_out = _out_extent(lhs, rhs, padding)
    # (ky, kz, C) channel order to match rhs[i].reshape(ky * kz * C, O)
    unfolded = jnp.concatenate([padded[:, :, j:j + y_out, l:l + z_out]
                                for j in range(ky) for l in range(kz)], axis=-1)
    out = None
    for i in range(kx):
        rows = unfolded[:, i:i + x_out].reshape(-1, ky * kz * c)  # [B*X'*Y'*Z', ky*kz*C]
        term = matmul(rows, rhs[i].reshape(ky * kz * c, o), dtype=dtype)
        out = term if out is None else out + term
    return out.reshape(b, x_out, y_out, z_out, o)


# Below this many input and output channels the unfold costs more than the bfloat16
# products save (one core, fwd + bwd: 128 -> 256 at 30^3 2983 -> 1506 ms, but 512 -> 17
# 1765 -> 3246 ms and 32 -> 64 at 5 x 16^3 114 -> 100 ms with a 2x slower forward).
MATMUL_MIN_CHANNELS = 128


def _takes_matmuls(lhs, rhs, window_strides, lhs_dilation, rhs_dilation, dimension_numbers,
                   feature_group_count, batch_group_count, dtype: str) -> bool:
    """Whether ``conv_general_dilated_in(dtype)`` runs the conv as ``conv3d_matmuls``."""
    return (dtype != "float32"
            and _fast_case(lhs, rhs, window_strides, lhs_dilation, rhs_dilation,
                           dimension_numbers, feature_group_count, batch_group_count)
            and min(rhs.shape[3], rhs.shape[4]) >= MATMUL_MIN_CHANNELS)


@functools.cache
def conv_general_dilated_in(dtype: str, point_groups: int = 1):
    """A ``conv_general_dilated`` for ``flax.linen.Conv``: ``conv_general_dilated``
    (float32) or, for "bfloat16", ``conv3d_matmuls`` on the NDHWC stride-1 case with at
    least ``MATMUL_MIN_CHANNELS`` input and output channels (float32 otherwise), with
    ``point_groups`` for the Winograd convs (``winograd.conv3x3``)."""
    if dtype == "float32":
        if point_groups == 1:
            return conv_general_dilated
        return functools.partial(conv_general_dilated, point_groups=point_groups)

    def conv(lhs, rhs, window_strides, padding, lhs_dilation=None, rhs_dilation=None,
             dimension_numbers=None, feature_group_count=1, batch_group_count=1,
             precision=None, preferred_element_type=None):
        if not _takes_matmuls(lhs, rhs, window_strides, lhs_dilation, rhs_dilation,
                              dimension_numbers, feature_group_count, batch_group_count,
                              dtype):
            return conv_general_dilated(
                lhs, rhs, window_strides, padding, lhs_dilation, rhs_dilation,
                dimension_numbers, feature_group_count, batch_group_count, precision,
                preferred_element_type, point_groups=point_groups)
        return conv3d_matmuls(lhs, rhs, padding, dtype=dtype)

    return conv
