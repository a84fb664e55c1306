"""What a training run leaves and says, as Trainer callbacks: the checkpoints, metrics.csv, TensorBoard's scalars,
the progress lines and the ticks of progress bars. train() gives them to the writing rank (rank 0) only.
"""

from __future__ import annotations

import csv
import io
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from kinova_bcil.errors import LearningError
from kinova_bcil.fileio import atomic_write_text
from kinova_bcil.learning.checkpoint import save_checkpoint
from kinova_bcil.learning.precision import precision_line
from kinova_bcil.learning.training import Callback, Trainer

Progress = Callable[[str], None]
# tick(what, done, total): "epochs" once an epoch, "batches" once a batch (0 at an epoch's start), for progress bars
Ticker = Callable[[str, int, int], None]

METRICS_FIELDS = ["epoch", "train_mse", "val_mse", "best_val_mse", "lr", "seconds", "series_per_s"]


class Checkpoints(Callback):
    """best.pt when the validation MSE improved and last.pt every epoch, both with the optimiser's state (to
    resume); epoch_NNN.pt, the weights alone, for the epochs of TrainConfig.snapshot_epochs."""

    def __init__(self, out: Path) -> None:
        self.out = out

    def on_epoch_end(self, trainer: Trainer, row: dict[str, float], improved: bool) -> None:
        if improved:
            save_checkpoint(self.out / "best.pt", trainer.checkpoint(), trainer.opt)
        save_checkpoint(self.out / "last.pt", trainer.checkpoint(), trainer.opt)
        if trainer.epoch in trainer.run.train.snapshot_epochs:
            save_checkpoint(self.out / f"epoch_{trainer.epoch:03d}.pt", trainer.checkpoint())


class MetricsCSV(Callback):
    """metrics.csv: a row of METRICS_FIELDS an epoch, the whole file rewritten atomically each epoch."""

    def __init__(self, out: Path) -> None:
        self.path = out / "metrics.csv"

    def on_epoch_end(self, trainer: Trainer, row: dict[str, float], improved: bool) -> None:
        _write_metrics(self.path, trainer.history)


class TensorBoard(Callback):
    """The training and validation MSE of each epoch as scalars in tb/, when tensorboard is installed."""

    def __init__(self, out: Path) -> None:
        self.out = out
        self.writer: Any = None

    def on_train_start(self, trainer: Trainer) -> None:
        self.writer = _tensorboard(self.out)

    def on_epoch_end(self, trainer: Trainer, row: dict[str, float], improved: bool) -> None:
        if self.writer is not None:
            self.writer.add_scalar("mse/train", row["train_mse"], trainer.epoch)
            self.writer.add_scalar("mse/val", row["val_mse"], trainer.epoch)

    def on_train_end(self, trainer: Trainer) -> None:
        if self.writer is not None:
            self.writer.close()


class ProgressReport(Callback):
    """The progress lines (what the run is, an estimate of its wall time after the first batches, one line an
    epoch, an early stop) to `say`, and the batches and epochs done to `tick`."""

    def __init__(self, say: Progress, tick: Ticker) -> None:
        self.say, self.tick = say, tick
        self._estimate_pending, self._t0, self._t_first = True, 0.0, 0.0

    def on_train_start(self, trainer: Trainer) -> None:
        data, run = trainer.data, trainer.run
        self.say(
            f"{len(data.train_names)} training / {len(data.val_names)} validation episodes; "
            f"{len(data.train)} training windows of {run.data.window} steps from {data.train.n_series} series; "
            f"device {run.device}; {precision_line(run.train.precision, run.precision, run.device)}"
        )
        if trainer.resumed:
            self.say(f"resuming after epoch {trainer.start_epoch} (best validation MSE {trainer.best_val:.3g})")

    def on_epoch_start(self, trainer: Trainer) -> None:
        self._t0 = time.perf_counter()

    def on_batch(self, trainer: Trainer, done: int, total: int) -> None:
        self.tick("batches", done, total)
        if self._estimate_pending and done > 0:  # the first batch sets oneDNN's kernels up: time the next three
            self._t_first = time.perf_counter() if done == 1 else self._t_first
            if done == min(4, total):
                self._estimate_pending = False
                measured = max(done - 1, 1)
                per = (time.perf_counter() - (self._t_first if done > 1 else self._t0)) / measured
                self.say(_estimate(per, measured, total, trainer.run.train.max_epochs - trainer.epoch + 1))

    def on_epoch_end(self, trainer: Trainer, row: dict[str, float], improved: bool) -> None:
        self.say(
            f"epoch {trainer.epoch}/{trainer.run.train.max_epochs}  train {row['train_mse']:.4g}  "
            f"val {row['val_mse']:.4g}{'  *' if improved else ''}  {row['series_per_s']:.0f} series/s"
        )
        self.tick("epochs", trainer.epoch, trainer.run.train.max_epochs)

    def on_train_end(self, trainer: Trainer) -> None:
        if trainer.stopped_early:
            self.say(f"stopped early: {trainer.run.train.patience} epochs without a better validation MSE")


def _estimate(per_batch: float, measured: int, per_epoch: int, epochs: int) -> str:
    """The wall time of `epochs` epochs of `per_epoch` batches at `per_batch` seconds (over `measured` batches)."""
    total = per_batch * per_epoch * epochs
    return (f"estimate: {total / 60:.1f} min for {epochs} epoch(s) of {per_epoch} batches at {per_batch:.2f} s a "
            f"batch (measured over {measured}; validation adds a little; early stopping may end it sooner)")


def _write_metrics(path: Path, history: Sequence[dict[str, float]]) -> None:
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=METRICS_FIELDS, lineterminator="\n")
    w.writeheader()
    for row in history:
        w.writerow({k: row.get(k, "") for k in METRICS_FIELDS})
    try:
        atomic_write_text(path, buf.getvalue())
    except OSError as e:  # a full disk, as for the checkpoints
        raise LearningError(f"cannot write {path}: {e.strerror or e}") from None


def _tensorboard(out_dir: Path) -> Any:
    try:
        from torch.utils.tensorboard import SummaryWriter
    except Exception:  # tensorboard is optional; the CSV always exists
        return None
    return SummaryWriter(log_dir=str(out_dir / "tb"))
