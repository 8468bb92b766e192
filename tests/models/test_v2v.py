"""Tests for vtp_jax.models.v2v and vtp_jax.models.prn."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jaxpr_counts import count_primitive
from vtp_jax.models.layers import count_params
from vtp_jax.models.prn import PoseRegressionNet
from vtp_jax.models.v2v import V2VNet


pytestmark = pytest.mark.usefixtures("fast_compiles")


TINY = (4, 4, 8, 8)


def test_v2v_reference_param_count():
    variables = jax.eval_shape(
        lambda k: V2VNet(17).init(k, jnp.zeros((1, 8, 8, 8, 17)), train=False),
        jax.random.key(0))
    # PROTOCOLS 2.6: ~3.33 M for J = 17 (exact count of the torch module: 3,329,425).
    assert count_params(variables["params"]) == 3_329_425


def test_v2v_shapes_and_bad_input(getkey):
    net = V2VNet(2, widths=TINY)
    x = jnp.zeros((2, 8, 4, 12, 3))
    variables = jax.eval_shape(lambda k: net.init(k, x, train=False), getkey())
    out = jax.eval_shape(lambda v: net.apply(v, x, train=True, mutable=["batch_stats"]),
                         variables)
    assert out[0].shape == (2, 8, 4, 12, 2)
    with pytest.raises(ValueError, match="divisible by 4"):
        net.init(getkey(), jnp.zeros((1, 8, 6, 8, 3)), train=False)


def test_v2v_point_groups_reach_its_convs_and_change_no_value(getkey, monkeypatch):
    """``point_groups`` reaches every 3x3x3 conv (here all on Winograd's path, every level
    one x-group): more products, the same volumes."""
    from vtp_jax.ops import conv3d

    x = jax.random.uniform(getkey(), (1, 8, 8, 8, 3))
    nets = {g: V2VNet(2, widths=TINY, front_kernel=3, point_groups=g) for g in (1, 9)}
    # The parameters do not depend on how the convs run: init before the floors drop,
    # under jit (eager, the Winograd path compiles each of its many small ops apart).
    variables = jax.jit(lambda k: nets[1].init(k, x, train=False))(getkey())
    monkeypatch.setattr(conv3d, "WINOGRAD_MIN_CHANNELS", 1)
    monkeypatch.setattr(conv3d, "WINOGRAD_MIN_VOXELS", 1)

    def dots(net):
        return count_primitive(lambda v: net.apply(v, x, train=False), "dot_general",
                               variables)

    def volumes(net):
        return np.asarray(jax.jit(lambda v: net.apply(v, x, train=False))(variables))

    assert V2VNet(2).point_groups == 16
    assert dots(nets[9]) > dots(nets[1])
    np.testing.assert_allclose(volumes(nets[9]), volumes(nets[1]), rtol=1e-6, atol=1e-7)


def test_prn_masked_and_one_at_a_time(getkey):
    prn = PoseRegressionNet(3, widths=TINY)
    cubes = jax.random.uniform(getkey(), (4, 8, 8, 4, 3))
    valid = jnp.asarray([True, False, True, True])
    variables = jax.jit(lambda k: prn.init(k, cubes, valid, train=False))(getkey())
    # One train step to get non-trivial running statistics.
    train = jax.jit(lambda v, c: prn.apply(v, c, valid, train=True, mutable=["batch_stats"]))
    out, state = train(variables, cubes)
    np.testing.assert_array_equal(out[1], 0.0)
    assert out.shape == cubes.shape and bool(jnp.all(jnp.isfinite(out)))
    # Garbage in the invalid slot changes neither the statistics nor the valid outputs.
    out_bad, state_bad = train(variables, cubes.at[1].set(50.0))
    np.testing.assert_allclose(out_bad, out, atol=1e-6)
    jax.tree.map(lambda a, b: np.testing.assert_allclose(a, b, atol=1e-7), state, state_bad)
    # Eval: per-proposal == batched.
    variables = {**variables, **state}
    evaluate = jax.jit(lambda c, m: prn.apply(variables, c, m, train=False))
    batched = evaluate(cubes, valid)
    for p in range(4):
        single = evaluate(cubes[p:p + 1], valid[p:p + 1])
        np.testing.assert_allclose(single[0], batched[p], atol=1e-5)
