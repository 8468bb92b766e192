"""Tests for vtp_jax.ops.sinkhorn: log-domain Sinkhorn, Gumbel-Sinkhorn, sort scores, top-k."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.optimize
import scipy.special
from jax.test_util import check_grads

from vtp_jax.ops import sinkhorn as sk


# Many-iteration checks run jitted: eager dispatch of hundreds of steps is slow.
jit_log_sinkhorn = jax.jit(sk.log_sinkhorn, static_argnums=1)

def hard_permutation(log_p: np.ndarray) -> np.ndarray:
    """Host reference: the maximum-weight assignment of ``log_p`` [N, N] as a 0/1 matrix."""
    rows, cols = scipy.optimize.linear_sum_assignment(np.asarray(log_p), maximize=True)
    out = np.zeros(np.shape(log_p))
    out[rows, cols] = 1.0
    return out


def np_log_sinkhorn(x: np.ndarray, num_iters: int) -> np.ndarray:
    """Independent float64 loop version of the library's sinkhorn_sorting_operator (log)."""
    s = np.array(x, dtype=np.float64)
    for _ in range(num_iters):
        s = s - scipy.special.logsumexp(s, axis=-1, keepdims=True)
        s = s - scipy.special.logsumexp(s, axis=-2, keepdims=True)
    return s


def np_topk(x: np.ndarray, k: int, temperature: float) -> np.ndarray:
    """Loop version of the library's differentiable_topk for one [N, M] matrix."""
    x = np.array(x, dtype=np.float64)
    n, m = x.shape
    out = np.zeros((n * k, m))
    for i in range(n):
        row = x[i].copy()
        for j in range(k):
            s = scipy.special.softmax(row / temperature)
            idx = int(np.argmax(s))
            out[i * k + j, idx] = s[idx]
            row[idx] = -np.inf
    return out


def test_log_sinkhorn_matches_numpy(getkey):
    x = jax.random.normal(getkey(), (3, 5, 7)) * 3.0
    got = sk.log_sinkhorn(x, 5)
    np.testing.assert_allclose(got, np_log_sinkhorn(np.asarray(x), 5), atol=1e-5, rtol=1e-5)
    # columns are exact after the last (column) step
    np.testing.assert_allclose(jnp.exp(got).sum(-2), 1.0, atol=1e-5)


def test_marginals_converge_random(getkey):
    p = jnp.exp(jit_log_sinkhorn(jax.random.normal(getkey(), (4, 8, 8)) * 2.0, 60))
    np.testing.assert_allclose(p.sum(-1), 1.0, atol=1e-4)
    np.testing.assert_allclose(p.sum(-2), 1.0, atol=1e-4)


def test_marginals_adversarial_large_and_neg_inf(getkey):
    n = 8
    base = jax.random.normal(getkey(), (n, n)) * 5.0
    # huge row/column offsets: Sinkhorn is invariant to them, must stay finite
    offsets = jax.random.normal(getkey(), (n, 1)) * 1e6 + jax.random.normal(getkey(), (1, n)) * 1e6
    p = jnp.exp(jit_log_sinkhorn(base + offsets, 60))
    assert bool(jnp.all(jnp.isfinite(p)))
    np.testing.assert_allclose(p.sum(-1), 1.0, atol=1e-4)
    np.testing.assert_allclose(p.sum(-2), 1.0, atol=1e-4)
    # -inf outside a circulant band (a pattern with total support, so it converges)
    i, j = np.meshgrid(np.arange(n), np.arange(n), indexing="ij")
    band = ((j - i) % n) < 3
    x = jnp.where(band, base / 5.0, -jnp.inf)
    log_p = jit_log_sinkhorn(x, 200)
    assert not bool(jnp.any(jnp.isnan(log_p)))
    p = jnp.exp(log_p)
    assert bool(jnp.all(p[~band] == 0.0))
    np.testing.assert_allclose(p.sum(-1), 1.0, atol=1e-4)
    np.testing.assert_allclose(p.sum(-2), 1.0, atol=1e-4)
    # finite but float32-extreme magnitudes
    big = sk.log_sinkhorn(jax.random.normal(getkey(), (n, n)) * 1e30, 5)
    assert bool(jnp.all(jnp.isfinite(big)))


