"""The generic training loop: one jitted, donated train step; checkpoint/resume; logging.

Model-agnostic: the model enters through ``init_fn`` and ``loss_fn`` and the data through
``batch_fn``, so the same loop trains the toy model of the tests and VoxelPose/VTP.

Reproducibility: the root key ``jax.random.key(seed)`` is split once into ``init_key`` and
``loop_key``; step ``s`` uses ``fold_in(loop_key, s)`` and ``batch_fn(s)``, and the state holds
no RNG, so an interrupted and resumed run computes exactly what an uninterrupted run does.

Interruption: SIGTERM or SIGINT lets the current step finish, saves a checkpoint and returns
the state (``state.step < num_steps`` tells the caller it was interrupted; entry points exit
0 and rerunning the same command resumes). A second signal raises ``KeyboardInterrupt``.
"""

import contextlib
import logging
import pathlib
import signal
import threading
import time
from collections.abc import Callable

import jax
import numpy as np
import optax
import orbax.checkpoint as ocp

from vtp_jax.training import checkpointing, guard, parallel
from vtp_jax.training.metrics_log import MetricsWriter
from vtp_jax.training.state import TrainState, run_init, trace_train_state


# loss_fn(params, batch_stats, batch, key, step) -> (loss, (new_batch_stats, metrics))
LossFn = Callable[..., tuple[jax.Array, tuple[dict, dict]]]


def make_train_step(loss_fn: LossFn, tx: optax.GradientTransformation):
    """``train_step(state, batch, loop_key) -> (state, metrics)``, pure, to be jitted once.

    The step key is ``fold_in(loop_key, state.step)``. A non-finite loss or gradient leaves
    params, batch_stats and opt_state unchanged (``guard.guarded_update``) but still advances
    ``state.step``. ``metrics`` holds the ``loss_fn`` metrics plus "loss", "grad_norm",
    "skipped" ([] bool) and the counters "skipped_steps" and "total_skipped".
    """

    def train_step(state: TrainState, batch: dict, loop_key: jax.Array):
        key = jax.random.fold_in(loop_key, state.step)

        def objective(params):
            return loss_fn(params, state.batch_stats, batch, key, state.step)

        grad_fn = jax.value_and_grad(objective, has_aux=True)
        (loss, (batch_stats, metrics)), grads = grad_fn(state.params)
        finite = guard.all_finite(loss, grads)

        def update():
            updates, opt_state = tx.update(grads, state.opt_state, state.params)
            return optax.apply_updates(state.params, updates), batch_stats, opt_state

        new_state = guard.guarded_update(state, finite, update)
        metrics = {
            **metrics,
            "loss": loss,
            "grad_norm": optax.tree.norm(grads),
            "skipped": ~finite,
            "skipped_steps": new_state.skipped_steps,
            "total_skipped": new_state.total_skipped,
        }
        return new_state, metrics

    return train_step


class _StopRequest:
    """SIGTERM/SIGINT handler: the first signal asks the loop to stop after the step."""

    def __init__(self):
        self.signal_name = None

    def __call__(self, signum, frame):
        if self.signal_name is not None:
            raise KeyboardInterrupt(f"second signal ({signal.Signals(signum).name})")
        self.signal_name = signal.Signals(signum).name
        logging.warning("%s received: finishing the current step, then saving", self.signal_name)

    @contextlib.contextmanager
    def installed(self):
        if threading.current_thread() is not threading.main_thread():
            yield self  # signal handlers can only be set from the main thread
            return
        previous = {s: signal.signal(s, self) for s in (signal.SIGTERM, signal.SIGINT)}
        try:
            yield self
        finally:
            for s, handler in previous.items():
                signal.signal(s, handler)


def _window_means(history: list[dict]) -> dict:
    """Means over a logging window, ignoring skipped steps (their loss is NaN)."""
    good = [h for h in history if not h["skipped"]] or history
    means = {k: float(np.mean([h[k] for h in good])) for k in good[0] if k != "skipped"}
    means["skipped"] = float(sum(bool(h["skipped"]) for h in history))
    return means


