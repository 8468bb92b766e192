"""Tests for vtp_jax.ops.attention: Sinkhorn bucket attention vs an independent numpy port of
the library, exact limits (one bucket = dense, identity sort = local), baselines, registry."""

import jax
import jax.extend
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.special
from jax.test_util import check_grads

from vtp_jax.ops import attention as att


def qkv(getkey, length=16, heads=2, dim=4, scale=1.0):
    return tuple(jax.random.normal(getkey(), (length, heads, dim)) * scale for _ in range(3))


def np_library_sinkhorn_attention(
    q, k, v, *, bucket_size, uniform=None, temperature=0.75, num_iters=5, value_fix=False,
    n_sortcut=0, non_permutative=False, n_top=1, sort_weight=None,
):
    """Line-by-line numpy port of sinkhorn-transformer 0.11.4 SinkhornAttention.forward.

    ``uniform`` are the U draws of the Gumbel noise ([H, Nq, N]); None means no noise.
    """
    q, k, v = (np.asarray(t, np.float64).transpose(1, 0, 2) for t in (q, k, v))  # [bh, t, d]
    bh, t, d = q.shape
    buckets = t // bucket_size
    b_q, b_k, b_v = (x.reshape(bh, buckets, bucket_size, d) for x in (q, k, v))
    n_top = min(n_top, buckets)
    # sort net
    if sort_weight is None:  # AttentionSortNet
        sq = (b_q if n_sortcut == 0 else q.reshape(bh, 1, t, d)).mean(axis=2)
        sk_ = b_k.mean(axis=2)
        r = np.einsum("bie,bje->bij", sq, sk_) * d**-0.5
        topk_temp, relu_r = 1.0, np.maximum(r, 0)
    else:  # SimpleSortNet
        x = np.concatenate([b_q.sum(axis=2), b_k.sum(axis=2)], axis=-1)
        r = np.maximum(x @ np.asarray(sort_weight, np.float64), 0)
        topk_temp, relu_r = temperature, r
    if non_permutative:
        kk = n_sortcut if (n_sortcut and sort_weight is None) else n_top
        perm = np.zeros((bh, r.shape[1] * kk, r.shape[2]))
        for b in range(bh):
            for i in range(r.shape[1]):
                row = r[b, i].copy()
                for j in range(kk):
                    s = scipy.special.softmax(row / topk_temp)
                    idx = int(np.argmax(s))
                    perm[b, i * kk + j, idx] = s[idx]
                    row[idx] = -np.inf
    else:
        s = np.log(relu_r + 1e-6)
        if uniform is not None:
            u = np.asarray(uniform, np.float64)
            s = s - np.log(-np.log(u + 1e-6) + 1e-6)
        s = s / temperature
        for _ in range(num_iters):
            s = s - scipy.special.logsumexp(s, axis=2, keepdims=True)
            s = s - scipy.special.logsumexp(s, axis=1, keepdims=True)
        perm = np.exp(s)
    b_k_r = np.einsum("buv,bvtd->butd", perm, b_k)
    b_v_r = np.einsum("buv,bvtd->butd", perm, b_v)
    if n_sortcut > 0:
        b_k_r = b_k_r[:, :n_sortcut].reshape(bh, 1, -1, d)
        b_v_r = b_v_r[:, :n_sortcut].reshape(bh, 1, -1, d)
        b_k_r = np.broadcast_to(b_k_r, (bh, buckets) + b_k_r.shape[2:])
        b_v_r = np.broadcast_to(b_v_r, (bh, buckets) + b_v_r.shape[2:])
    else:
        b_k_r = b_k_r.reshape(bh, buckets, -1, d)
        b_v_r = (b_v_r if value_fix else b_k_r).reshape(bh, buckets, -1, d)  # the bug
    keys = np.concatenate([b_k_r, b_k], axis=2)
    values = np.concatenate([b_v_r, b_v], axis=2)
    dots = np.einsum("buie,buje->buij", b_q, keys) * d**-0.5
    out = np.einsum("buij,buje->buie", scipy.special.softmax(dots, axis=-1), values)
    return out.reshape(bh, t, d).transpose(1, 0, 2)


