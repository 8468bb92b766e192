"""Tests for vtp_jax.models.attention: parameter counts, shapes, batching, RNG use, remat."""

import flax
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from vtp_jax.models import attention as mattn
from vtp_jax.ops import attention as att


def count(tree) -> int:
    return sum(int(np.prod(x.shape)) for x in jax.tree.leaves(tree))


def test_param_count_matches_protocols_2_6():
    # dim 256, 2 heads (Campus/Panoptic), 27000 tokens would be too slow: L is irrelevant.
    block = mattn.SinkhornTransformerBlock(256, 2, attention_options=(("bucket_size", 8),))
    shapes = jax.eval_shape(
        lambda: block.init(jax.random.key(0), jnp.zeros((16, 256)), deterministic=True)
    )["params"]
    attn = count(shapes["attn"])
    ff = count(shapes["ff_in"]) + count(shapes["ff_out"])
    norms = count(shapes["attn_norm"]) + count(shapes["ff_norm"])
    assert attn == 256 * 256 + 256 * 512 + 256 * 256 + 256 == 262_400  # "262 k"
    assert ff == 256 * 1024 + 1024 + 1024 * 256 + 256 == 525_568  # "526 k"
    assert norms == 1024  # "1 k"
    assert round((attn + ff + norms) / 1e6, 2) == 0.79  # PROTOCOLS: 0.788 M
    assert shapes["attn"]["to_q"]["kernel"].shape == (256, 256)
    assert "bias" not in shapes["attn"]["to_q"] and "bias" not in shapes["attn"]["to_kv"]
    assert shapes["attn"]["to_kv"]["kernel"].shape == (256, 512)


def _setup(getkey, **kw):
    opts = flax.core.FrozenDict({"bucket_size": 4, **kw})
    layer = mattn.SinkhornSelfAttention(8, 2, attention_options=opts)
    x = jax.random.normal(getkey(), (3, 16, 8))
    params = layer.init(jax.random.key(0), x[0], deterministic=True)
    return layer, params, x


def test_layer_matches_manual_projection_and_op(getkey):
    layer, params, x = _setup(getkey)
    p = params["params"]
    gkey = getkey()
    got = layer.apply(params, x[0], deterministic=False, rngs={"gumbel": gkey})
    q = (x[0] @ p["to_q"]["kernel"]).reshape(16, 2, 4)
    kv = x[0] @ p["to_kv"]["kernel"]
    k, v = kv[:, :8].reshape(16, 2, 4), kv[:, 8:].reshape(16, 2, 4)
    # the module draws its key with make_rng("gumbel"), i.e. a fold of the given key
    det = layer.apply(params, x[0], deterministic=True)
    out_det = att.sinkhorn_attention(q, k, v, bucket_size=4, noise=False).reshape(16, 8)
    np.testing.assert_allclose(det, out_det @ p["to_out"]["kernel"] + p["to_out"]["bias"][None],
                               atol=1e-5)
    assert float(jnp.abs(got - det).max()) > 1e-4  # noise is used when not deterministic
    again = layer.apply(params, x[0], deterministic=False, rngs={"gumbel": gkey})
    np.testing.assert_array_equal(got, again)
    other = layer.apply(params, x[0], deterministic=False, rngs={"gumbel": getkey()})
    assert float(jnp.abs(other - got).max()) > 1e-4


def test_batched_input_equals_loop_deterministic(getkey):
    layer, params, x = _setup(getkey)
    batched = jax.jit(lambda p, x: layer.apply(p, x, deterministic=True))(params, x)
    loop = jnp.stack([layer.apply(params, x[i], deterministic=True) for i in range(3)])
    np.testing.assert_allclose(batched, loop, atol=1e-5)
    noisy = layer.apply(params, x, deterministic=False, rngs={"gumbel": getkey()})
    assert noisy.shape == x.shape and bool(jnp.all(jnp.isfinite(noisy)))


def test_simple_sort_net_owns_weight(getkey):
    layer, params, x = _setup(getkey, sort_net="simple")
    assert params["params"]["sort_weight"].shape == (2, 8, 4)
    out = layer.apply(params, x, deterministic=True)
    assert out.shape == x.shape


def test_block_structure_and_remat(getkey):
    opts = (("bucket_size", 4),)
    x = jax.random.normal(getkey(), (16, 8))
    block = mattn.SinkhornTransformerBlock(8, 2, attention_options=opts)
    # Jitted throughout: eager init/apply dispatch the op's many small ops one by one.
    params = jax.jit(lambda k: block.init(k, x, deterministic=True))(jax.random.key(0))
    p = params["params"]

    def ln(t, s):
        mu, var = t.mean(-1, keepdims=True), t.var(-1, keepdims=True)
        return (t - mu) / jnp.sqrt(var + 1e-5) * s["scale"][None] + s["bias"][None]

    attn = mattn.SinkhornSelfAttention(8, 2, attention_options=opts)
    h = x + jax.jit(lambda p, t: attn.apply(p, t, deterministic=True))(
        {"params": p["attn"]}, ln(x, p["attn_norm"]))
    f = ln(h, p["ff_norm"]) @ p["ff_in"]["kernel"] + p["ff_in"]["bias"][None]
    f = 0.5 * f * (1 + jax.scipy.special.erf(f / jnp.sqrt(2.0)))  # exact GELU
    expected = h + f @ p["ff_out"]["kernel"] + p["ff_out"]["bias"][None]
    out = jax.jit(lambda p: block.apply(p, x, deterministic=True))(params)
    np.testing.assert_allclose(out, expected, atol=1e-5)

    plain = mattn.SinkhornTransformer(2, 8, 2, attention_options=opts)
    remat = mattn.SinkhornTransformer(2, 8, 2, attention_options=opts, remat=True)
    tparams = jax.jit(lambda k: plain.init(k, x, deterministic=True))(jax.random.key(1))
    assert jax.tree.structure(tparams) == jax.tree.structure(
        jax.eval_shape(lambda k: remat.init(k, x, deterministic=True), jax.random.key(1))
    )
    rngs = {"gumbel": getkey()}
    loss = lambda m: lambda p: jnp.sum(m.apply(p, x, deterministic=False, rngs=rngs) ** 2)  # noqa
    g_plain = jax.jit(jax.grad(loss(plain)))(tparams)  # jitted: eager grads are slow
    g_remat = jax.jit(jax.grad(loss(remat)))(tparams)
    for a, b in zip(jax.tree.leaves(g_plain), jax.tree.leaves(g_remat)):
        np.testing.assert_allclose(a, b, atol=1e-4, rtol=1e-4)


