"""3x3x3 stride-1 'same' convolution by Winograd's minimal filtering F(mx x my x mz,
3x3x3), with output tiles of m = 2 or 4 voxels, chosen per axis.

Why: a direct 3x3x3 conv costs 27 multiply-adds per output voxel and channel pair; in
the Winograd domain an m x m x m output tile needs one per point of its (m+2)^3 input
tile: F(2x2x2, 3x3x3) 64 per 8 outputs (8 per output, 3.4x fewer), F(4x4x4, 3x3x3) 216
per 64 (3.4 per output, 8x fewer). On CPU that turns the VTP conv branch's 128 -> 256
conv at 30^3 (42 % of the released head's FLOPs) and the V2V convs into smaller matrix
products (Lavin & Gray 2016, "Fast Algorithms for Convolutional Neural Networks"; the
3D form is the 1D transforms applied along x, y and z).

In 1D, for a length-(m+2) input tile d and a 3-tap kernel g, the m outputs of the
correlation y_i = sum_k g_k d_{i+k} are ``A^T [(G g) * (B^T d)]`` with the matrices of
``F2`` and ``F4``. In 3D, with V = B^T d B (per axis) the transformed input tile
[(m+2)^3, C] and U = G g G^T the transformed kernel [(m+2)^3, C, O], every tile
position is one matrix product M[a] = V[a] U[a] over the channels, and the output tile
is A^T M A.

Round-off (float32, random data, largest error relative to the largest output): F(2, 3)
~5e-7 (its matrices hold only 0, +-1 and +-1/2), F(4, 3) ~3e-5 (interpolation points 0,
+-1, +-2: entries up to 8 and 1/24). Which tile a volume gets is the caller's choice
(``vtp_jax.ops.conv3d``: 4 where tiling in 4s pads little, ``WINOGRAD_TILE4_MAX_PAD``).

Memory: the transformed tiles are (m+2)^3 / m^3 times the input and the output (8x for
m = 2, 3.4x for m = 4). Up to ``SLAB_BYTES`` of them the whole batch runs at once, in
x-slab groups computed apart where the volume has enough x-tiles (``x_groups``: XLA's
CPU runtime runs them on two cores); beyond, a ``lax.map`` runs one batch element (or
x-slab of one) at a time.

Backward (``custom_vjp``): the input gradient is the same Winograd conv of the output
gradient with the flipped, transposed kernel; the kernel gradient is also taken in the
Winograd domain, dU[a] = sum over tiles of V[a]^T dM[a] with dM = A g A^T (the
transposed output transform of the output gradient), accumulated slab by slab, then
dW = G^T dU G. Reverse mode at any order (the backward is itself differentiable), no
forward mode (use ``vtp_jax.ops.conv3d.conv_general_dilated_autodiff`` for ``jvp``).
"""

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jax import lax

from vtp_jax.ops import cpu_groups


class Transform(NamedTuple):
    """F(m, 3): B^T [m+2, m+2] (input), G [m+2, 3] (kernel), A^T [m, m+2] (output)."""

    tile: int  # m, outputs per tile and axis
    b_t: np.ndarray
    g: np.ndarray
    a_t: np.ndarray

    @property
    def size(self) -> int:
        """Input tile length, m + 2."""
        return self.tile + 2


F2 = Transform(
    2,
    np.array([[1, 0, -1, 0], [0, 1, 1, 0], [0, -1, 1, 0], [0, 1, 0, -1]], np.float32),
    np.array([[1, 0, 0], [0.5, 0.5, 0.5], [0.5, -0.5, 0.5], [0, 0, 1]], np.float32),
    np.array([[1, 1, 1, 0], [0, 1, -1, -1]], np.float32))
F4 = Transform(
    4,
    np.array([[4, 0, -5, 0, 1, 0], [0, -4, -4, 1, 1, 0], [0, 4, -4, -1, 1, 0],
              [0, -2, -1, 2, 1, 0], [0, 2, -1, -2, 1, 0], [0, 4, 0, -5, 0, 1]], np.float32),
    np.array([[1 / 4, 0, 0], [-1 / 6, -1 / 6, -1 / 6], [-1 / 6, 1 / 6, -1 / 6],
              [1 / 24, 1 / 12, 1 / 6], [1 / 24, -1 / 12, 1 / 6], [0, 0, 1]], np.float32),
    np.array([[1, 1, 1, 1, 1, 0], [0, 1, -1, 2, -2, 0], [0, 1, 1, 4, 4, 0],
              [0, 1, -1, 8, -8, 1]], np.float32))
