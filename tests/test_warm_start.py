"""Warm starts and frozen modules (vtp_jax/training/warm_start.py)."""

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from vtp_jax.training import warm_start


def _tree(scale=1.0):
    return {"params": {"cpn": {"w": jnp.full((3, 2), scale)}, "head": {"w": jnp.full((2,), scale)}},
            "batch_stats": {"cpn": {"mean": jnp.full((2,), scale)},
                            "head": {"mean": jnp.full((2,), scale)}}}


def test_warm_start_copies_only_the_named_modules():
    source = _tree(5.0)
    init = warm_start.warm_start_init_fn(lambda key: _tree(1.0), source, source="src",
                                         modules=("cpn",))
    out = jax.jit(init)(jax.random.key(0))
    np.testing.assert_array_equal(out["params"]["cpn"]["w"], 5.0)
    np.testing.assert_array_equal(out["batch_stats"]["cpn"]["mean"], 5.0)
    np.testing.assert_array_equal(out["params"]["head"]["w"], 1.0)
    everything = warm_start.warm_start_init_fn(lambda key: _tree(1.0), source, source="src")
    np.testing.assert_array_equal(everything(None)["params"]["head"]["w"], 5.0)


def test_warm_start_shape_mismatch_names_source_module_and_leaf():
    source = _tree(5.0)
    source["params"]["cpn"]["w"] = jnp.zeros((4, 2))
    init = warm_start.warm_start_init_fn(lambda key: _tree(1.0), source, source="runs/x",
                                         modules=("cpn",))
    with pytest.raises(warm_start.WarmStartError, match=r"runs/x: params/cpn\['w'\].*\(3, 2\)"):
        init(None)


def test_warm_start_unknown_module_and_architecture_change_are_clear():
    init = warm_start.warm_start_init_fn(lambda key: _tree(), _tree(), source="runs/x",
                                         modules=("prn",))
    with pytest.raises(warm_start.WarmStartError, match="prn.*cpn"):
        init(None)
    source = _tree()
    source["params"]["cpn"] = {"other": jnp.zeros((3, 2))}
    init = warm_start.warm_start_init_fn(lambda key: _tree(), source, source="runs/x")
    with pytest.raises(warm_start.WarmStartError, match="different architecture"):
        init(None)


def test_frozen_module_gets_no_update_and_keeps_its_batch_stats():
    def loss_fn(params, batch_stats, batch, key, step):
        loss = jnp.sum(params["cpn"]["w"] ** 2) + jnp.sum((params["head"]["w"] - batch) ** 2)
        new_stats = jax.tree.map(lambda s: s + 1.0, batch_stats)
        return loss, (new_stats, {"loss": loss})

    tree = _tree(1.0)
    frozen_loss = warm_start.freeze_loss_fn(loss_fn, ("cpn",))
    tx = warm_start.freeze_optimizer(optax.adam(0.1), ("cpn",))
    opt_state = tx.init(tree["params"])

    @jax.jit
    def step(params, stats, opt_state):
        grads, (stats, _) = jax.grad(frozen_loss, has_aux=True)(params, stats, 3.0, None, 0)
        updates, opt_state = tx.update(grads, opt_state, params)
        return optax.apply_updates(params, updates), stats, grads

    params, stats, grads = step(tree["params"], tree["batch_stats"], opt_state)
    np.testing.assert_array_equal(grads["cpn"]["w"], 0.0)  # stop_gradient
    np.testing.assert_array_equal(params["cpn"]["w"], 1.0)
    np.testing.assert_array_equal(stats["cpn"]["mean"], 1.0)
    assert np.all(np.asarray(params["head"]["w"]) > 1.0)  # moves towards 3
    np.testing.assert_array_equal(stats["head"]["mean"], 2.0)
    # No Adam moments are kept for the frozen module.
    sizes = sum(x.size for x in jax.tree.leaves(opt_state) if hasattr(x, "size") and x.ndim)
    assert sizes == 2 * 2  # mu and nu of head/w only


def test_freeze_of_a_missing_module_is_an_error():
    tx = warm_start.freeze_optimizer(optax.adam(0.1), ("cnp",))
    with pytest.raises(warm_start.WarmStartError, match="train.freeze.*cnp"):
        tx.init(_tree()["params"])