CASES = {
    "vtp_default": dict(),
    "value_fix": dict(value_fix=True),
    "sortcut": dict(n_sortcut=2),
    "topk": dict(non_permutative=True, n_top_buckets=2),
    "topk_sortcut": dict(non_permutative=True, n_sortcut=2),
    "simple_sort_net": dict(sort_net="simple"),
    "no_noise": dict(noise=False),
}


@pytest.fixture
def force_groups(monkeypatch):
    """Makes ``sinkhorn_attention`` compute its query buckets in ``groups`` groups on this
    backend whatever the size (the default applies them from 16 MFLOP up)."""

    def force(groups):
        monkeypatch.setattr(att, "QUERY_GROUPS", {jax.default_backend(): groups})
        monkeypatch.setattr(att, "QUERY_GROUPS_MIN_FLOPS", 0)
        monkeypatch.setattr(att.cpu_groups, "MIN_PARALLEL_GROUPS", 1)

    return force


@pytest.mark.parametrize("groups", [1, 3])
@pytest.mark.parametrize("case", sorted(CASES))
def test_matches_numpy_library_port(getkey, force_groups, case, groups):
    # 3 groups of 4 buckets: uneven (1, 1, 2), and with top-k two sorted buckets each.
    force_groups(groups)
    opts = dict(CASES[case])
    q, k, v = qkv(getkey, length=16, heads=2, dim=4, scale=2.0)
    key, n = getkey(), 4
    weight = None
    if opts.get("sort_net") == "simple":
        weight = jax.random.normal(getkey(), (2, 8, n))
        opts["sort_weight"] = weight
    got = att.sinkhorn_attention(q, k, v, bucket_size=4, key=key, **opts)
    sinkhorn_path = not opts.get("non_permutative", False)
    uniform = None
    if sinkhorn_path and opts.get("noise", True):
        nq = 1 if opts.get("n_sortcut", 0) and weight is None else n
        uniform = jax.random.uniform(key, (2, nq, n))
    expected = np_library_sinkhorn_attention(
        q, k, v, bucket_size=4, uniform=uniform, value_fix=opts.get("value_fix", False),
        n_sortcut=opts.get("n_sortcut", 0), non_permutative=not sinkhorn_path,
        n_top=opts.get("n_top_buckets", 1), sort_weight=weight,
    )
    np.testing.assert_allclose(got, expected, atol=2e-5, rtol=2e-5)


def test_value_fix_changes_the_output(getkey):
    q, k, v = qkv(getkey)
    a = att.sinkhorn_attention(q, k, v, bucket_size=4, noise=False)
    b = att.sinkhorn_attention(q, k, v, bucket_size=4, noise=False, value_fix=True)
    assert float(jnp.abs(a - b).max()) > 1e-2


def test_single_bucket_equals_dense(getkey):
    # One bucket: P = [[1]] exactly, so the sorted bucket IS the local one; attending to
    # [K; K] with values [V; V] halves every weight and doubles every value: dense attention.
    q, k, v = qkv(getkey, length=12)
    dense = att.dense_attention(q, k, v)
    got = att.sinkhorn_attention(q, k, v, bucket_size=12, key=getkey(), value_fix=True)
    np.testing.assert_allclose(got, dense, atol=1e-5)
    buggy = att.sinkhorn_attention(q, k, v, bucket_size=12, key=getkey())
    assert float(jnp.abs(buggy - dense).max()) > 1e-2  # the library bug is not dense


def test_identity_sort_equals_local(getkey):
    # Bucket means are orthogonal, so R is diagonal; at tau = 1e-3 P = I to float precision
    # and sinkhorn attention (value_fix) reduces to local bucket attention.
    n, t, d = 4, 3, 4
    means = 3.0 * jnp.eye(n, d)[:, None, None, :]  # [N, 1, 1, D]
    jitter = [0.1 * jax.random.normal(getkey(), (n, t, 1, d)) for _ in range(3)]
    jitter = [j - j.mean(axis=1, keepdims=True) for j in jitter]  # keep the bucket means
    q, k, v = ((means + j).reshape(n * t, 1, d) for j in jitter)
    local = att.local_bucket_attention(q, k, v, bucket_size=t)
    got = att.sinkhorn_attention(q, k, v, bucket_size=t, noise=False, temperature=1e-3,
                                 value_fix=True)
    np.testing.assert_allclose(got, local, atol=1e-5)