TRANSFORMS = {2: F2, 4: F4}
# Bytes of transformed input plus products per item. Cache-sized slabs (1-64 MiB) ran
# slower than whole volumes on the 2-core AMD EPYC (F(2): 32 -> 32 at 80x80x20, fwd +
# bwd: 975 ms in 1 MiB slabs, 611 ms whole), so slabs only bound the memory of big
# batches.
SLAB_BYTES = 2 ** 30


def _combine(matrix: np.ndarray, parts):
    """``stack_r sum_p matrix[r, p] parts[p]``, written out as adds (no multiply for
    +-1, nothing for 0), which XLA fuses into one pass over the parts."""
    rows = []
    for weights in matrix:
        acc = None
        for part, w in zip(parts, weights.tolist()):
            if w == 0:
                continue
            term = part if w == 1 else -part if w == -1 else part * w
            acc = term if acc is None else acc + term
        rows.append(acc)
    return jnp.stack(rows)


def _input_transform(slab, fs):
    """B^T along x, y and z of a padded slab [N, mx tx + 2, my ty + 2, mz tz + 2, C] ->
    [ax, ay, az, N, tx, ty, tz, C] (a = m + 2 per axis, tile positions in x, y, z
    order); ``fs`` the (x, y, z) transforms."""
    # z first: each stack puts its new axis in front, so the axis to transform next is
    # always at position 3 and x ends up leading.
    for f in reversed(fs):
        t = (slab.shape[3] - 2) // f.tile
        d = [lax.slice_in_dim(slab, p, p + f.tile * (t - 1) + 1, stride=f.tile, axis=3)
             for p in range(f.size)]
        slab = _combine(f.b_t, d)
    return slab


def _along_leading_axes(m, matrices):
    """``matrices`` (x, y, z) applied along the three leading axes of ``m``."""
    for axis, matrix in enumerate(matrices):
        m = jnp.moveaxis(m, axis, 0)
        m = jnp.moveaxis(_combine(matrix, [m[i] for i in range(m.shape[0])]), 0, axis)
    return m


def _points(fs) -> int:
    return int(np.prod([f.size for f in fs]))


def _kernel_transform(rhs, fs):
    """U = G g G^T per axis: [3, 3, 3, C, O] -> [ax ay az, C, O] (x, y, z order)."""
    # Written out as adds of the 3 taps (``_combine``): as an einsum, XLA ran these as
    # matrix products with 6 columns, 2.8 ms for a 128 -> 17 kernel on the 2-core EPYC.
    u = _along_leading_axes(rhs, [f.g for f in fs])
    return u.reshape(_points(fs), *rhs.shape[3:])


class _Plan(NamedTuple):
    """How a volume is cut into items: ``per_item`` batch elements times ``sx`` x-tiles
    each (``ty``, ``tz`` tiles in y and z); ``starts`` [items, 2] (batch, x) offsets
    into the padded input; ``fs`` the (x, y, z) transforms."""

    fs: tuple
    per_item: int
    sx: int
    ty: int
    tz: int
    slabs: int
    starts: np.ndarray

    @property
    def extent(self) -> tuple[int, int, int]:
        """The tiled (X, Y, Z)."""
        mx, my, mz = (f.tile for f in self.fs)
        return mx * self.sx * self.slabs, my * self.ty, mz * self.tz


