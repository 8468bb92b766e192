"""Tests for vtp_jax.models.layers (MaskedBatchNorm and the 3D blocks)."""

import functools

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jax.test_util import check_grads

from vtp_jax.models import kernel_cache
from vtp_jax.models.layers import (ConcatConv3d, Conv3DBlock, Deconv3DBlock, MaskedBatchNorm,
                                   MaxPool3D, Res3DBlock, count_params, conv3d)
from vtp_jax.ops import conv3d as conv3d_ops


pytestmark = pytest.mark.usefixtures("fast_compiles")


def _run(module, x, variables, mask=None, train=True):
    return module.apply(variables, x, mask, train=train, mutable=["batch_stats"])


def test_all_true_mask_equals_flax_batchnorm(getkey):
    x = jax.random.normal(getkey(), (3, 4, 2, 3, 5)) * 2.0 + 1.0
    ours, ref = MaskedBatchNorm(), nn.BatchNorm(momentum=0.9, epsilon=1e-5)
    v_ours = ours.init(getkey(), x, train=False)
    v_ref = ref.init(getkey(), x, use_running_average=True)
    y, s = _run(ours, x, v_ours, mask=jnp.ones(3, bool))
    y_ref, s_ref = ref.apply(v_ref, x, use_running_average=False, mutable=["batch_stats"])
    np.testing.assert_allclose(y, y_ref, atol=1e-5)
    for name in ("mean", "var"):
        np.testing.assert_allclose(s["batch_stats"][name], s_ref["batch_stats"][name],
                                   atol=1e-5)
    # Eval mode uses running statistics, like use_running_average=True.
    y_eval = ours.apply({**v_ours, **s}, x, train=False)
    y_ref_eval = ref.apply({**v_ref, **s_ref}, x, use_running_average=True)
    np.testing.assert_allclose(y_eval, y_ref_eval, atol=1e-5)
    y_none, _ = _run(ours, x, v_ours)
    np.testing.assert_allclose(y_none, y, atol=1e-6)


def test_masked_rows_do_not_change_statistics_or_outputs(getkey):
    x = jax.random.normal(getkey(), (5, 3, 3, 2, 4))
    mask = jnp.asarray([True, False, True, False, True])
    bn = MaskedBatchNorm()
    variables = bn.init(getkey(), x, train=False)
    y, stats = _run(bn, x, variables, mask=mask)
    # Garbage (huge values, NaN-free) in masked rows changes nothing for valid rows.
    x_bad = x.at[1].set(1e4).at[3].set(-7.0)
    y_bad, stats_bad = _run(bn, x_bad, variables, mask=mask)
    np.testing.assert_allclose(y_bad[mask], y[mask], atol=1e-6)
    np.testing.assert_allclose(stats_bad["batch_stats"]["var"], stats["batch_stats"]["var"])
    # Equal to plain BN over the valid rows only.
    y_sub, stats_sub = _run(bn, x[mask], variables)
    np.testing.assert_allclose(y[mask], y_sub, atol=1e-5)
    np.testing.assert_allclose(stats["batch_stats"]["mean"], stats_sub["batch_stats"]["mean"],
                               atol=1e-6)
    # Numpy reference of the statistics.
    xs = np.asarray(x)[np.asarray(mask)].reshape(-1, 4)
    np.testing.assert_allclose(stats["batch_stats"]["mean"], 0.1 * xs.mean(0), atol=1e-6)
    np.testing.assert_allclose(stats["batch_stats"]["var"], 0.9 + 0.1 * xs.var(0), atol=1e-6)


def test_no_valid_rows_keeps_running_stats(getkey):
    x = jax.random.normal(getkey(), (2, 2, 2, 2, 3))
    bn = MaskedBatchNorm()
    variables = bn.init(getkey(), x, train=False)
    y, stats = _run(bn, x, variables, mask=jnp.zeros(2, bool))
    np.testing.assert_allclose(stats["batch_stats"]["mean"], 0.0)
    np.testing.assert_allclose(stats["batch_stats"]["var"], 1.0)
    assert bool(jnp.all(jnp.isfinite(y)))