def test_all_neg_inf_row_gives_zero_row_no_nan(getkey):
    x = jax.random.normal(getkey(), (4, 4)).at[1].set(-jnp.inf)
    log_p = sk.log_sinkhorn(x, 5)
    assert not bool(jnp.any(jnp.isnan(log_p)))
    np.testing.assert_array_equal(jnp.exp(log_p[1]), 0.0)  # dead row stays all zeros
    grad = jax.grad(lambda a: jnp.sum(jnp.exp(sk.log_sinkhorn(a, 5))[:, 0] * 2.0))(x)
    assert bool(jnp.all(jnp.isfinite(grad)))
    np.testing.assert_array_equal(grad[1], 0.0)
    log_p = sk.log_sinkhorn(jnp.full((3, 3), -jnp.inf), 3)
    np.testing.assert_array_equal(log_p, -jnp.inf)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_low_temperature_converges_to_assignment(seed):
    x = np.random.default_rng(seed).normal(size=(6, 6))
    expected = hard_permutation(x)
    dists = []
    for temperature in (1.0, 0.1, 0.01, 0.003):
        p = np.exp(np.asarray(jit_log_sinkhorn(jnp.asarray(x / temperature), 3000)))
        dists.append(np.abs(p - expected).max())
    assert dists[0] > 0.1  # visibly soft at tau = 1, so the limit check below means something
    assert all(a >= b for a, b in zip(dists, dists[1:])), dists
    assert dists[-1] < 1e-2, dists
    # the straight-through hard matrix is the same permutation, one-hot exactly
    np.testing.assert_array_equal(sk.hard_from_soft(jnp.asarray(p)), expected)


def test_hard_from_soft_straight_through_gradient(getkey):
    p = jax.nn.softmax(jax.random.normal(getkey(), (5, 5)), axis=-1)
    w = jax.random.normal(getkey(), (5, 5))
    g_hard = jax.grad(lambda a: jnp.sum(sk.hard_from_soft(a) * w))(p)
    np.testing.assert_allclose(g_hard, w)


def test_gumbel_noise_formula_and_modes(getkey):
    key, log_alpha = getkey(), jax.random.normal(getkey(), (2, 5, 5))
    u = np.asarray(jax.random.uniform(key, (2, 5, 5)), np.float64)
    g = -np.log(-np.log(u + 1e-6) + 1e-6)
    expected = np.exp(np_log_sinkhorn((np.asarray(log_alpha) + g) / 0.75, 5))
    got = sk.gumbel_sinkhorn(key, log_alpha, num_iters=5, temperature=0.75)
    np.testing.assert_allclose(got, expected, atol=1e-5)
    np.testing.assert_array_equal(
        got, sk.gumbel_sinkhorn(key, log_alpha, num_iters=5, temperature=0.75)
    )
    other = sk.gumbel_sinkhorn(getkey(), log_alpha, num_iters=5, temperature=0.75)
    assert float(jnp.abs(other - got).max()) > 1e-3
    no_noise = sk.gumbel_sinkhorn(None, log_alpha, num_iters=5, temperature=0.75, noise=False)
    np.testing.assert_allclose(
        no_noise, np.exp(np_log_sinkhorn(np.asarray(log_alpha) / 0.75, 5)), atol=1e-5
    )


def test_jit_and_vmap(getkey):
    x = jax.random.normal(getkey(), (3, 6, 6))
    keys = jax.random.split(getkey(), 3)
    fn = lambda k, a: sk.gumbel_sinkhorn(k, a, num_iters=5, temperature=0.75)  # noqa: E731
    eager = jnp.stack([fn(keys[i], x[i]) for i in range(3)])
    np.testing.assert_allclose(jax.jit(jax.vmap(fn))(keys, x), eager, atol=1e-6)
    np.testing.assert_allclose(
        jax.jit(sk.log_sinkhorn, static_argnums=1)(x, 5), sk.log_sinkhorn(x, 5), atol=1e-6
    )