def train(
    *,
    workdir,
    init_fn: Callable,
    loss_fn: LossFn,
    batch_fn: Callable[[int], dict],
    tx: optax.GradientTransformation,
    num_steps: int,
    batch_size: int,
    seed: int = 0,
    checkpoint_every: int = 1000,
    keep: int = 3,
    max_consecutive_skips: int = 10,
    eval_fn: Callable[[TrainState], dict] | None = None,
    eval_every: int | None = None,
    config=None,
    log_every: int = 100,
    mesh: jax.sharding.Mesh | None = None,
    progress: bool = True,
) -> TrainState:
    """Trains for ``num_steps`` steps, resuming from the latest checkpoint in ``workdir``.

    Args:
        workdir: run directory: ``checkpoints/``, ``config.json``, ``metrics.jsonl``.
        init_fn: ``init_fn(key) -> {"params": ..., "batch_stats": ...}``.
        loss_fn: ``loss_fn(params, batch_stats, batch, key, step) -> (loss, (new_batch_stats,
            metrics))``, metrics a dict of [] scalars; ``key`` is for dropout etc.
        batch_fn: ``batch_fn(step) -> dict`` of numpy arrays with leading axis
            ``batch_size // jax.process_count()``, deterministic in ``step``.
        tx: the optimiser (``optim.make_optimizer``).
        num_steps: total train steps of the run (resumed runs count from 0 too).
        batch_size: global batch size (for messages naming sample indices).
        seed: root PRNG seed.
        checkpoint_every: save every this many steps (and always at the end / on a signal).
        keep: number of checkpoints kept.
        max_consecutive_skips: stop with ``guard.NonFiniteLossError`` after this many
            consecutive non-finite steps.
        eval_fn: optional ``eval_fn(state) -> dict`` of scalars, logged with an "eval/" prefix.
        eval_every: run ``eval_fn`` every this many steps (and at the end).
        config: ConfigDict or dict, written to ``workdir/config.json``.
        log_every: write window-averaged train metrics every this many steps.
        mesh: device mesh (default ``parallel.make_mesh()``: all devices, axis "batch").
        progress: show the tqdm progress bar.

    Returns:
        The final state; ``state.step < num_steps`` if a signal interrupted the run.

    Raises:
        guard.NonFiniteLossError: too many consecutive non-finite steps.
        checkpointing.CheckpointError: checkpoints exist in ``workdir`` but none is usable.
    """
    workdir = pathlib.Path(workdir)
    mesh = parallel.make_mesh() if mesh is None else mesh
    replicated = parallel.replicated(mesh)
    init_key, loop_key = jax.random.split(jax.random.key(seed))
    if config is not None and jax.process_index() == 0:
        checkpointing.save_config(workdir, config)

    init = trace_train_state(init_fn, tx, key=init_key, sharding=replicated)
    abstract = init.out_info  # TrainState of ShapeDtypeStructs (replicated)
    restored = checkpointing.restore_latest(workdir, abstract.to_dict())
    if restored is None:
        state = run_init(init, init_key)
    else:
        state = TrainState.from_dict(restored[0])
        # A warning so it shows at the default (quiet) verbosity of train.py.
        logging.warning("resuming from %s at step %d", workdir, restored[1])
    start = int(state.step)

    state_shardings = jax.tree.map(lambda _: replicated, abstract)
    step_fn = jax.jit(
        make_train_step(loss_fn, tx),
        in_shardings=(state_shardings, parallel.batch_sharding(mesh), replicated),
        out_shardings=(state_shardings, replicated),
        donate_argnums=0,
    )
    loop_key = parallel.replicate(loop_key, mesh)
    manager = checkpointing.make_manager(workdir, keep=keep)
    writer = MetricsWriter(workdir, total_steps=num_steps, initial_step=start, progress=progress)

    def save(step: int) -> None:
        if manager.latest_step() != step:
            manager.save(step, args=ocp.args.StandardSave(state.to_dict()), force=True)

    history: list[dict] = []
    window_start = time.perf_counter()

    def after_step(step: int, metrics: dict) -> None:
        # Called one step late, so reading the metrics does not stall the device pipeline.
        nonlocal window_start
        metrics = jax.device_get(metrics)
        guard.check_skips(step, int(metrics["skipped_steps"]),
                          max_consecutive=max_consecutive_skips, batch_size=batch_size)
        history.append(metrics)
        if (step + 1) % log_every == 0 or step + 1 == num_steps:
            now = time.perf_counter()
            means = _window_means(history)
            means["steps_per_sec"] = len(history) / max(now - window_start, 1e-9)
            writer.write(step + 1, means)
            history.clear()
            window_start = now

    pending = None
    stop = _StopRequest()
    try:
        with stop.installed():
            for step in range(start, num_steps):
                batch = parallel.shard_batch(batch_fn(step), mesh)
                state, metrics = step_fn(state, batch, loop_key)
                if pending is not None:
                    after_step(*pending)
                pending = (step, metrics)
                writer.advance()
                done = step + 1
                if done % checkpoint_every == 0 or stop.signal_name:
                    save(done)
                if eval_fn is not None and eval_every and done % eval_every == 0:
                    writer.write(done, {f"eval/{k}": v for k, v in eval_fn(state).items()})
                if stop.signal_name:
                    logging.warning("stopped by %s at step %d (checkpoint saved); rerun the "
                                    "same command to resume", stop.signal_name, done)
                    break
            if pending is not None:
                after_step(*pending)
            if int(state.step) == num_steps and num_steps > start:
                save(num_steps)
                if eval_fn is not None and eval_every and num_steps % eval_every:
                    writer.write(num_steps, {f"eval/{k}": v for k, v in eval_fn(state).items()})
    finally:
        manager.wait_until_finished()
        manager.close()
        writer.close()
    return state
