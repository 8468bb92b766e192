"""3x3x3 stride-1 'same' convolution by Winograd's minimal filtering F(2x2x2, 3x3x3).

Why: a direct 3x3x3 conv costs 27 multiply-adds per output voxel and channel pair; in
the Winograd domain a 2x2x2 tile of 8 outputs needs 64 (one per point of its 4x4x4
input tile), 8 per output, 3.4x fewer.
On CPU that turns the VTP conv branch's 128 -> 256 conv at 30^3 (42 % of the released
head's FLOPs) and the V2V convs into smaller matrix products (Lavin & Gray 2016, "Fast
Algorithms for Convolutional Neural Networks"; the 3D form is the 1D transforms applied
along x, y and z).

In 1D, for a length-4 input tile d and a 3-tap kernel g, the two outputs of the
correlation y_i = sum_k g_k d_{i+k} are ``A^T [(G g) * (B^T d)]`` with the matrices
below. In 3D, with V = B^T d B (per axis) the transformed input tile [4, 4, 4, C] and
U = G g G^T the transformed kernel [4, 4, 4, C, O], every one of the 64 tile positions
is one matrix product M[a] = V[a] U[a] over the channels, and the output tile is
A^T M A. Round-off stays at the float32 level (~5e-7 relative to the largest output on
random data: F(2, 3)'s matrices hold only 0, +-1 and +-1/2).

Memory: the transformed tiles are 8x the input and 8x the output. Up to ``SLAB_BYTES``
of them the whole batch runs at once; beyond, a ``lax.map`` runs one batch element (or
x-slab of one) at a time.

Backward (``custom_vjp``): the input gradient is the same Winograd conv of the output
gradient with the flipped, transposed kernel; the kernel gradient is also taken in the
Winograd domain, dU[a] = sum over tiles of V[a]^T dM[a] with dM = A g A^T (the
transposed output transform of the output gradient), accumulated slab by slab, then
dW = G^T dU G. Reverse mode at any order (the backward is itself differentiable), no
forward mode (use ``vtp_jax.ops.conv3d.conv_general_dilated_autodiff`` for ``jvp``).
"""

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax


# F(2, 3): B^T (input), G (kernel), A^T (output). The input and output transforms are
# written out as adds in _input_transform / _output_transform; these are their matrices.
B_T = np.array([[1, 0, -1, 0], [0, 1, 1, 0], [0, -1, 1, 0], [0, 1, 0, -1]], np.float32)
G = np.array([[1, 0, 0], [0.5, 0.5, 0.5], [0.5, -0.5, 0.5], [0, 0, 1]], np.float32)
A_T = np.array([[1, 1, 1, 0], [0, 1, -1, -1]], np.float32)
TILE = 2  # outputs per tile and axis
# Bytes of transformed input plus products per item. Cache-sized slabs (1-64 MiB) ran
# slower than whole volumes on the 2-core AMD EPYC (32 -> 32 at 80x80x20, fwd + bwd:
# 975 ms in 1 MiB slabs, 611 ms whole), so slabs only bound the memory of big batches.
SLAB_BYTES = 2 ** 30