def test_unbiased_running_var_and_axis_name(getkey):
    x = jax.random.normal(getkey(), (4, 2, 2, 2, 3))
    bn = MaskedBatchNorm(unbiased_running_var=True)
    variables = bn.init(getkey(), x, train=False)
    _, stats = _run(bn, x, variables)
    xs = np.asarray(x).reshape(-1, 3)
    np.testing.assert_allclose(stats["batch_stats"]["var"], 0.9 + 0.1 * xs.var(0, ddof=1),
                               atol=1e-6)
    # Pooled over a vmapped axis == one BN over the concatenation.
    mask = jnp.asarray([True, False, True, True])
    pooled = MaskedBatchNorm(axis_name="b")
    xb, mb = x.reshape(2, 2, 2, 2, 2, 3), mask.reshape(2, 2)
    apply = jax.vmap(lambda xi, mi: pooled.apply(variables, xi, mi, train=True,
                                                 mutable=["batch_stats"]), axis_name="b")
    yb, sb = apply(xb, mb)
    # Each batch element sees the pooled statistics, so their updates are identical.
    sb = jax.tree.map(lambda a: a[0], sb)
    y, s = _run(MaskedBatchNorm(), x, variables, mask=mask)
    np.testing.assert_allclose(yb.reshape(x.shape)[mask], y[mask], atol=1e-5)
    np.testing.assert_allclose(sb["batch_stats"]["var"], s["batch_stats"]["var"], atol=1e-6)


def test_bad_mask_raises(getkey):
    bn = MaskedBatchNorm()
    x = jnp.zeros((3, 2, 2, 2, 1))
    with pytest.raises(ValueError, match="mask must be"):
        bn.init(getkey(), x, jnp.ones(2, bool), train=True)


def test_block_shapes_and_params(getkey):
    x = jnp.ones((2, 4, 4, 4, 3))
    for module, shape, params in [
        (Conv3DBlock(5, 3), (2, 4, 4, 4, 5), 3 * 27 * 5 + 5 + 10),
        (Res3DBlock(5), (2, 4, 4, 4, 5), (3 * 27 * 5 + 5) + (5 * 27 * 5 + 5) + (3 * 5 + 5) + 30),
        (Res3DBlock(3), (2, 4, 4, 4, 3), 2 * (3 * 27 * 3 + 3) + 12),
        (Deconv3DBlock(6), (2, 8, 8, 8, 6), 3 * 8 * 6 + 6 + 12),
    ]:
        variables = jax.eval_shape(lambda k, m=module: m.init(k, x, train=False), getkey())
        out = jax.eval_shape(lambda v, m=module: m.apply(v, x, train=False), variables)
        assert out.shape == shape
        assert count_params(variables["params"]) == params
    assert MaxPool3D(2).apply({}, x).shape == (2, 2, 2, 2, 3)


def test_v2v_init_statistics(getkey):
    x = jnp.ones((1, 4, 4, 4, 32))
    v = jax.jit(lambda k: Conv3DBlock(64, 3).init(k, x, train=False))(getkey())
    kernel = v["params"]["Conv_0"]["kernel"]
    assert abs(float(kernel.std()) - 0.001) < 1e-4
    np.testing.assert_array_equal(v["params"]["Conv_0"]["bias"], 0.0)
    t = jax.jit(lambda k: Conv3DBlock(64, 3, weight_init="torch").init(k, x, train=False))(
        getkey())
    bound = 1.0 / np.sqrt(32 * 27)
    assert float(jnp.abs(t["params"]["Conv_0"]["kernel"]).max()) <= bound + 1e-7
    assert float(jnp.abs(t["params"]["Conv_0"]["bias"]).max()) <= bound + 1e-7


@pytest.fixture
def small_winograd(monkeypatch):
    """Winograd from 128 voxels (not 2000), so that small volumes of 24-channel parts and
    16 outputs take it: the decoder's cases at a size quick to check."""
    monkeypatch.setattr(conv3d_ops, "WINOGRAD_MIN_VOXELS", 128)


