"""The generic loop on the toy model: resume == uninterrupted, kill/SIGTERM, one trace, logs."""

import json
import os
import pathlib
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

import _toy_train as toy
from vtp_jax.training import checkpointing


NUM_STEPS = 8
SCRIPT = pathlib.Path(__file__).with_name("_toy_train.py")
REPO = pathlib.Path(__file__).resolve().parents[2]


def _assert_identical(got: dict, want: dict):
    assert sorted(got) == sorted(want)
    for name in want:
        np.testing.assert_array_equal(got[name], want[name], err_msg=name)


@pytest.fixture(scope="module")
def reference(tmp_path_factory) -> dict:
    """Final state of an uninterrupted NUM_STEPS run, as flat arrays."""
    state = toy.run(tmp_path_factory.mktemp("reference"), num_steps=NUM_STEPS)
    return toy.flat_state(state)


def test_two_steps_save_restore_one_step_equals_three_steps(tmp_path):
    straight = toy.flat_state(toy.run(tmp_path / "straight", num_steps=3, checkpoint_every=100))
    first = toy.run(tmp_path / "split", num_steps=2, checkpoint_every=100)
    assert int(first.step) == 2
    assert checkpointing.restore_latest(tmp_path / "split", first.to_dict())[1] == 2
    resumed = toy.run(tmp_path / "split", num_steps=3, checkpoint_every=100)
    _assert_identical(toy.flat_state(resumed), straight)


def test_train_step_is_traced_once_and_logs(tmp_path):
    traces = []
    base_loss_fn = toy.make_loss_fn()

    def loss_fn(*args):
        traces.append(1)  # runs at trace time only
        return base_loss_fn(*args)

    evals = []
    config = {"model": {"width": 4}, "lr": 1e-4}
    toy.run(tmp_path, num_steps=5, checkpoint_every=2, loss_fn=loss_fn, log_every=2,
            eval_fn=lambda state: evals.append(int(state.step)) or {"score": 1.5},
            eval_every=2, config=config)
    assert len(traces) == 1
    assert evals == [2, 4, 5]
    records = [json.loads(line) for line in (tmp_path / "metrics.jsonl").read_text().splitlines()]
    train_steps = [r["step"] for r in records if "loss" in r]
    assert train_steps == [2, 4, 5]
    assert all(np.isfinite(r["loss"]) and r["skipped"] == 0 for r in records if "loss" in r)
    assert [r["step"] for r in records if "eval/score" in r] == [2, 4, 5]
    assert json.loads((tmp_path / "config.json").read_text()) == config
    assert sorted(p.name for p in (tmp_path / "checkpoints").iterdir()) == ["2", "4", "5"]


def _command(workdir, out, *extra) -> list[str]:
    return [sys.executable, str(SCRIPT), "--workdir", str(workdir), "--num_steps",
            str(NUM_STEPS), "--checkpoint_every", "2", "--out", str(out), *extra]


def _env() -> dict:
    # The persistent compilation cache (as in conftest) makes the second process skip XLA
    # compilation; the cached executable is the same program, so results stay bitwise equal.
    return {**os.environ, "JAX_PLATFORMS": "cpu",
            "JAX_COMPILATION_CACHE_DIR": str(REPO / ".jax_cache"),
            "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS": "0",
            "PYTHONPATH": os.pathsep.join([str(REPO), os.environ.get("PYTHONPATH", "")])}


def _start_and_wait_for_checkpoint(workdir, out) -> subprocess.Popen:
    """Starts a slow run and returns once it has committed at least one checkpoint."""
    process = subprocess.Popen(_command(workdir, out, "--sleep", "0.25"), env=_env(), cwd=REPO,
                               stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 60
    while not list(pathlib.Path(workdir).glob("checkpoints/*/commit_success.txt")):
        if process.poll() is not None or time.monotonic() > deadline:
            process.kill()
            pytest.fail(f"no checkpoint written; stderr:\n{process.communicate()[1]}")
        time.sleep(0.05)
    return process


def _finish(workdir, out) -> str:
    result = subprocess.run(_command(workdir, out), env=_env(), cwd=REPO, capture_output=True,
                            text=True, timeout=120)
    assert result.returncode == 0, result.stderr
    return result.stdout


def test_sigkill_then_rerun_matches_uninterrupted(tmp_path, reference):
    process = _start_and_wait_for_checkpoint(tmp_path / "run", tmp_path / "out.npz")
    process.send_signal(signal.SIGKILL)
    process.communicate()
    assert not (tmp_path / "out.npz").exists()  # really killed before the end
    assert "DONE step=8" in _finish(tmp_path / "run", tmp_path / "out.npz")
    _assert_identical(dict(np.load(tmp_path / "out.npz")), {"num_devices": 1, **reference})


def test_sigterm_saves_exits_zero_and_resumes(tmp_path, reference):
    process = _start_and_wait_for_checkpoint(tmp_path / "run", tmp_path / "out.npz")
    process.send_signal(signal.SIGTERM)
    stdout, stderr = process.communicate(timeout=60)
    assert process.returncode == 0, stderr
    assert "INTERRUPTED step=" in stdout and "SIGTERM received" in stderr
    stopped_at = int(stdout.split("INTERRUPTED step=")[1].split()[0])
    assert 0 < stopped_at < NUM_STEPS
    # The checkpoint of the step where it stopped was written (not only the periodic ones).
    assert (tmp_path / "run" / "checkpoints" / str(stopped_at) / "commit_success.txt").exists()
    # Resume in-process (the SIGKILL test covers rerunning the command) to keep the test fast.
    _assert_identical(toy.flat_state(toy.run(tmp_path / "run", num_steps=NUM_STEPS)), reference)
    steps = [json.loads(line)["step"]
             for line in (tmp_path / "run" / "metrics.jsonl").read_text().splitlines()]
    assert steps == list(range(1, NUM_STEPS + 1))  # no duplicates after the resume
