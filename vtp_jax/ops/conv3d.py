"""3D convolution as a z-unfold plus a 2D convolution (a drop-in for
``lax.conv_general_dilated``).

Why: on CPU, XLA's 3D convolution path runs the small-channel convolutions of
V2V and the VTP head at a few GFLOP/s (a k7, 17 -> 16 conv on an 80x80x20 grid took
~2.6 s, about 10x slower than the same FLOPs as a 2D conv). Unfolding the z taps
into channels, ``[B, X, Y, Z, C] -> [B*Z, X, Y, kz*C]``, turns the 3D conv into one 2D
conv with a ``[kx, ky, kz*C, O]`` kernel, which XLA runs far faster (3-14x forward and
backward in ``benchmarks/RESULTS.md``), at the cost of a kz-times larger input
buffer. The result is the same convolution (same kernel layout and values): only
the order of the floating-point sums differs.

Only the case the models use is rewritten (NDHWC / DHWIO, stride 1, no dilation,
one feature group); anything else falls through to ``lax.conv_general_dilated``.
"""

import jax.numpy as jnp
from jax import lax

from vtp_jax.ops.mixed_matmul import matmul


_NDHWC = lax.ConvDimensionNumbers(lhs_spec=(0, 4, 1, 2, 3), rhs_spec=(4, 3, 0, 1, 2),
                                  out_spec=(0, 4, 1, 2, 3))


def _is_ndhwc(dimension_numbers) -> bool:
    if dimension_numbers is None:
        return False
    if isinstance(dimension_numbers, lax.ConvDimensionNumbers):
        return tuple(map(tuple, dimension_numbers)) == tuple(map(tuple, _NDHWC))
    return tuple(dimension_numbers) == ("NDHWC", "DHWIO", "NDHWC")


def _ones(values) -> bool:
    return values is None or all(v == 1 for v in values)


def conv_general_dilated(lhs, rhs, window_strides, padding, lhs_dilation=None,
                         rhs_dilation=None, dimension_numbers=None, feature_group_count=1,
                         batch_group_count=1, precision=None, preferred_element_type=None):
    """``lax.conv_general_dilated`` with the NDHWC stride-1 case run as z-unfold + 2D conv.

    Note: B batch, X Y Z spatial, C input and O output channels.

    Args: as ``lax.conv_general_dilated``; the fast path needs lhs [B, X, Y, Z, C], rhs
      [kx, ky, kz, C, O], unit strides and dilations, one group.

    Returns:
      [B, X', Y', Z', O], identical in layout and (up to summation order) in value to
      ``lax.conv_general_dilated``.
    """
    fast = (lhs.ndim == 5 and _is_ndhwc(dimension_numbers) and _ones(window_strides)
            and _ones(lhs_dilation) and _ones(rhs_dilation) and feature_group_count == 1
            and batch_group_count == 1)
    if not fast:
        return lax.conv_general_dilated(
            lhs, rhs, window_strides, padding, lhs_dilation=lhs_dilation,
            rhs_dilation=rhs_dilation, dimension_numbers=dimension_numbers,
            feature_group_count=feature_group_count, batch_group_count=batch_group_count,
            precision=precision, preferred_element_type=preferred_element_type)
    b, x, y, z, c = lhs.shape
    kx, ky, kz, _, o = rhs.shape
    if isinstance(padding, str):
        padding = lax.padtype_to_pads((x, y, z), (kx, ky, kz), (1, 1, 1), padding)
    (px, py, (z_lo, z_hi)) = [tuple(p) for p in padding]
    padded = jnp.pad(lhs, ((0, 0), (0, 0), (0, 0), (z_lo, z_hi), (0, 0)))
    z_out = z + z_lo + z_hi - kz + 1
    # Tap i of the z window, concatenated on channels in (kz, C) order to match
    # rhs.reshape(kx, ky, kz * C, O).
    cols = jnp.concatenate([padded[:, :, :, i:i + z_out] for i in range(kz)], axis=-1)
    cols = cols.transpose(0, 3, 1, 2, 4).reshape(b * z_out, x, y, kz * c)  # [B*Z', X, Y, kz*C]
    out = lax.conv_general_dilated(
        cols, rhs.reshape(kx, ky, kz * c, o), (1, 1), (px, py),
        dimension_numbers=("NHWC", "HWIO", "NHWC"), precision=precision,
        preferred_element_type=preferred_element_type)  # [B*Z', X', Y', O]
    x_out, y_out = out.shape[1], out.shape[2]
    return out.reshape(b, z_out, x_out, y_out, o).transpose(0, 2, 3, 1, 4)  # [B, X', Y', Z', O]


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
    if isinstance(padding, str):
        padding = lax.padtype_to_pads((x, y, z), (kx, ky, kz), (1, 1, 1), padding)
    padding = [tuple(p) for p in padding]
    padded = jnp.pad(lhs, ((0, 0), *padding, (0, 0)))
    x_out, y_out, z_out = (n + lo + hi - k + 1 for n, (lo, hi), k in
                           zip((x, y, z), padding, (kx, ky, kz)))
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


def conv_general_dilated_in(dtype: str):
    """A ``conv_general_dilated`` for ``flax.linen.Conv``: ``conv_general_dilated``
    (float32) or, for "bfloat16", ``conv3d_matmuls`` on the NDHWC stride-1 case with at
    least ``MATMUL_MIN_CHANNELS`` input and output channels (float32 otherwise)."""
    if dtype == "float32":
        return conv_general_dilated

    def conv(lhs, rhs, window_strides, padding, lhs_dilation=None, rhs_dilation=None,
             dimension_numbers=None, feature_group_count=1, batch_group_count=1,
             precision=None, preferred_element_type=None):
        if not (lhs.ndim == 5 and _is_ndhwc(dimension_numbers) and _ones(window_strides)
                and _ones(lhs_dilation) and _ones(rhs_dilation) and feature_group_count == 1
                and batch_group_count == 1 and rhs.ndim == 5
                and min(rhs.shape[3], rhs.shape[4]) >= MATMUL_MIN_CHANNELS):
            return conv_general_dilated(
                lhs, rhs, window_strides, padding, lhs_dilation, rhs_dilation,
                dimension_numbers, feature_group_count, batch_group_count, precision,
                preferred_element_type)
        return conv3d_matmuls(lhs, rhs, padding, dtype=dtype)

    return conv
