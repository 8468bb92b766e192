"""Metrics output: ``workdir/metrics.jsonl``, optional TensorBoard, a tqdm progress bar.

Only process 0 writes. TensorBoard is used when ``tensorboardX`` or ``tensorflow`` is
importable and silently skipped otherwise. On resume the JSONL file keeps only the records up
to the resumed step, so a killed run leaves no duplicate steps behind.
"""

import json
import math
import os
import pathlib
import time

import jax
import tqdm


def _tensorboard_writer(logdir: str):
    try:
        import tensorboardX  # noqa: PLC0415 - optional dependency

        return tensorboardX.SummaryWriter(logdir)
    except ImportError:
        pass
    try:
        import tensorflow as tf  # noqa: PLC0415 - optional dependency

        return tf.summary.create_file_writer(logdir)
    except ImportError:
        return None


class MetricsWriter:
    """Writes scalar metrics and drives the progress bar.

    Args:
        workdir: run directory (``metrics.jsonl`` and ``tensorboard/`` go there).
        total_steps: steps of the whole run (for the ETA).
        initial_step: step the run starts (or resumes) from.
        progress: show a tqdm bar (steps/s and ETA).
        tensorboard: try to write TensorBoard summaries too.
    """

    def __init__(self, workdir, *, total_steps: int, initial_step: int = 0, progress=True,
                 tensorboard=True):
        self.active = jax.process_index() == 0
        self.path = pathlib.Path(workdir) / "metrics.jsonl"
        self._tb = None
        self._bar = None
        if not self.active:
            return
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._truncate_after(initial_step)
        self._file = self.path.open("a")
        if tensorboard:
            self._tb = _tensorboard_writer(os.fspath(pathlib.Path(workdir) / "tensorboard"))
        if progress:
            self._bar = tqdm.tqdm(total=total_steps, initial=initial_step, unit="step",
                                  dynamic_ncols=True)

    def _truncate_after(self, step: int) -> None:
        if not self.path.exists():
            return
        kept = []
        for line in self.path.read_text().splitlines():
            try:
                if json.loads(line).get("step", 0) <= step:
                    kept.append(line)
            except json.JSONDecodeError:  # a line cut by a kill: drop it
                continue
        self.path.write_text("".join(f"{line}\n" for line in kept))

    def write(self, step: int, metrics: dict) -> None:
        """Appends ``{"step", "time", **metrics}`` (scalars) to the JSONL file and TensorBoard."""
        if not self.active:
            return
        values = {k: float(v) for k, v in metrics.items()}
        record = {"step": int(step), "time": time.time(), **values}
        clean = {k: (v if math.isfinite(v) else repr(v)) for k, v in record.items()}
        self._file.write(json.dumps(clean) + "\n")
        self._file.flush()
        if self._tb is not None:
            self._write_tensorboard(step, values)
        if self._bar is not None and "loss" in values:
            self._bar.set_postfix(loss=f"{values['loss']:.4g}", refresh=False)

    def _write_tensorboard(self, step: int, values: dict) -> None:
        if hasattr(self._tb, "add_scalar"):  # tensorboardX
            for name, value in values.items():
                self._tb.add_scalar(name, value, step)
            return
        import tensorflow as tf  # noqa: PLC0415

        with self._tb.as_default():
            for name, value in values.items():
                tf.summary.scalar(name, value, step=step)

    def advance(self, steps: int = 1) -> None:
        """Moves the progress bar by ``steps``."""
        if self._bar is not None:
            self._bar.update(steps)

    def close(self) -> None:
        if not self.active:
            return
        if self._bar is not None:
            self._bar.close()
        if self._tb is not None:
            self._tb.flush()
        self._file.close()