def test_local_equals_dense_per_bucket(getkey):
    q, k, v = qkv(getkey, length=12)
    got = att.local_bucket_attention(q, k, v, bucket_size=4)
    for b in range(3):
        sl = slice(4 * b, 4 * b + 4)
        np.testing.assert_allclose(got[sl], att.dense_attention(q[sl], k[sl], v[sl]), atol=1e-6)


def test_dense_and_dot_product_match_numpy(getkey):
    q, k, v = qkv(getkey, length=10)
    qn, kn, vn = (np.asarray(t, np.float64) for t in (q, k, v))
    w = scipy.special.softmax(np.einsum("lhd,shd->hls", qn, kn) / 2.0, axis=-1)
    expected = np.einsum("hls,shd->lhd", w, vn)
    np.testing.assert_allclose(att.dense_attention(q, k, v), expected, atol=1e-5)
    np.testing.assert_allclose(att.dot_product_attention(q, k, v), expected, atol=1e-5)


def test_hard_uses_a_permutation(getkey):
    q, k, v = qkv(getkey, length=16, scale=2.0)
    got = att.sinkhorn_attention(q, k, v, bucket_size=4, noise=False, hard=True, value_fix=True)
    # with hard=True the sorted bucket is one real key bucket: output is a convex mix of
    # values from exactly two buckets; compare against an explicit gather of the argmax
    from vtp_jax.ops import sinkhorn as sk

    qb = jnp.moveaxis(q.reshape(4, 4, 2, 4), 2, 0)
    kb = jnp.moveaxis(k.reshape(4, 4, 2, 4), 2, 0)
    p = sk.gumbel_sinkhorn(None, sk.attention_sort_scores(qb, kb), num_iters=5,
                           temperature=0.75, noise=False)
    idx = np.asarray(jnp.argmax(p, axis=-1))  # [H, N]
    for h in range(2):
        for u in range(4):
            src = slice(4 * idx[h, u], 4 * idx[h, u] + 4)
            dst = slice(4 * u, 4 * u + 4)
            keys = jnp.concatenate([k[src, h], k[dst, h]])
            vals = jnp.concatenate([v[src, h], v[dst, h]])
            w = jax.nn.softmax(q[dst, h] @ keys.T / 2.0, axis=-1)
            np.testing.assert_allclose(got[dst, h], w @ vals, atol=1e-5)
    g = jax.jit(jax.grad(lambda a: jnp.sum(att.sinkhorn_attention(
        a, k, v, bucket_size=4, noise=False, hard=True) ** 2)))(q)
    assert bool(jnp.all(jnp.isfinite(g)))


def test_jit_vmap_and_keys(getkey):
    batch = [qkv(getkey) for _ in range(3)]
    qs, ks, vs = (jnp.stack(x) for x in zip(*batch))
    keys = jax.random.split(getkey(), 3)

    def fn(q, k, v, key):
        return att.sinkhorn_attention(q, k, v, bucket_size=4, key=key)

    loop = jnp.stack([fn(qs[i], ks[i], vs[i], keys[i]) for i in range(3)])
    np.testing.assert_allclose(jax.jit(jax.vmap(fn))(qs, ks, vs, keys), loop, atol=1e-5)
    np.testing.assert_allclose(jax.jit(fn)(qs[0], ks[0], vs[0], keys[0]), loop[0], atol=1e-5)
    np.testing.assert_array_equal(fn(qs[0], ks[0], vs[0], keys[0]), loop[0])
    other = fn(qs[0], ks[0], vs[0], keys[1])
    assert float(jnp.abs(other - loop[0]).max()) > 1e-4


