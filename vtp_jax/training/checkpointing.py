"""Orbax checkpoints of the train state in ``workdir/checkpoints``, and ``workdir/config.json``.

A checkpoint is ``args.StandardSave`` over the plain dict ``TrainState.to_dict()``. Restoring
goes against the ``jax.eval_shape`` tree (with shardings), newest step first: a step that is
partial (no ``commit_success.txt``, e.g. the process was killed mid-save) or unreadable
(truncated file, missing item) is skipped and the previous step is tried; once a usable step
is found, one warning names what was wrong and the bad newer steps are moved aside to
``<step>.corrupt`` so that those steps can be saved again. If no step is usable,
:class:`CheckpointError` names the directory and each problem.
"""

import json
import os
import pathlib
import warnings

import jax
import orbax.checkpoint as ocp


COMMIT_MARKER = "commit_success.txt"
ITEM = "default"  # orbax's sub-directory for the single item of a step


class CheckpointError(RuntimeError):
    """No usable checkpoint although checkpoint directories exist."""


def checkpoint_dir(workdir: str | os.PathLike) -> pathlib.Path:
    """``workdir/checkpoints``."""
    return pathlib.Path(workdir).absolute() / "checkpoints"


def make_manager(workdir: str | os.PathLike, *, keep: int = 3, async_save=True):
    """Orbax manager for ``workdir/checkpoints`` keeping the last ``keep`` steps.

    The caller decides when to save: ``manager.save(step, args=ocp.args.StandardSave(tree),
    force=True)``; then ``manager.wait_until_finished()`` and ``manager.close()`` before exit.
    Async saves copy the arrays to host before returning, so donating the state afterwards
    is safe.
    """
    options = ocp.CheckpointManagerOptions(
        max_to_keep=keep, enable_async_checkpointing=async_save, create=True
    )
    return ocp.CheckpointManager(
        checkpoint_dir(workdir), options=options, item_handlers=ocp.StandardCheckpointHandler()
    )


def save_config(workdir: str | os.PathLike, config) -> pathlib.Path:
    """Writes ``config`` (ConfigDict or dict) as ``workdir/config.json``, atomically.

    Warns if a different config from an earlier run is already there (it is replaced).
    """
    if hasattr(config, "to_dict"):
        config = config.to_dict()
    text = json.dumps(config, indent=2, sort_keys=True, default=repr)
    path = pathlib.Path(workdir) / "config.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    if path.exists() and path.read_text() != text:
        warnings.warn(f"{path}: config differs from the one saved by a previous run; replacing")
    tmp = path.with_suffix(".json.tmp")
    tmp.write_text(text)
    os.replace(tmp, path)
    return path


def _step_dirs(directory: pathlib.Path) -> list[int]:
    if not directory.is_dir():
        return []
    return sorted((int(p.name) for p in directory.iterdir() if p.is_dir() and p.name.isdigit()),
                  reverse=True)


def has_checkpoint(workdir: str | os.PathLike) -> bool:
    """Whether ``workdir/checkpoints`` holds any step directory (usable or not)."""
    return bool(_step_dirs(checkpoint_dir(workdir)))


def _quarantine(directory: pathlib.Path, step: int) -> None:
    if jax.process_index() != 0:
        return
    target = directory / f"{step}.corrupt"
    suffix = 0
    while target.exists():
        suffix += 1
        target = directory / f"{step}.corrupt{suffix}"
    os.replace(directory / str(step), target)


def _try_restore(manager, step_dir: pathlib.Path, step: int, abstract_state: dict):
    """``(tree, None)`` or ``(None, what is wrong)``."""
    if not (step_dir / COMMIT_MARKER).exists():
        return None, f"no {COMMIT_MARKER} (partial write, e.g. killed while saving)"
    if not (step_dir / ITEM).is_dir():
        return None, f"missing item directory {ITEM!r}"
    try:
        tree = manager.restore(step, args=ocp.args.StandardRestore(abstract_state))
    except Exception as error:  # noqa: BLE001 - any failure means "unusable", reported
        return None, f"unreadable: {type(error).__name__}: {str(error)[:300]}"
    if int(jax.device_get(tree["step"])) != step:
        return None, f"holds state step {int(jax.device_get(tree['step']))}"
    return tree, None


def restore_latest(workdir: str | os.PathLike, abstract_state: dict, *, quarantine=True):
    """Restores the newest usable checkpoint in ``workdir/checkpoints``.

    Args:
        workdir: the run directory.
        abstract_state: the target tree (``TrainState.to_dict()`` of ``jax.eval_shape``
            leaves, with shardings), which fixes structure, shapes, dtypes and placement.
        quarantine: once a usable step is found, move the unusable newer step directories
            aside to ``<step>.corrupt`` (so the step can be saved again). Nothing is moved
            when no step is usable.

    Returns:
        ``(tree, step)``, or ``None`` if there is no checkpoint directory at all.

    Raises:
        CheckpointError: step directories exist but none can be restored (names the
            directory and what is wrong with each step).
    """
    directory = checkpoint_dir(workdir)
    steps = _step_dirs(directory)
    if not steps:
        return None
    # An explicit handler: single-item mode is not guessed from a (possibly broken) step dir.
    manager = ocp.CheckpointManager(
        directory, options=ocp.CheckpointManagerOptions(create=False),
        item_handlers=ocp.StandardCheckpointHandler(),
    )
    problems = []
    try:
        for step in steps:
            tree, problem = _try_restore(manager, directory / str(step), step, abstract_state)
            if problem is None:
                break
            problems.append(f"step {step}: {problem}")
    finally:
        manager.close()
    if problem is None:
        if problems:
            bad_steps = steps[: steps.index(step)]
            if quarantine:  # only once a usable step exists: never empty the directory
                for bad in bad_steps:
                    _quarantine(directory, bad)
            moved = f" (moved aside as {bad_steps[0]}.corrupt etc.)" if quarantine else ""
            warnings.warn(f"{directory}: skipping unusable checkpoint " + "; ".join(problems)
                          + f"{moved}; resuming from step {step} instead")
        return tree, step
    raise CheckpointError(
        f"no usable checkpoint in {directory}: " + "; ".join(problems)
        + ". Delete the directory to start from scratch, or fix/restore the files."
    )
