"""Winograd F(2x2x2, 3x3x3) equals lax.conv_general_dilated ('SAME', 3x3x3): values and
both gradients on odd and even volumes, whole-batch and slab by slab, under jit and
vmap, and check_grads to second order in float64."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax import lax
from jax.test_util import check_grads

from vtp_jax.ops import winograd


DN = ("NDHWC", "DHWIO", "NDHWC")


def _reference(x, w):
    return lax.conv_general_dilated(x, w, (1, 1, 1), "SAME", dimension_numbers=DN,
                                    precision=lax.Precision.HIGHEST)


def test_transform_matrices_give_the_1d_correlation():
    """A^T [(G g) * (B^T d)] are the two outputs of sum_k g_k d_{i+k} (numpy)."""
    rng = np.random.default_rng(0)
    d, g = rng.normal(size=4), rng.normal(size=3)
    want = np.correlate(d, g, mode="valid")
    np.testing.assert_allclose(winograd.A_T @ ((winograd.G @ g) * (winograd.B_T @ d)), want,
                               rtol=1e-6)


@pytest.mark.parametrize("slab_bytes", [None, 1])
@pytest.mark.parametrize("shape,c,o", [((1, 4, 4, 4), 2, 3), ((2, 5, 3, 7), 3, 2),
                                       ((1, 1, 1, 1), 2, 2), ((3, 9, 6, 5), 4, 6)])
def test_values_and_grads_match_lax(getkey, monkeypatch, slab_bytes, shape, c, o):
    if slab_bytes is not None:  # one batch element and one x-tile per lax.map step
        monkeypatch.setattr(winograd, "SLAB_BYTES", slab_bytes)
    x = jax.random.normal(getkey(), shape + (c,))
    w = jax.random.normal(getkey(), (3, 3, 3, c, o))
    cot = jax.random.normal(getkey(), shape + (o,))

    def vjp(conv):
        out, pullback = jax.vjp(conv, x, w)
        return (out, *pullback(cot))

    got = jax.jit(lambda: vjp(winograd.conv3x3))()
    want = vjp(_reference)
    for a, b, name in zip(got, want, ("output", "d_lhs", "d_rhs")):
        scale = float(jnp.max(jnp.abs(b)))
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-4,
                                   atol=2e-6 * scale, err_msg=name)


def test_slab_plan_bounds_the_transformed_tiles(monkeypatch):
    whole = winograd._plan((2, 80, 80, 20, 32), 64)
    assert (whole.per_item, whole.sx, whole.slabs, len(whole.starts)) == (2, 40, 1, 1)
    per_x_tile = 64 * 40 * 10 * 64 * 4  # bytes of one x-tile of the 80x80x20 volume
    monkeypatch.setattr(winograd, "SLAB_BYTES", 8 * per_x_tile)
    plan = winograd._plan((2, 80, 80, 20, 32), 64)
    assert plan.per_item == 1 and plan.sx <= 8 and plan.sx * plan.slabs >= 40
    assert plan.starts.tolist() == [[b, 2 * plan.sx * s] for b in range(2)
                                    for s in range(plan.slabs)]


def test_jit_vmap_and_float64_grads(getkey):
    x = jax.random.normal(getkey(), (2, 1, 4, 3, 5, 2))
    w = jax.random.normal(getkey(), (3, 3, 3, 2, 3))
    batched = jax.jit(jax.vmap(winograd.conv3x3, in_axes=(0, None)))(x, w)
    for i in range(2):
        np.testing.assert_allclose(np.asarray(batched[i]), np.asarray(_reference(x[i], w)),
                                   rtol=1e-4, atol=1e-5)
    with jax.enable_x64(True):
        args = (x[0].astype(jnp.float64), w.astype(jnp.float64))
        assert winograd.conv3x3(*args).dtype == jnp.float64
        # Reverse mode at any order (the backward is itself a Winograd conv).
        check_grads(jax.jit(winograd.conv3x3), args, order=2, modes=("rev",))


def test_applies_only_to_3x3x3_same():
    assert winograd.applies((3, 3, 3, 4, 5), ((1, 1),) * 3)
    assert not winograd.applies((3, 3, 3, 4, 5), ((0, 0),) * 3)
    assert not winograd.applies((3, 3, 1, 4, 5), ((1, 1), (1, 1), (0, 0)))
    assert not winograd.applies((5, 5, 5, 4, 5), ((2, 2),) * 3)