def test_query_groups_policy():
    groups = att.default_query_groups
    # cpu-small (2 heads, 64 buckets of 64 queries, 128 keys, D 32): 67 MFLOP of logits.
    assert groups(2, 64, 64, 128, 32, backend="cpu") == 16
    # ... but evaluated only, one group: no backward to run concurrently.
    assert groups(2, 64, 64, 128, 32, backend="cpu", training=False) == 1
    # released (4 heads, 225 buckets of 120, 240 keys, D 64): 3.3 GFLOP, grouped either way.
    assert groups(4, 225, 120, 240, 64, backend="cpu") == 16
    assert groups(4, 225, 120, 240, 64, backend="cpu", training=False) == 16
    # cpu-tiny (16 buckets of 32, 64 keys, D 16): 2 MFLOP, not worth the extra thunks.
    assert groups(2, 16, 32, 64, 16, backend="cpu") == 1
    assert groups(2, 64, 64, 128, 32, backend="gpu") == 1
    assert groups(4, 10, 1000, 2000, 64, backend="cpu") == 10  # <= buckets
    assert groups(4, 8, 1000, 2000, 64, backend="cpu") == 1  # 8 run serially


def test_explicit_query_groups_give_the_same_values(getkey):
    q, k, v = (jax.random.normal(getkey(), (512, 2, 8)) for _ in range(3))
    key = getkey()

    def run(groups):
        return jax.jit(lambda q, k, v: att.sinkhorn_attention(
            q, k, v, bucket_size=32, key=key, query_groups=groups))(q, k, v)

    want = run(1)
    for groups in ("train", "eval", 3, 16, 99):  # 99: clipped to the 16 buckets
        np.testing.assert_allclose(run(groups), want, rtol=1e-6, atol=1e-6)
    for bad in (0, -2, "fast", True, 2.0):
        with pytest.raises(ValueError, match="query_groups must be one of"):
            att.sinkhorn_attention(q, k, v, bucket_size=32, key=key, query_groups=bad)


def test_default_groups_equal_one_group_under_jit_vmap_grad(getkey, force_groups):
    # A size the default policy groups on the CPU (2 heads, 64 buckets of 32, D 32: 17
    # MFLOP of logits), against one group: same values and gradients, vmapped and jitted.
    qs, ks, vs = (jax.random.normal(getkey(), (2, 2048, 2, 32)) for _ in range(3))
    keys = jax.random.split(getkey(), 2)
    if jax.default_backend() == "cpu":
        assert att.default_query_groups(2, 64, 32, 64, 32) == 16

    def loss(q, k, v, key):
        return jnp.sum(jnp.sin(att.sinkhorn_attention(q, k, v, bucket_size=32, key=key)))

    got = jax.jit(jax.vmap(jax.value_and_grad(loss, argnums=(0, 1, 2))))(qs, ks, vs, keys)
    force_groups(1)
    want = jax.jit(jax.vmap(jax.value_and_grad(loss, argnums=(0, 1, 2))))(qs, ks, vs, keys)
    for a, b in zip(jax.tree_util.tree_leaves(got), jax.tree_util.tree_leaves(want)):
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-5)


def test_grouped_grads_float64(getkey, force_groups):
    force_groups(3)
    base = [np.asarray(t) for t in qkv(getkey, length=8, heads=1, dim=2)]
    with jax.enable_x64(True):
        q, k, v = (jnp.asarray(t, jnp.float64) for t in base)
        for opts in (dict(key=getkey()), dict(noise=False, value_fix=True),
                     dict(non_permutative=True, n_top_buckets=2)):
            fn = jax.jit(
                lambda a, b, c, o=opts: att.sinkhorn_attention(a, b, c, bucket_size=2, **o))
            check_grads(fn, (q, k, v), order=1, modes=("fwd", "rev"), atol=1e-4, rtol=1e-4)


def test_grads_float64(getkey):
    base = [np.asarray(t) for t in qkv(getkey, length=6, heads=1, dim=2)]
    key = getkey()
    with jax.enable_x64(True):
        q, k, v = (jnp.asarray(t, jnp.float64) for t in base)
        for opts, order in ((dict(key=key), 2), (dict(noise=False, value_fix=True), 1)):
            fn = jax.jit(
                lambda a, b, c, o=opts: att.sinkhorn_attention(a, b, c, bucket_size=2, **o)
            )
            assert fn(q, k, v).dtype == jnp.float64
            check_grads(fn, (q, k, v), order=order, modes=("fwd", "rev"), atol=1e-4, rtol=1e-4)


