"""Checkpoint save/restore, corrupt-checkpoint fallback and config.json (toy model, CPU)."""

import json
import pathlib

import jax
import ml_collections
import numpy as np
import orbax.checkpoint as ocp
import pytest

import _toy_train as toy
from vtp_jax.training import checkpointing, optim
from vtp_jax.training.state import TrainState, abstract_train_state, create_train_state


def _state(step: int) -> TrainState:
    tx = optim.make_optimizer()
    state = create_train_state(toy.init_fn, tx, key=jax.random.key(0))
    # Distinct values per step, so a restore from the wrong step is visible.
    params = jax.tree.map(lambda x: x + step, state.params)
    return state.replace(step=state.step + step, params=params)


def _abstract() -> dict:
    tx = optim.make_optimizer()
    return abstract_train_state(toy.init_fn, tx, key=jax.random.key(0)).to_dict()


def _save_steps(workdir, steps=(2, 4, 6)) -> dict:
    manager = checkpointing.make_manager(workdir, keep=5)
    states = {}
    for step in steps:
        states[step] = _state(step)
        manager.save(step, args=ocp.args.StandardSave(states[step].to_dict()), force=True)
    manager.wait_until_finished()
    manager.close()
    return states


def _assert_same(restored: dict, state: TrainState):
    got = jax.tree_util.tree_flatten_with_path(restored)[0]
    want = jax.tree_util.tree_flatten_with_path(state.to_dict())[0]
    assert [p for p, _ in got] == [p for p, _ in want]
    for (path, a), (_, b) in zip(got, want):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b), err_msg=str(path))


def test_restore_latest_round_trip(tmp_path):
    states = _save_steps(tmp_path)
    tree, step = checkpointing.restore_latest(tmp_path, _abstract())
    assert step == 6
    _assert_same(tree, states[6])
    # The optax state keeps its namedtuple types, so it plugs back into the optimiser.
    state = TrainState.from_dict(tree)
    assert type(state.opt_state[0]).__name__ == "ScaleByAdamState"


def test_no_checkpoint_returns_none(tmp_path):
    assert checkpointing.restore_latest(tmp_path, _abstract()) is None


def _truncate_data(step_dir: pathlib.Path):
    files = [p for p in step_dir.rglob("*") if p.is_file() and p.parent.name == "d"]
    assert files
    for path in files:
        path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])


@pytest.mark.parametrize(
    "corrupt",
    [
        pytest.param(_truncate_data, id="truncated-file"),
        pytest.param(lambda d: (d / "commit_success.txt").unlink(), id="no-commit-marker"),
        pytest.param(lambda d: (d / "default" / "_METADATA").unlink(), id="missing-metadata"),
        pytest.param(lambda d: __import__("shutil").rmtree(d / "default"), id="missing-item"),
    ],
)
def test_corrupt_latest_falls_back_to_previous(tmp_path, corrupt):
    states = _save_steps(tmp_path)
    corrupt(tmp_path / "checkpoints" / "6")
    match = r"skipping unusable checkpoint step 6: .*resuming from step 4"
    with pytest.warns(UserWarning, match=match):
        tree, step = checkpointing.restore_latest(tmp_path, _abstract())
    assert step == 4
    _assert_same(tree, states[4])
    # The bad step is moved aside so that step 6 can be saved again by the resumed run.
    assert not (tmp_path / "checkpoints" / "6").exists()
    assert (tmp_path / "checkpoints" / "6.corrupt").is_dir()
    manager = checkpointing.make_manager(tmp_path, keep=5)
    manager.save(6, args=ocp.args.StandardSave(states[6].to_dict()), force=True)
    manager.wait_until_finished()
    manager.close()
    assert checkpointing.restore_latest(tmp_path, _abstract())[1] == 6


def test_all_corrupt_raises_checkpoint_error(tmp_path):
    _save_steps(tmp_path, steps=(2, 4))
    _truncate_data(tmp_path / "checkpoints" / "4")
    (tmp_path / "checkpoints" / "2" / "commit_success.txt").unlink()
    with pytest.raises(checkpointing.CheckpointError) as info:
        checkpointing.restore_latest(tmp_path, _abstract())
    message = str(info.value)
    assert str(tmp_path / "checkpoints") in message
    assert "step 4: unreadable" in message and "step 2: no commit_success.txt" in message
    # Nothing is moved when no step is usable (a rerun must not silently start from scratch).
    assert sorted(p.name for p in (tmp_path / "checkpoints").iterdir()) == ["2", "4"]


def test_wrong_target_structure_is_a_checkpoint_error(tmp_path):
    _save_steps(tmp_path, steps=(2,))
    abstract = _abstract()
    abstract["params"] = {"other": jax.ShapeDtypeStruct((3,), np.float32)}
    with pytest.raises(checkpointing.CheckpointError, match="step 2: unreadable"):
        checkpointing.restore_latest(tmp_path, abstract)


def test_save_config_json(tmp_path):
    config = ml_collections.ConfigDict({"model": {"width": 4}, "lr": 1e-4, "name": "toy"})
    path = checkpointing.save_config(tmp_path, config)
    assert path == tmp_path / "config.json"
    assert json.loads(path.read_text()) == {"model": {"width": 4}, "lr": 1e-4, "name": "toy"}
    checkpointing.save_config(tmp_path, config)  # same config again: no warning
    config.lr = 2e-4
    with pytest.warns(UserWarning, match="config differs"):
        checkpointing.save_config(tmp_path, config)
    assert json.loads(path.read_text())["lr"] == 2e-4


def test_one_init_trace_gives_the_restore_target_and_the_state():
    """trace_train_state's out_info is the abstract state (the restore target) and
    run_init gives the same state as create_train_state."""
    from vtp_jax.training.state import run_init, trace_train_state

    tx = optim.make_optimizer()
    key = jax.random.key(0)
    traced = trace_train_state(toy.init_fn, tx, key=key)
    abstract = abstract_train_state(toy.init_fn, tx, key=key)
    assert jax.tree.structure(traced.out_info) == jax.tree.structure(abstract)
    for got, want in zip(jax.tree.leaves(traced.out_info), jax.tree.leaves(abstract)):
        assert (got.shape, got.dtype) == (want.shape, want.dtype)
    for got, want in zip(jax.tree.leaves(run_init(traced, key)),
                         jax.tree.leaves(create_train_state(toy.init_fn, tx, key=key))):
        np.testing.assert_array_equal(np.asarray(got), np.asarray(want))
