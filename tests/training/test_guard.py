"""Finite-loss guard: NaN batches skip the update, M in a row stop the loop with the step."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import _toy_train as toy
from vtp_jax.training import guard, loop, optim
from vtp_jax.training.state import create_train_state


@pytest.mark.parametrize(
    ("loss", "grads", "expected"),
    [
        (1.0, {"a": [1.0, 2.0], "b": 3.0}, True),
        (np.nan, {"a": [1.0, 2.0], "b": 3.0}, False),
        (1.0, {"a": [1.0, np.inf], "b": 3.0}, False),
        (1.0, {"a": [1.0, 2.0], "b": -np.inf}, False),
    ],
)
def test_all_finite(loss, grads, expected):
    grads = jax.tree.map(jnp.asarray, grads, is_leaf=lambda x: isinstance(x, list))
    assert bool(guard.all_finite(jnp.asarray(loss), grads)) is expected
    assert bool(jax.jit(guard.all_finite)(jnp.asarray(loss), grads)) is expected


def _step_fn_and_state():
    tx = optim.make_optimizer()
    state = create_train_state(toy.init_fn, tx, key=jax.random.key(0))
    return jax.jit(loop.make_train_step(toy.make_loss_fn(), tx)), state


def _copy(tree):
    return jax.tree.map(np.asarray, jax.device_get(tree))


def _tree_equal(a, b) -> bool:
    return all(jax.tree.leaves(jax.tree.map(np.array_equal, a, b)))


def test_nan_batch_skips_update_and_counts():
    step_fn, state = _step_fn_and_state()
    batch_fn = toy.make_batch_fn(4, nan_from=1)
    loop_key = jax.random.key(1)
    state, metrics = step_fn(state, batch_fn(0), loop_key)  # finite
    assert not bool(metrics["skipped"])
    before = _copy((state.params, state.batch_stats, state.opt_state))
    for expected in (1, 2):
        state, metrics = step_fn(state, batch_fn(expected), loop_key)  # NaN in the input
        assert bool(metrics["skipped"]) and not np.isfinite(float(metrics["loss"]))
        assert int(state.skipped_steps) == expected and int(state.total_skipped) == expected
        assert _tree_equal(_copy((state.params, state.batch_stats, state.opt_state)), before)
        assert int(state.step) == expected + 1  # the loop still moves to the next batch
    state, metrics = step_fn(state, toy.make_batch_fn(4)(3), loop_key)  # finite again
    assert not bool(metrics["skipped"])
    assert int(state.skipped_steps) == 0 and int(state.total_skipped) == 2
    assert not _tree_equal(_copy(state.params), before[0])


def test_check_skips_message_names_step_and_samples():
    guard.check_skips(5, 2, max_consecutive=3, batch_size=4)  # below the limit: no error
    with pytest.raises(guard.NonFiniteLossError, match=r"steps 3\.\.5.*samples 12\.\.15") as info:
        guard.check_skips(5, 3, max_consecutive=3, batch_size=4)
    assert (info.value.step, info.value.first_step) == (5, 3)
    assert info.value.batch_indices == range(12, 16)


def test_loop_stops_after_max_consecutive_skips(tmp_path):
    # NaN from step 3 on; the toy run allows 3 consecutive skips: steps 3, 4, 5 -> error.
    with pytest.raises(guard.NonFiniteLossError, match=r"steps 3\.\.5, first bad batch is step 3"
                       r" = samples 12\.\.15") as info:
        toy.run(tmp_path, num_steps=10, checkpoint_every=2,
                batch_fn=toy.make_batch_fn(4, nan_from=3))
    assert info.value.first_step == 3
    # Saves issued before the error were completed (wait_until_finished ran in `finally`).
    assert (tmp_path / "checkpoints" / "2" / "commit_success.txt").exists()
