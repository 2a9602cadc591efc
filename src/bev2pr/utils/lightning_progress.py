"""Lightning's progress as plain lines, for logs written to a file (:mod:`bev2pr.utils.progress`)."""
from __future__ import annotations

import math
import sys
import time
from typing import IO, Any

from lightning.pytorch.callbacks.progress.progress_bar import ProgressBar

from bev2pr.utils.progress import clock


def _figure(v: Any) -> str:
    if hasattr(v, "item"):
        v = v.item()
    return f"{v:.4g}" if isinstance(v, float) else str(v)


class LineProgressBar(ProgressBar):
    """A Lightning progress bar that writes lines instead of redrawing a bar: every ``every_n_steps`` training
    steps, one at the end of each epoch (its steps, minutes and seconds a step, and the metrics logged with
    ``prog_bar=True``, those the bar shows), and one at the end of ``validate``, ``test`` and ``predict``.
    ``bev2pr bev|vpr`` use it when stdout or stderr is not a terminal
    (:func:`bev2pr.utils.progress.on_terminal`); give it in ``trainer.callbacks`` to have it anywhere.

    Args:
        every_n_steps: training steps between lines within an epoch (0: only the epoch's line).
        file: where to write (default stderr, as Lightning's bars).
    """

    def __init__(self, every_n_steps: int = 50, file: IO[str] | None = None) -> None:
        super().__init__()
        if isinstance(every_n_steps, bool) or not isinstance(every_n_steps, int) or every_n_steps < 0:
            raise ValueError(f"every_n_steps must be an integer ≥ 0, got {every_n_steps!r}")
        self.every_n_steps = every_n_steps
        self.file = file
        self._enabled = True
        self._start = 0.0
        self._done = 0  # training steps of this epoch

    def disable(self) -> None:
        self._enabled = False

    def enable(self) -> None:
        self._enabled = True

    @property
    def is_enabled(self) -> bool:
        """Whether lines are written (not on other ranks than zero, nor while Lightning disables the bar)."""
        return self._enabled

    def print(self, *args: Any, **kwargs: Any) -> None:
        print(*args, **{"file": self.file or sys.stderr, **kwargs})

    def _write(self, text: str) -> None:
        if self._enabled:
            print(text, file=self.file or sys.stderr, flush=True)

    def _metrics(self, trainer, pl_module) -> str:
        items = {k: v for k, v in self.get_metrics(trainer, pl_module).items() if k != "v_num"}
        return ", ".join(f"{k} {_figure(v)}" for k, v in items.items())

    def _timing(self, done: int, total: float, unit: str) -> str:
        elapsed = time.monotonic() - self._start
        parts = [f"{done}/{total:g} {unit}" if math.isfinite(total) else f"{done} {unit}", f"{clock(elapsed)} elapsed"]
        if done:
            if math.isfinite(total) and done < total:
                parts.append(f"{clock(elapsed / done * (total - done))} left")
            parts.append(f"{elapsed / done:.2f} s/{unit[:-2] if unit.endswith('ches') else unit.rstrip('s')}")
        return ", ".join(parts)

    def _epoch(self, trainer) -> str:
        of = f"/{trainer.max_epochs}" if (trainer.max_epochs or -1) > 0 else ""
        return f"Epoch {trainer.current_epoch + 1}{of}"

    def on_train_epoch_start(self, trainer, pl_module) -> None:
        self._start, self._done = time.monotonic(), 0

    def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx: int) -> None:
        done = self._done = batch_idx + 1
        if self.every_n_steps and done % self.every_n_steps == 0 and done < self.total_train_batches:
            line = f"{self._epoch(trainer)}: {self._timing(done, self.total_train_batches, 'steps')}"
            metrics = self._metrics(trainer, pl_module)
            self._write(line + (f", {metrics}" if metrics else ""))

    def on_train_epoch_end(self, trainer, pl_module) -> None:
        metrics = self._metrics(trainer, pl_module)
        line = f"{self._epoch(trainer)} done: {self._timing(self._done, self._done, 'steps')}"
        self._write(line + (f", {metrics}" if metrics else ""))

    def _start_eval(self, *_: Any) -> None:
        if self.trainer.state.fn != "fit":  # a fit's validation belongs to its epoch's time
            self._start = time.monotonic()

    on_validation_start = on_test_start = on_predict_start = _start_eval

    def _end_eval(self, what: str, total: float) -> None:
        trainer = self.trainer
        metrics = self._metrics(trainer, trainer.lightning_module)
        line = f"{what} done: {self._timing(int(total), total, 'batches')}"
        self._write(line + (f", {metrics}" if metrics else ""))

    def on_validation_end(self, trainer, pl_module) -> None:
        if trainer.state.fn == "validate" and not trainer.sanity_checking:
            self._end_eval("Validation", self.total_val_batches)

    def on_test_end(self, trainer, pl_module) -> None:
        self._end_eval("Test", sum(trainer.num_test_batches))

    def on_predict_end(self, trainer, pl_module) -> None:
        self._end_eval("Predict", sum(trainer.num_predict_batches))


__all__ = ["LineProgressBar"]