def test_memory_is_linear_in_length(getkey):
    # No intermediate of the forward+backward program may be [L, L]-sized.
    length, t = 512, 16
    q, k, v = qkv(getkey, length=length, heads=1, dim=8)

    def loss(q, k, v):
        return jnp.sum(att.sinkhorn_attention(q, k, v, bucket_size=t, key=jax.random.key(0)))

    jaxpr = jax.make_jaxpr(jax.grad(loss, argnums=(0, 1, 2)))(q, k, v)
    sizes = []

    def visit(jp):
        for eqn in jp.eqns:
            shapes = [o.aval.shape for o in eqn.outvars if hasattr(o.aval, "shape")]
            sizes.extend(int(np.prod(s)) for s in shapes)
            for sub in jax.extend.core.jaxprs_in_params(eqn.params):
                visit(sub)

    visit(jaxpr.jaxpr)
    assert max(sizes) <= 2 * length * t * 8, max(sizes)  # O(L * T), far below L*L = 262144


def test_registry_and_deterministic(getkey):
    q, k, v = qkv(getkey)
    key = getkey()
    fn = att.get_attention_fn("sinkhorn", bucket_size=4)
    np.testing.assert_array_equal(
        fn(q, k, v, key=key), att.sinkhorn_attention(q, k, v, bucket_size=4, key=key)
    )
    np.testing.assert_array_equal(
        fn(q, k, v, key=key, deterministic=True),
        att.sinkhorn_attention(q, k, v, bucket_size=4, noise=False),
    )
    np.testing.assert_array_equal(fn(q, k, v, deterministic=True), fn(q, k, v, key=getkey(),
                                                                      deterministic=True))
    dense = att.dense_attention(q, k, v)
    for name, opts in [("dense", {}), ("dot_product", {}), ("local", {"bucket_size": 16})]:
        out = att.get_attention_fn(name, **opts)(q, k, v, key=key, deterministic=False)
        np.testing.assert_allclose(out, dense, atol=1e-5)
    assert set(att.ATTENTION_FNS) == {"sinkhorn", "dense", "dot_product", "local"}

    def mine(q, k, v, *, key=None, deterministic=False):
        return q

    assert att.get_attention_fn(mine) is mine


def test_bad_inputs(getkey):
    q, k, v = qkv(getkey, length=12)
    with pytest.raises(ValueError, match="multiple of bucket_size=5"):
        att.sinkhorn_attention(q, k, v, bucket_size=5, noise=False)
    with pytest.raises(ValueError, match="multiple of bucket_size=5"):
        att.local_bucket_attention(q, k, v, bucket_size=5)
    with pytest.raises(ValueError, match="same shape"):
        att.sinkhorn_attention(q, k[:8], v, bucket_size=4, noise=False)
    with pytest.raises(ValueError, match="same shape"):
        att.dense_attention(q[0], k[0], v[0])
    with pytest.raises(ValueError, match="PRNG `key`"):
        att.sinkhorn_attention(q, k, v, bucket_size=4)
    with pytest.raises(ValueError, match="PRNG `key`"):
        att.get_attention_fn("sinkhorn", bucket_size=4)(q, k, v)
    with pytest.raises(ValueError, match="sort_weight"):
        att.sinkhorn_attention(q, k, v, bucket_size=4, noise=False, sort_net="simple")
    with pytest.raises(ValueError, match="sort_net must be"):
        att.sinkhorn_attention(q, k, v, bucket_size=4, noise=False, sort_net="lsh")
    with pytest.raises(NotImplementedError, match="causal"):
        att.sinkhorn_attention(q, k, v, bucket_size=4, noise=False, causal=True)
    with pytest.raises(ValueError, match="unknown attention"):
        att.get_attention_fn("reformer")
    with pytest.raises(ValueError, match="call argument"):
        att.get_attention_fn("sinkhorn", bucket_size=4, deterministic=True)