def _tiles(n: int) -> int:
    return -(-n // TILE)


def _input_transform(slab):
    """B^T along x, y and z of a padded slab [N, 2tx+2, 2ty+2, 2tz+2, C] -> [4, 4, 4,
    N, tx, ty, tz, C] (tile positions in x, y, z order)."""
    # z first: each stack puts its new axis in front, so the axis to transform next is
    # always at position 3 and x ends up leading.
    for _ in range(3):
        t = (slab.shape[3] - 2) // TILE
        d = [lax.slice_in_dim(slab, p, p + TILE * t - 1, stride=TILE, axis=3)
             for p in range(4)]
        slab = jnp.stack([d[0] - d[2], d[1] + d[2], d[2] - d[1], d[1] - d[3]])
    return slab


def _output_transform(m):
    """A^T along the three leading axes: [4, 4, 4, ...] -> [2, 2, 2, ...]."""
    for axis in range(3):
        m = jnp.moveaxis(m, axis, 0)
        m = jnp.moveaxis(jnp.stack([m[0] + m[1] + m[2], m[1] - m[2] - m[3]]), 0, axis)
    return m


def _output_transform_t(g):
    """The transpose of ``_output_transform``: [2, 2, 2, ...] -> [4, 4, 4, ...]."""
    for axis in range(3):
        g = jnp.moveaxis(g, axis, 0)
        g = jnp.moveaxis(jnp.stack([g[0], g[0] + g[1], g[0] - g[1], -g[1]]), 0, axis)
    return g


def _kernel_transform(rhs):
    """U = G g G^T per axis: [3, 3, 3, C, O] -> [64, C, O] (a, b, c in x, y, z order)."""
    g = jnp.asarray(G, rhs.dtype)
    u = jnp.einsum("ai,bj,ck,ijkCO->abcCO", g, g, g, rhs)
    return u.reshape(64, *rhs.shape[3:])


class _Plan(NamedTuple):
    """How a volume is cut into items: ``per_item`` batch elements times ``sx`` x-tiles
    each; ``starts`` [items, 2] (batch, x) offsets into the padded input."""

    per_item: int
    sx: int
    slabs: int
    starts: np.ndarray


def _plan(shape, channels: int) -> _Plan:
    """The items of a [B, X, Y, Z, .] volume whose transformed tiles (input plus output,
    ``channels`` in all) must fit ``SLAB_BYTES``: the whole batch at once if it fits,
    else one batch element at a time, in x-slabs if one element does not fit."""
    b, x, y, z = shape[:4]
    tx, ty, tz = (_tiles(n) for n in (x, y, z))
    per_x_tile = 64 * ty * tz * channels * 4
    if b * tx * per_x_tile <= SLAB_BYTES:
        return _Plan(b, tx, 1, np.zeros((1, 2), np.int32))
    slabs = min(tx, max(1, -(-tx * per_x_tile // SLAB_BYTES)))
    sx = -(-tx // slabs)
    starts = np.array([(i, TILE * sx * s) for i in range(b) for s in range(slabs)], np.int32)
    return _Plan(1, sx, slabs, starts)


def _pad(t, plan: _Plan, lo: int):
    """Zero-pads [B, X, Y, Z, .] to the plan's tiled extent (+ ``lo`` voxels each side)."""
    _, x, y, z, _ = t.shape
    ex, ey, ez = TILE * plan.sx * plan.slabs, TILE * _tiles(y), TILE * _tiles(z)
    return jnp.pad(t, ((0, 0), (lo, lo + ex - x), (lo, lo + ey - y), (lo, lo + ez - z),
                       (0, 0)))


def _item(t, plan: _Plan, start, halo: int):
    """The [per_item, 2 sx + 2 halo, Y_t, Z_t, .] block of a padded volume at ``start``."""
    size = (plan.per_item, TILE * plan.sx + 2 * halo) + t.shape[2:]
    if size == t.shape:  # the one item of a whole-batch plan
        return t
    zero = jnp.zeros((), start.dtype)  # index dtypes must agree (int64 under x64)
    return lax.dynamic_slice(t, (start[0], start[1], zero, zero, zero), size)


def _over_items(fn, plan: _Plan):
    """``fn(start)`` for every item, stacked: a loop only when there is more than one."""
    if len(plan.starts) == 1:
        return fn(jnp.asarray(plan.starts[0]))[None]
    return lax.map(fn, plan.starts)


def _forward(lhs, rhs):
    b, x, y, z, c = lhs.shape
    o = rhs.shape[-1]
    plan = _plan(lhs.shape, c + o)
    n, sx, ty, tz = plan.per_item, plan.sx, _tiles(y), _tiles(z)
    padded = _pad(lhs, plan, 1)
    u = _kernel_transform(rhs)  # [64, C, O]

    def one(start):
        v = _input_transform(_item(padded, plan, start, 1)).reshape(64, -1, c)
        m = lax.dot_general(v, u, (((2,), (1,)), ((0,), (0,))))  # [64, tiles, O]
        out = _output_transform(m.reshape(4, 4, 4, n, sx, ty, tz, o))  # [2, 2, 2, n, ..]
        out = out.transpose(3, 4, 0, 5, 1, 6, 2, 7)  # [n, sx, 2, ty, 2, tz, 2, O]
        return out.reshape(n, TILE * sx, TILE * ty, TILE * tz, o)

    out = _over_items(one, plan)  # [items, n, 2 sx, 2 ty, 2 tz, O]
    out = out.reshape(b, plan.slabs * TILE * sx, TILE * ty, TILE * tz, o)
    return out[:, :x, :y, :z]


def _kernel_grad(lhs, g, rhs_shape):
    """dL/dW [3, 3, 3, C, O] in the Winograd domain, item by item (see the module doc)."""
    b, x, y, z, c = lhs.shape
    o = rhs_shape[-1]
    plan = _plan(lhs.shape, c + o)
    n, sx, ty, tz = plan.per_item, plan.sx, _tiles(y), _tiles(z)
    padded = _pad(lhs, plan, 1)
    g_tiled = _pad(g, plan, 0)  # zero on the cropped voxels

    def one(start):
        v = _input_transform(_item(padded, plan, start, 1)).reshape(64, -1, c)
        gs = _item(g_tiled, plan, start, 0).reshape(n, sx, TILE, ty, TILE, tz, TILE, o)
        gs = gs.transpose(2, 4, 6, 0, 1, 3, 5, 7)  # [2, 2, 2, n, sx, ty, tz, O]
        dm = _output_transform_t(gs).reshape(64, -1, o)  # [64, tiles, O]
        return lax.dot_general(v, dm, (((1,), (1,)), ((0,), (0,))))  # [64, C, O]

    if len(plan.starts) == 1:
        d_u = one(jnp.asarray(plan.starts[0]))
    else:
        d_u, _ = lax.scan(lambda acc, s: (acc + one(s), None),
                          jnp.zeros((64, c, o), lhs.dtype), plan.starts)
    gm = jnp.asarray(G, lhs.dtype)
    return jnp.einsum("ai,bj,ck,abcCO->ijkCO", gm, gm, gm, d_u.reshape(4, 4, 4, c, o))


@jax.custom_vjp
def conv3x3(lhs, rhs):
    """Stride-1 3D convolution with a 3x3x3 kernel and one voxel of zero padding per
    side ('SAME'), by Winograd F(2x2x2, 3x3x3).

    Note: B batch, X Y Z spatial, C input and O output channels.

    Args:
      lhs: [B, X, Y, Z, C] (any X, Y, Z >= 1).
      rhs: [3, 3, 3, C, O] (DHWIO, as ``flax.linen.Conv``).

    Returns:
      [B, X, Y, Z, O]: ``lax.conv_general_dilated(lhs, rhs, (1, 1, 1), "SAME",
      dimension_numbers=("NDHWC", "DHWIO", "NDHWC"))`` up to float32 round-off.
    """
    return _forward(lhs, rhs)


def _conv3x3_fwd(lhs, rhs):
    return _forward(lhs, rhs), (lhs, rhs)


def _conv3x3_bwd(residuals, g):
    lhs, rhs = residuals
    g = g.astype(lhs.dtype)
    d_lhs = conv3x3(g, jnp.swapaxes(rhs[::-1, ::-1, ::-1], 3, 4))
    return d_lhs, _kernel_grad(lhs, g, rhs.shape).astype(rhs.dtype)


conv3x3.defvjp(_conv3x3_fwd, _conv3x3_bwd)


def applies(rhs_shape, pads) -> bool:
    """True for the case ``conv3x3`` computes: a 3x3x3 kernel with 'SAME' padding."""
    return tuple(rhs_shape[:3]) == (3, 3, 3) and tuple(map(tuple, pads)) == ((1, 1),) * 3