def test_attention_switch_by_name(getkey):
    x = jax.random.normal(getkey(), (16, 8))
    outs = {}
    for name, opts in [("dense", ()), ("dot_product", ()), ("local", (("bucket_size", 16),))]:
        layer = mattn.SinkhornSelfAttention(8, 2, attention=name, attention_options=opts)
        params = layer.init(jax.random.key(0), x, deterministic=True)
        outs[name] = layer.apply(params, x, deterministic=False)  # no gumbel rng needed
    np.testing.assert_allclose(outs["dense"], outs["dot_product"], atol=1e-5)
    np.testing.assert_allclose(outs["dense"], outs["local"], atol=1e-5)


def test_bad_inputs(getkey):
    layer, params, x = _setup(getkey)
    with pytest.raises(ValueError, match=r"rngs=\{'gumbel'"):
        layer.apply(params, x[0], deterministic=False)
    with pytest.raises(ValueError, match=r"x must be \[L, 8\]"):
        layer.apply(params, x[0, :, :4], deterministic=True)
    with pytest.raises(ValueError, match="multiple of bucket_size=4"):
        layer.apply(params, x[0, :15], deterministic=True)


def test_layer_norm_module_is_flax_layer_norm_with_its_parameters(getkey):
    import flax.linen as nn

    x = 2.0 * jax.random.normal(getkey(), (3, 10, 8)) + 1.0
    ours, flax_ln = mattn.LayerNorm(epsilon=1e-5), nn.LayerNorm(epsilon=1e-5)
    params = flax_ln.init(jax.random.key(0), x)
    # same parameter tree, so checkpoints written with nn.LayerNorm load unchanged
    assert jax.tree.structure(ours.init(jax.random.key(0), x)) == jax.tree.structure(params)
    params = jax.tree.map(lambda p: p + jax.random.normal(getkey(), p.shape), params)
    np.testing.assert_allclose(ours.apply(params, x), flax_ln.apply(params, x), atol=1e-5)
    weights = jax.random.normal(getkey(), x.shape)
    grad = lambda m: jax.grad(lambda p, x: jnp.sum(m.apply(p, x) * weights),  # noqa: E731
                              argnums=(0, 1))(params, x)
    for a, b in zip(jax.tree.leaves(grad(ours)), jax.tree.leaves(grad(flax_ln))):
        np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-5)


def test_single_example_batch_equals_vmapped_path(getkey):
    # B == 1 skips vmap (a speed path): same values and the same noise as vmap.
    q, k, v = (jax.random.normal(getkey(), (1, 16, 2, 4)) for _ in range(3))
    keys = jax.random.split(getkey(), 1)

    def one(q, k, v, key):
        return att.sinkhorn_attention(q, k, v, bucket_size=4, key=key)

    # Jitted: eagerly, the op's many small ops would each dispatch (and compile) alone.
    ours = jax.jit(lambda *a: mattn.per_example(one, *a))
    vmapped = jax.jit(jax.vmap(one))
    np.testing.assert_allclose(ours(q, k, v, keys), vmapped(q, k, v, keys), atol=1e-6)
    q2, k2, v2 = (jnp.concatenate([t, t]) for t in (q, k, v))
    keys2 = jnp.concatenate([keys, keys])
    np.testing.assert_allclose(ours(q2, k2, v2, keys2), vmapped(q2, k2, v2, keys2), atol=1e-6)
    det = lambda q, k, v, key: att.sinkhorn_attention(q, k, v, bucket_size=4,  # noqa: E731
                                                      noise=False)
    np.testing.assert_allclose(
        jax.jit(lambda *a: mattn.per_example(det, *a, None))(q, k, v),
        jax.jit(jax.vmap(det, in_axes=(0, 0, 0, None)))(q, k, v, None), atol=1e-6)


def test_gelu_is_the_exact_erf_gelu():
    import scipy.special

    x = np.linspace(-8.0, 8.0, 2001, dtype=np.float32)
    expected = 0.5 * x.astype(np.float64) * (1 + scipy.special.erf(x / np.sqrt(2.0)))
    np.testing.assert_allclose(mattn.gelu(jnp.asarray(x)), expected, atol=2e-6, rtol=1e-6)
    np.testing.assert_allclose(mattn.gelu(jnp.asarray(x)), jax.nn.gelu(x, approximate=False),
                               atol=2e-6)
    with jax.enable_x64(True):
        from jax.test_util import check_grads
        check_grads(jax.jit(mattn.gelu), (jnp.linspace(-4.0, 4.0, 17, dtype=jnp.float64),), order=2,
                    atol=1e-6, rtol=1e-6)
