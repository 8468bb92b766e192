"""Winograd F(m x m x m, 3x3x3) (m = 2, 4, and mixed per axis) equals
lax.conv_general_dilated ('SAME', 3x3x3): values and both gradients on odd and even
volumes, whole-batch, slab by slab, in x-groups and in point groups, under jit and vmap,
and check_grads to second order in float64."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax import lax
from jax.test_util import check_grads

from jaxpr_counts import count_primitive
from vtp_jax.ops import winograd


DN = ("NDHWC", "DHWIO", "NDHWC")


def _reference(x, w):
    return lax.conv_general_dilated(x, w, (1, 1, 1), "SAME", dimension_numbers=DN,
                                    precision=lax.Precision.HIGHEST)


@pytest.mark.parametrize("tile", [2, 4])
def test_transform_matrices_give_the_1d_correlation(tile):
    """A^T [(G g) * (B^T d)] are the m outputs of sum_k g_k d_{i+k} (numpy)."""
    f = winograd.TRANSFORMS[tile]
    assert f.tile == tile and f.b_t.shape == (tile + 2, tile + 2)
    assert f.g.shape == (tile + 2, 3) and f.a_t.shape == (tile, tile + 2)
    rng = np.random.default_rng(0)
    for _ in range(5):
        d, g = rng.normal(size=tile + 2), rng.normal(size=3)
        want = np.correlate(d, g, mode="valid")
        got = f.a_t.astype(np.float64) @ ((f.g.astype(np.float64) @ g) * (f.b_t @ d))
        np.testing.assert_allclose(got, want, rtol=1e-6, atol=1e-6)


# Round-off relative to the largest value: F(2) holds only 0, +-1, +-1/2; F(4) up to 8.
ATOL = {2: 2e-6, 4: 5e-5, (4, 2, 4): 5e-5}


def _force_x_groups(monkeypatch):
    """Every x-tile its own group whatever the size (the default needs 9 groups of at
    least 32 tiles)."""
    monkeypatch.setattr(winograd, "MIN_GROUP_TILES", 1)
    monkeypatch.setattr(winograd.cpu_groups, "MIN_PARALLEL_GROUPS", 2)


# Point groups for the "point-groups" plan: uneven groups of the 64 or 216 points.
POINT_GROUPS = 10


@pytest.mark.parametrize("tiles", [2, 4, (4, 2, 4)])
@pytest.mark.parametrize("plan", ["whole", "slabs", "x-groups", "point-groups"])
# (2, 6, 5, 4), 9 -> 2: a thin output, whose kernel gradient is computed transposed.
@pytest.mark.parametrize("shape,c,o", [((1, 4, 4, 4), 2, 3), ((2, 5, 3, 7), 3, 2),
                                       ((1, 1, 1, 1), 2, 2), ((3, 9, 6, 5), 4, 6),
                                       ((2, 6, 5, 4), 9, 2)])
def test_values_and_grads_match_lax(getkey, monkeypatch, tiles, plan, shape, c, o):
    if plan == "slabs":  # one batch element and one x-tile per lax.map step
        monkeypatch.setattr(winograd, "SLAB_BYTES", 1)
    elif plan == "x-groups":
        _force_x_groups(monkeypatch)
    groups = POINT_GROUPS if plan == "point-groups" else 1
    x = jax.random.normal(getkey(), shape + (c,))
    w = jax.random.normal(getkey(), (3, 3, 3, c, o))
    cot = jax.random.normal(getkey(), shape + (o,))

    def vjp(conv):
        out, pullback = jax.vjp(conv, x, w)
        return (out, *pullback(cot))

    got = jax.jit(lambda: vjp(lambda a, b: winograd.conv3x3(a, b, tiles, groups)))()
    want = vjp(_reference)
    for a, b, name in zip(got, want, ("output", "d_lhs", "d_rhs")):
        scale = float(jnp.max(jnp.abs(b)))
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-4,
                                   atol=ATOL[tiles] * scale, err_msg=name)


@pytest.mark.parametrize("tiles", [(2, 2, 2), (4, 4, 2)])
def test_slab_plan_bounds_the_transformed_tiles(monkeypatch, tiles):
    fs = tuple(winograd.TRANSFORMS[t] for t in tiles)
    tx, ty, tz = (n // t for n, t in zip((80, 80, 20), tiles))
    whole = winograd._plan((2, 80, 80, 20, 32), 64, 4, fs)
    assert (whole.per_item, whole.sx, whole.slabs, len(whole.starts)) == (2, tx, 1, 1)
    assert whole.extent == (80, 80, 20)
    points = np.prod([t + 2 for t in tiles])
    per_x_tile = points * ty * tz * 64 * 4  # bytes of one x-tile of the 80x80x20 volume
    monkeypatch.setattr(winograd, "SLAB_BYTES", 8 * per_x_tile)
    plan = winograd._plan((2, 80, 80, 20, 32), 64, 4, fs)
    assert plan.per_item == 1 and plan.sx <= 8 and plan.sx * plan.slabs >= tx
    assert plan.starts.tolist() == [[b, tiles[0] * plan.sx * s] for b in range(2)
                                    for s in range(plan.slabs)]
    # float64 tiles take twice the bytes: twice the slabs.
    assert winograd._plan((2, 80, 80, 20, 32), 64, 8, fs).slabs >= 2 * plan.slabs - 1


def test_tiles_for_pads_each_axis_little():
    # 80, 20, 16, 32: multiples of 4; 30 -> 32 (1.07x its tiling in 2s); 10 -> 12 (1.2x),
    # 5 -> 8 (1.33x) and 9 -> 12 (1.2x) keep tiles of 2.
    assert winograd.tiles_for((1, 80, 80, 20, 8), 1.1) == (4, 4, 4)
    assert winograd.tiles_for((1, 30, 10, 5, 8), 1.1) == (4, 2, 2)
    assert winograd.tiles_for((1, 9, 16, 7, 8), 1.1) == (2, 4, 4)
    assert winograd.tiles_for((1, 80, 80, 20, 8), 0) == (2, 2, 2)


@pytest.mark.parametrize("tiles", [3, (2, 4), (2, 2, 8)])
def test_bad_tiles_are_refused(tiles):
    x, w = jnp.zeros((1, 4, 4, 4, 2)), jnp.zeros((3, 3, 3, 2, 2))
    with pytest.raises(ValueError, match=r"winograd.py.*tiles must be one of \[2, 4\]"):
        winograd.conv3x3(x, w, tiles)


def test_x_groups_where_they_can_run_concurrently():
    def groups(shape, tiles):
        fs = tuple(winograd.TRANSFORMS[t] for t in tiles)
        return winograd.x_groups(winograd._plan(shape, 64, 4, fs))

    # The CPN's 80x80x20: 20 x-tiles of 100 tiles in 16 groups of 1-2 x-tiles.
    cpn = groups((1, 80, 80, 20, 32), (4, 4, 4))
    assert len(cpn) == 16 and cpn[0] == (0, 1) and cpn[-1] == (18, 20)
    assert all(a < e and e == a2 for (a, e), (a2, _) in zip(cpn, cpn[1:]))
    assert len(groups((1, 40, 40, 10, 32), (4, 4, 2))) == 10
    # 8 groups would run one after the other (the executor keeps 8 on one thread); 16^3
    # has 4 x-tiles; 9 x-tiles of 4 tiles cannot make groups of 32.
    assert groups((1, 30, 30, 30, 32), (4, 4, 4)) == [(0, 8)]
    assert groups((10, 16, 16, 16, 32), (4, 4, 4)) == [(0, 4)]
    assert groups((1, 36, 8, 8, 32), (4, 4, 4)) == [(0, 9)]
    assert len(groups((1, 36, 28, 28, 32), (4, 4, 4))) == 9


def _dots(fn, *args) -> int:
    return count_primitive(fn, "dot_general", *args)


def test_point_groups_split_the_products_only_where_nothing_else_does(monkeypatch):
    x, w = jnp.ones((1, 8, 8, 4, 2)), jnp.ones((3, 3, 3, 2, 3))
    conv = lambda groups: lambda a, b: winograd.conv3x3(a, b, 4, groups)  # noqa: E731
    assert _dots(conv(1), x, w) == 1
    assert _dots(conv(POINT_GROUPS), x, w) == POINT_GROUPS  # 216 points in 10 groups
    assert _dots(conv(8), x, w) == 1  # 8 groups would run one after the other
    # Forward and gradient: the input's gradient is a conv in point groups too, the
    # kernel's one product.
    grad = lambda a, b: jax.grad(lambda a, b: conv(POINT_GROUPS)(a, b).sum(),  # noqa: E731
                                 argnums=(0, 1))(a, b)
    assert _dots(grad, x, w) == 2 * POINT_GROUPS + 1
    # Where x-groups or slabs split the work already, the products stay whole.
    _force_x_groups(monkeypatch)
    assert _dots(conv(POINT_GROUPS), x, w) == 2
    monkeypatch.setattr(winograd, "SLAB_BYTES", 1)
    assert _dots(conv(POINT_GROUPS), jnp.ones((2, 8, 8, 4, 2)), w) == 1


@pytest.mark.parametrize("tiles", [2, (4, 2, 4)])
@pytest.mark.parametrize("plan", ["whole", "x-groups", "point-groups"])
def test_jit_vmap_and_float64_grads(getkey, monkeypatch, tiles, plan):
    if plan == "x-groups":
        _force_x_groups(monkeypatch)
    groups = POINT_GROUPS if plan == "point-groups" else 1
    x = jax.random.normal(getkey(), (2, 1, 4, 3, 5, 2))
    w = jax.random.normal(getkey(), (3, 3, 3, 2, 3))
    conv = lambda a, b: winograd.conv3x3(a, b, tiles, groups)  # noqa: E731
    batched = jax.jit(jax.vmap(conv, in_axes=(0, None)))(x, w)
    for i in range(2):
        want = _reference(x[i], w)
        np.testing.assert_allclose(np.asarray(batched[i]), np.asarray(want), rtol=1e-4,
                                   atol=ATOL[tiles] * float(jnp.max(jnp.abs(want))))
    with jax.enable_x64(True):
        args = (x[0].astype(jnp.float64), w.astype(jnp.float64))
        assert conv(*args).dtype == jnp.float64
        # Reverse mode at any order (the backward is itself a Winograd conv).
        check_grads(jax.jit(conv), args, order=2, modes=("rev",))


def test_applies_only_to_3x3x3_same():
    assert winograd.applies((3, 3, 3, 4, 5), ((1, 1),) * 3)
    assert not winograd.applies((3, 3, 3, 4, 5), ((0, 0),) * 3)
    assert not winograd.applies((3, 3, 1, 4, 5), ((1, 1), (1, 1), (0, 0)))
    assert not winograd.applies((5, 5, 5, 4, 5), ((2, 2),) * 3)


@pytest.mark.parametrize("tiles", [2, 4, (4, 2, 4)])
@pytest.mark.parametrize("plan", ["whole", "x-groups"])
def test_a_precomputed_kernel_transform_gives_the_same_conv(getkey, monkeypatch, tiles, plan):
    """conv3x3 with u = kernel_transform(w) equals the conv without it and lax's, under
    jit and vmap (one u for a batch of inputs); gradients are the conv's with respect to
    x and w, and u, derived data, gets a zero cotangent."""
    if plan == "x-groups":
        _force_x_groups(monkeypatch)
    x = jax.random.normal(getkey(), (2, 1, 6, 5, 7, 3))
    w = jax.random.normal(getkey(), (3, 3, 3, 3, 4))
    u = jax.jit(winograd.kernel_transform, static_argnums=1)(w, tiles)
    sizes = tuple(f.size for f in winograd._transforms(tiles))
    assert u.shape == (*sizes, 3, 4)
    with_u = jax.jit(jax.vmap(lambda a, b, c: winograd.conv3x3(a, b, tiles, 1, c),
                              in_axes=(0, None, None)))(x, w, u)
    without = jax.jit(jax.vmap(lambda a, b: winograd.conv3x3(a, b, tiles),
                               in_axes=(0, None)))(x, w)
    scale = float(jnp.max(jnp.abs(without)))
    np.testing.assert_allclose(np.asarray(with_u), np.asarray(without), rtol=1e-5,
                               atol=1e-6 * scale)
    for i in range(2):
        want = _reference(x[i], w)
        np.testing.assert_allclose(np.asarray(with_u[i]), np.asarray(want), rtol=1e-4,
                                   atol=ATOL[tiles] * float(jnp.max(jnp.abs(want))))

    def loss(a, b, c):
        return jnp.sum(jnp.sin(winograd.conv3x3(a, b, tiles, 1, c)))

    d_x, d_w, d_u = jax.jit(jax.grad(loss, argnums=(0, 1, 2)))(x[0], w, u)
    want_x, want_w = jax.jit(jax.grad(lambda a, b: loss(a, b, None), argnums=(0, 1)))(x[0], w)
    np.testing.assert_allclose(np.asarray(d_x), np.asarray(want_x), rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(np.asarray(d_w), np.asarray(want_w), rtol=1e-5, atol=1e-5)
    np.testing.assert_array_equal(np.asarray(d_u), np.zeros(u.shape, np.float32))


def test_a_kernel_transform_of_other_tiles_or_channels_is_refused(getkey):
    """u's shape names each axis's tile: one made for (4, 2, 4) tiles is refused for
    (4, 4, 2), though both have 144 points, and one of another kernel too."""
    x = jax.random.normal(getkey(), (1, 4, 4, 4, 2))
    w = jax.random.normal(getkey(), (3, 3, 3, 2, 3))
    u = winograd.kernel_transform(w, (4, 2, 4))
    with pytest.raises(ValueError, match=r"u must be \(6, 6, 4, 2, 3\).*another kernel"):
        winograd.conv3x3(x, w, (4, 4, 2), 1, u)
    with pytest.raises(ValueError, match=r"u must be \(6, 4, 6, 2, 5\)"):
        winograd.conv3x3(x, jnp.zeros((3, 3, 3, 2, 5)), (4, 2, 4), 1, u)