@pytest.mark.parametrize("widths,apart", [((24, 24), True), ((12, 36), False)])
def test_concat_conv_is_the_conv_of_the_concatenation(getkey, small_winograd, widths, apart):
    """ConcatConv3d on [a | b] has conv3d's parameters on the concatenation (same names,
    shapes and initial values) and its outputs and gradients, whether it convolves the
    parts apart (both in the Winograd domain) or concatenates them (a 12-channel part is
    under Winograd's channel floor); apart, each part's transformed kernel is cached on
    its own."""
    parts = [jax.random.normal(getkey(), (1, 8, 8, 8, c)) for c in widths]
    assert conv3d_ops.convolves_parts_apart(
        parts, jnp.zeros((3, 3, 3, sum(widths), 16))) == apart
    whole = jnp.concatenate(parts, axis=-1)
    ours = ConcatConv3d(16, 3, weight_init="torch")
    ref = conv3d(16, 3, whole.shape[-1], init="torch")
    key = getkey()
    v_ours = jax.jit(lambda k: ours.init(k, parts))(key)
    v_ref = jax.jit(lambda k: ref.init(k, whole))(key)
    assert jax.tree.structure(v_ours) == jax.tree.structure(v_ref)
    for a, b in zip(jax.tree.leaves(v_ours), jax.tree.leaves(v_ref)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    want = jax.jit(ref.apply)(v_ref, whole)
    scale = float(jnp.abs(want).max())
    got = jax.jit(ours.apply)(v_ours, parts)
    np.testing.assert_allclose(np.asarray(got), np.asarray(want), rtol=1e-4, atol=5e-5 * scale)

    def loss(module, variables, x):
        return jnp.sum(jnp.sin(module.apply(variables, x)))

    g_ours = jax.jit(jax.grad(functools.partial(loss, ours), argnums=(0, 1)))(v_ours, parts)
    g_ref = jax.jit(jax.grad(functools.partial(loss, ref), argnums=(0, 1)))(v_ref, whole)
    g_ref_parts = jnp.split(g_ref[1], np.cumsum(widths)[:-1], axis=-1)
    for a, b in zip(jax.tree.leaves(g_ours), jax.tree.leaves((g_ref[0], g_ref_parts))):
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-3,
                                   atol=1e-4 * float(jnp.abs(b).max()))
    cached = kernel_cache.with_kernel_cache(ours, v_ours, parts)
    convs = sorted(cached.get(kernel_cache.KERNEL_CACHE, {}))
    # Concatenated, the thin 48 -> 16 conv takes the output products: nothing to cache.
    assert convs == (["KernelCachingConv_0", "KernelCachingConv_1"] if apart else [])
    np.testing.assert_allclose(np.asarray(jax.jit(ours.apply)(cached, parts)),
                               np.asarray(got), rtol=1e-5, atol=1e-6 * scale)


def test_concat_conv_grads_apart(getkey, small_winograd):
    """The apart form's gradients (parameters and both parts) against finite differences;
    reverse mode only, as the convs' custom backward supports."""
    parts = [jax.random.normal(getkey(), (1, 8, 8, 4, 24)) for _ in range(2)]
    conv = ConcatConv3d(16, 3, weight_init="torch")
    variables = conv.init(getkey(), parts)
    assert conv3d_ops.convolves_parts_apart(parts, variables["params"]["kernel"])
    check_grads(jax.jit(lambda p, a, b: conv.apply({"params": p}, [a, b])),
                (variables["params"], *parts), order=1, modes=("rev",), atol=5e-2,
                rtol=5e-2, eps=1e-2)


def test_conv_block_takes_channel_parts(getkey):
    """Conv3DBlock on [a, b] is Conv3DBlock on their concatenation (params, outputs)."""
    parts = [jax.random.normal(getkey(), (2, 4, 4, 4, c)) for c in (3, 2)]
    whole = jnp.concatenate(parts, axis=-1)
    block = Conv3DBlock(5, 3, weight_init="torch")
    key = getkey()
    v_parts = block.init(key, parts, train=False)
    v_whole = block.init(key, whole, train=False)
    for a, b in zip(jax.tree.leaves(v_parts), jax.tree.leaves(v_whole)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    y_parts, _ = _run(block, parts, v_parts)
    y_whole, _ = _run(block, whole, v_whole)
    np.testing.assert_allclose(np.asarray(y_parts), np.asarray(y_whole), atol=1e-5)