def test_grads_float64(getkey):
    x = np.asarray(jax.random.normal(getkey(), (4, 5)))
    key = getkey()
    with jax.enable_x64(True):
        x = jnp.asarray(x, jnp.float64)
        # jitted: check_grads traces many derivative programs; eager dispatch is slow
        check_grads(jax.jit(lambda a: sk.log_sinkhorn(a, 5)), (x,), order=2,
                    modes=("fwd", "rev"))
        check_grads(
            jax.jit(lambda a: sk.gumbel_sinkhorn(key, a, num_iters=5, temperature=0.75)),
            (x,), order=2, modes=("fwd", "rev"),
        )
        assert sk.log_sinkhorn(x, 2).dtype == jnp.float64


def test_sort_scores_match_numpy(getkey):
    qb = jax.random.normal(getkey(), (2, 3, 4, 5))  # [H, N, T, D]
    kb = jax.random.normal(getkey(), (2, 3, 4, 5))
    q_np, k_np = np.asarray(qb, np.float64), np.asarray(kb, np.float64)
    r = np.einsum("hnd,hmd->hnm", q_np.mean(2), k_np.mean(2)) / np.sqrt(5)
    np.testing.assert_allclose(sk.attention_sort_logits(qb, kb), r, atol=1e-5)
    np.testing.assert_allclose(
        sk.attention_sort_scores(qb, kb), np.log(np.maximum(r, 0) + 1e-6), atol=1e-4
    )
    w = jax.random.normal(getkey(), (2, 10, 3))
    x = np.concatenate([q_np.sum(2), k_np.sum(2)], axis=-1)
    expected = np.maximum(np.einsum("hnc,hcm->hnm", x, np.asarray(w)), 0)
    np.testing.assert_allclose(sk.simple_sort_scores(qb, kb, w), expected, atol=1e-4)
    np.testing.assert_allclose(
        sk.simple_sort_log_scores(qb, kb, w), np.log(expected + 1e-6), atol=1e-4
    )


@pytest.mark.parametrize("k,temperature", [(1, 1.0), (2, 0.75), (3, 2.0)])
def test_differentiable_topk_matches_library_loop(getkey, k, temperature):
    x = jax.random.normal(getkey(), (2, 4, 5))
    got = sk.differentiable_topk(x, k, temperature)
    for h in range(2):
        np.testing.assert_allclose(got[h], np_topk(np.asarray(x[h]), k, temperature), atol=1e-6)
    with jax.enable_x64(True):
        x64 = jnp.asarray(np.asarray(x[0]), jnp.float64)
        check_grads(jax.jit(lambda a: sk.differentiable_topk(a, k, temperature)), (x64,), order=1,
                    modes=("rev",))


def test_bad_inputs(getkey):
    with pytest.raises(ValueError, match=r"\[\.\.\., N, M\]"):
        sk.log_sinkhorn(jnp.ones(3), 5)
    with pytest.raises(ValueError, match="num_iters"):
        sk.log_sinkhorn(jnp.ones((3, 3)), -1)
    with pytest.raises(ValueError, match="PRNG `key`"):
        sk.gumbel_sinkhorn(None, jnp.ones((3, 3)), num_iters=5, temperature=0.75)
    with pytest.raises(ValueError, match="temperature"):
        sk.gumbel_sinkhorn(getkey(), jnp.ones((3, 3)), num_iters=5, temperature=0.0)
    with pytest.raises(ValueError, match="1 <= k <= M=3"):
        sk.differentiable_topk(jnp.ones((3, 3)), 4)
    with pytest.raises(ValueError, match="weight must be"):
        sk.simple_sort_scores(jnp.ones((2, 3, 4, 5)), jnp.ones((2, 3, 4, 5)), jnp.ones((2, 5, 3)))
