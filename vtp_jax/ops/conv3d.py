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