def _plan(shape, channels: int, itemsize: int, fs) -> _Plan:
    """The items of a [B, X, Y, Z, .] volume whose transformed tiles (input plus output,
    ``channels`` in all, ``itemsize`` bytes each) must fit ``SLAB_BYTES``: the whole
    batch at once if it fits, else one batch element at a time, in x-slabs if one
    element does not fit."""
    b = shape[0]
    tx, ty, tz = (-(-n // f.tile) for n, f in zip(shape[1:4], fs))
    per_x_tile = _points(fs) * ty * tz * channels * itemsize
    if b * tx * per_x_tile <= SLAB_BYTES:
        return _Plan(fs, b, tx, ty, tz, 1, np.zeros((1, 2), np.int32))
    slabs = min(tx, max(1, -(-tx * per_x_tile // SLAB_BYTES)))
    sx = -(-tx // slabs)
    starts = np.array([(i, fs[0].tile * sx * s) for i in range(b) for s in range(slabs)],
                      np.int32)
    return _Plan(fs, 1, sx, ty, tz, slabs, starts)


def _pad(t, plan: _Plan, lo: int):
    """Zero-pads [B, X, Y, Z, .] to the plan's tiled extent (+ ``lo`` voxels each side)."""
    return jnp.pad(t, ((0, 0), *((lo, lo + e - n) for e, n in zip(plan.extent, t.shape[1:4])),
                       (0, 0)))


def _item(t, plan: _Plan, start, halo: int):
    """The [per_item, mx sx + 2 halo, Y_t, Z_t, .] block of a padded volume at ``start``
    (an item of a multi-item plan, inside its ``lax.map``)."""
    size = (plan.per_item, plan.fs[0].tile * plan.sx + 2 * halo) + t.shape[2:]
    zero = jnp.zeros((), start.dtype)  # index dtypes must agree (int64 under x64)
    return lax.dynamic_slice(t, (start[0], start[1], zero, zero, zero), size)


def _x_tiles(t, plan: _Plan, start: int, stop: int, halo: int):
    """x-tiles [start, stop) of a one-item plan's padded volume, with ``halo`` voxels of
    context each side (the static counterpart of ``_item``, for ``x_groups``)."""
    mx = plan.fs[0].tile
    return lax.slice_in_dim(t, mx * start, mx * stop + 2 * halo, axis=1)


# Groups of x-tiles whose transforms and products run apart (``x_groups``), at most, and
# the fewest tiles a group may hold.
MAX_X_GROUPS = 16
MIN_GROUP_TILES = 32
# The kernel gradient computes dU^T (see ``_kernel_grad``) where the output channels are
# at most 1 / THIN_KERNEL_GRAD_RATIO of the input channels.
THIN_KERNEL_GRAD_RATIO = 4


def x_groups(plan: _Plan) -> list[tuple[int, int]]:
    """[start, stop) x-tile ranges of a one-item plan, each transformed and multiplied on
    its own so that XLA's CPU runtime runs them on two cores (``vtp_jax.ops.cpu_groups``):
    the CPN's V2V (k3 front) at 80x80x20 424 -> 325 ms forward, 1697 -> 1552 ms for its
    gradient (benchmarks/RESULTS.md, session 11). Only where there are enough x-tiles
    for the groups to run concurrently; 8 groups at 30^3, which run one after the other,
    took 1.5x the time of one."""
    tiles_per_x = plan.per_item * plan.ty * plan.tz
    groups = min(MAX_X_GROUPS, plan.sx, plan.sx * tiles_per_x // MIN_GROUP_TILES)
    if len(plan.starts) != 1 or groups < cpu_groups.MIN_PARALLEL_GROUPS:
        return [(0, plan.sx)]
    return cpu_groups.group_ranges(plan.sx, groups)


def _point_products(v, u, groups: int):
    """The per-point products [points, tiles, C] x [points, C, O] -> [points, tiles, O],
    in ``groups`` independent groups of points if that is enough groups to run
    concurrently (``vtp_jax.ops.cpu_groups``), else as one batched dot."""
    dims = (((2,), (1,)), ((0,), (0,)))
    if groups < cpu_groups.MIN_PARALLEL_GROUPS:
        return lax.dot_general(v, u, dims)
    return jnp.concatenate([lax.dot_general(v[a:e], u[a:e], dims)
                            for a, e in cpu_groups.group_ranges(v.shape[0], groups)])


def _forward(lhs, rhs, fs, point_groups: int, u=None):
    b, x, y, z, _ = lhs.shape
    o = rhs.shape[-1]
    plan = _plan(lhs.shape, lhs.shape[-1] + o, lhs.dtype.itemsize, fs)
    padded = _pad(lhs, plan, 1)
    (mx, my, mz), sizes = (f.tile for f in fs), tuple(f.size for f in fs)
    # [points, C, O]
    u = _kernel_transform(rhs, fs) if u is None else u.reshape(_points(fs), *rhs.shape[3:])

    # Point groups only where nothing else splits the work: one item in one x-group.
    slabs = x_groups(plan)
    groups = point_groups if len(plan.starts) == 1 and len(slabs) == 1 else 1

    def one(block, n, sx):
        v = _input_transform(block, fs).reshape(_points(fs), -1, lhs.shape[-1])
        prod = _point_products(v, u, groups)  # [points, tiles, O]
        prod = prod.reshape(*sizes, n, sx, plan.ty, plan.tz, o)
        out = _along_leading_axes(prod, [f.a_t for f in fs])  # [mx, my, mz, n, sx, ty, tz, O]
        out = out.transpose(3, 4, 0, 5, 1, 6, 2, 7)  # [n, sx, mx, ty, my, tz, mz, O]
        return out.reshape(n, mx * sx, my * plan.ty, mz * plan.tz, o)

    if len(plan.starts) == 1:
        out = jnp.concatenate(
            [one(_x_tiles(padded, plan, a, e, 1), plan.per_item, e - a)
             for a, e in slabs], axis=1)
    else:
        out = lax.map(lambda start: one(_item(padded, plan, start, 1), plan.per_item, plan.sx),
                      plan.starts)  # [items, 1, mx sx, my ty, mz tz, O]
    return out.reshape(b, *plan.extent, o)[:, :x, :y, :z]


def _kernel_grad(lhs, g, rhs_shape, fs):
    """dL/dW [3, 3, 3, C, O] in the Winograd domain, item by item (see the module doc)."""
    c, o = rhs_shape[3:]
    plan = _plan(lhs.shape, c + o, lhs.dtype.itemsize, fs)
    padded = _pad(lhs, plan, 1)
    (mx, my, mz), sizes = (f.tile for f in fs), tuple(f.size for f in fs)
    g_tiled = _pad(g, plan, 0)  # zero on the cropped voxels
    # Per point the product contracts the tiles, the middle axis of both operands; XLA's
    # CPU dot runs it fastest with the wider channel axis last in its output, so for
    # thin outputs (the decoders' 128 / 512 -> 17) it computes dU^T [points, O, C]:
    # 12.6 against 27.1 ms for [216, 512 tiles, 128 -> 17], 45 against 113 ms for
    # 512 -> 17 on the 2-core AMD EPYC Zen 4 (benchmarks/RESULTS.md, session 17).
    thin_out = o * THIN_KERNEL_GRAD_RATIO <= c
    shape = (c, o) if not thin_out else (o, c)

    def one(v_block, g_block, n, sx):
        v = _input_transform(v_block, fs).reshape(_points(fs), -1, c)
        gs = g_block.reshape(n, sx, mx, plan.ty, my, plan.tz, mz, o)
        gs = gs.transpose(2, 4, 6, 0, 1, 3, 5, 7)  # [mx, my, mz, n, sx, ty, tz, O]
        dm = _along_leading_axes(gs, [f.a_t.T for f in fs]).reshape(_points(fs), -1, o)
        if thin_out:
            return lax.dot_general(dm, v, (((1,), (1,)), ((0,), (0,))))  # [points, O, C]
        return lax.dot_general(v, dm, (((1,), (1,)), ((0,), (0,))))  # [points, C, O]

    if len(plan.starts) == 1:
        d_u = sum(one(_x_tiles(padded, plan, a, e, 1), _x_tiles(g_tiled, plan, a, e, 0),
                      plan.per_item, e - a)
                  for a, e in x_groups(plan))
    else:
        def step(acc, start):
            return acc + one(_item(padded, plan, start, 1), _item(g_tiled, plan, start, 0),
                             plan.per_item, plan.sx), None

        d_u, _ = lax.scan(step, jnp.zeros((_points(fs), *shape), lhs.dtype), plan.starts)
    d_w = _along_leading_axes(d_u.reshape(*sizes, *shape), [f.g.T for f in fs])  # G^T dU G
    return jnp.swapaxes(d_w, 3, 4) if thin_out else d_w


def _transforms(tiles) -> tuple:
    """The (x, y, z) transforms of ``tiles`` (an int for all three axes, or three)."""
    tiles = (tiles,) * 3 if isinstance(tiles, int) else tuple(tiles)
    if len(tiles) != 3 or any(t not in TRANSFORMS for t in tiles):
        raise ValueError(f"winograd.conv3x3 (vtp_jax/ops/winograd.py): tiles must be one "
                         f"of {sorted(TRANSFORMS)} outputs per axis, for all three axes or "
                         f"each of x, y, z, got {tiles!r}")
    return tuple(TRANSFORMS[t] for t in tiles)


def kernel_transform(rhs, tiles=2):
    """The transformed kernel U [mx + 2, my + 2, mz + 2, C, O] that ``conv3x3(lhs, rhs,
    tiles)`` multiplies with its transformed input tiles, for a [3, 3, 3, C, O] kernel.

    It depends on the kernel and the tiles alone, so inference over many inputs can
    compute it once and pass it to ``conv3x3`` (``vtp_jax.models.kernel_cache``): per
    call it is ~8x the kernel's floats written (100 MB and ~16 ms for the CPN's 16 convs
    on the 2-core AMD EPYC Zen 4). Its shape names the tile of each axis, so a transform
    made for other tiles is refused rather than used."""
    fs = _transforms(tiles)
    return _kernel_transform(rhs, fs).reshape(*(f.size for f in fs), *rhs.shape[3:])


@functools.partial(jax.custom_vjp, nondiff_argnums=(2, 3))
def conv3x3(lhs, rhs, tiles=2, point_groups=1, u=None):
    """Stride-1 3D convolution with a 3x3x3 kernel and one voxel of zero padding per
    side ('SAME'), by Winograd F(mx x my x mz, 3x3x3).

    Note: B batch, X Y Z spatial, C input and O output channels.

    Args:
      lhs: [B, X, Y, Z, C] (any X, Y, Z >= 1).
      rhs: [3, 3, 3, C, O] (DHWIO, as ``flax.linen.Conv``).
      tiles: outputs per tile, 2 or 4 (``TRANSFORMS``), for all axes or a tuple per
        (x, y, z) axis; see the module doc for the round-off of each.
      point_groups: where the volume is one item with too few x-tiles for x-groups
        (``x_groups``), its per-point products run in this many independent groups of
        points (at least ``cpu_groups.MIN_PARALLEL_GROUPS``; fewer: one batched dot), so
        that XLA's CPU runtime puts them on two cores, here and in the input gradient.
        That pays where nothing else runs beside the conv (the CPN's V2V at 20x20x5, 128
        channels: 10.6 -> 9.0 ms forward on the 2-core AMD EPYC Zen 4), not in the VTP
        head, whose transformer branch keeps the second core busy (cpu-small train
        0.95x; benchmarks/RESULTS.md, sessions 17-18). Values are the same either way.
      u: None, or ``kernel_transform(rhs, tiles)`` computed earlier, used in place of
        ``rhs``'s in the forward pass. Derivatives are those of the convolution with
        ``rhs`` (u gets a zero cotangent), so gradients stay exact as long as u is the
        transform of ``rhs``. ValueError if its shape is not that transform's.

    Returns:
      [B, X, Y, Z, O]: ``lax.conv_general_dilated(lhs, rhs, (1, 1, 1), "SAME",
      dimension_numbers=("NDHWC", "DHWIO", "NDHWC"))`` up to round-off.
    """
    fs = _transforms(tiles)
    expected = (*(f.size for f in fs), *rhs.shape[3:])
    if u is not None and tuple(u.shape) != expected:
        raise ValueError(f"winograd.conv3x3 (vtp_jax/ops/winograd.py): u must be {expected} "
                         f"(kernel_transform(rhs, {tiles!r})) for rhs {tuple(rhs.shape)} and "
                         f"lhs {tuple(lhs.shape)}, got {tuple(u.shape)}: it was made for "
                         "another kernel or input extent")
    return _forward(lhs, rhs, fs, point_groups, u)


def _conv3x3_fwd(lhs, rhs, tiles, point_groups, u):
    return conv3x3(lhs, rhs, tiles, point_groups, u), (lhs, rhs, u)


def _conv3x3_bwd(tiles, point_groups, residuals, g):
    lhs, rhs, u = residuals
    g = g.astype(lhs.dtype)
    d_lhs = conv3x3(g, jnp.swapaxes(rhs[::-1, ::-1, ::-1], 3, 4), tiles, point_groups)
    d_rhs = _kernel_grad(lhs, g, rhs.shape, _transforms(tiles)).astype(rhs.dtype)
    # u is derived data (the kernel's transform): no cotangent of its own.
    return d_lhs, d_rhs, None if u is None else jnp.zeros_like(u)


conv3x3.defvjp(_conv3x3_fwd, _conv3x3_bwd)


def applies(rhs_shape, pads) -> bool:
    """True for the case ``conv3x3`` computes: a 3x3x3 kernel with 'SAME' padding."""
    return tuple(rhs_shape[:3]) == (3, 3, 3) and tuple(map(tuple, pads)) == ((1, 1),) * 3


def tiles_for(shape, max_pad: float) -> tuple[int, int, int]:
    """Per-axis tiles for a [B, X, Y, Z, .] volume: 4 where tiling that axis in 4s pads
    it to at most ``max_pad`` times its tiling in 2s, else 2."""
    return tuple(4 if -(-n // 4) * 4 <= max_pad * (-(-n // 2) * 2) else 2
                 for n in shape[1:4])
