"""One training run (Sec. III-B): Adam on the MSE of the normalised master response, mini-batches of 100 series,
validation every epoch on held-out episodes, early stopping on the validation MSE. What a run writes and says is
its callbacks' (callbacks.py), so that the Trainer itself touches no file.

Repeatable: the weights are initialised from torch.manual_seed(seed) and epoch e shuffles with
numpy.random.default_rng((seed, e)), so a resumed run draws the same batches as an uninterrupted one; the optional
input noise (TrainConfig.input_noise) is drawn from the same generator.
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np
import torch

from kinova_bcil.config import DataConfig, ModelConfig, TrainConfig
from kinova_bcil.errors import LearningError
from kinova_bcil.learning.checkpoint import Checkpoint
from kinova_bcil.learning.dataset import Prepared
from kinova_bcil.learning.distributed import Shard
from kinova_bcil.learning.evaluation import evaluate
from kinova_bcil.learning.model import BcilLSTM, State
from kinova_bcil.learning.precision import mkldnn

# (inputs, targets, whether the LSTM state starts from zero), on the device: (B, T, 18) each
Batch = tuple[torch.Tensor, torch.Tensor, bool]


@dataclass(frozen=True)
class RunConfig:
    """What a run is, settled before it starts: its three configs, the device and the arithmetic it runs in, the
    data it learns from (saved in its checkpoints), and this process's place among torchrun's."""

    model: ModelConfig
    data: DataConfig
    train: TrainConfig
    device: torch.device
    precision: str  # "float32" or "bf16": what resolve_precision made of train.precision
    files: tuple[str, ...] = ()
    data_fingerprint: str = ""
    shard: Shard = field(default_factory=Shard)


class Diverged(LearningError):
    """An epoch's loss or weights became non-finite; `line(kept)` says so with what of the model folder is kept."""

    def __init__(self, epoch: int, what: str, value: float) -> None:
        self.epoch, self.what, self.value = epoch, what, value
        super().__init__(self.line(""))

    def line(self, kept: str) -> str:
        return (f"epoch {self.epoch}: the {self.what} became {self.value:g} (the weights diverged"
                f"{'; ' + kept if kept else ''}): lower --lr or set --clip-grad")


def _noisy(x: np.ndarray, tcfg: TrainConfig, rng: np.random.Generator) -> np.ndarray:
    """Training inputs plus Gaussian noise of std tcfg.input_noise times the channel group's
    tcfg.input_noise_scale (normalised units); x is (..., 18) = theta, dtheta, tau."""
    if tcfg.input_noise <= 0:
        return x
    std = tcfg.input_noise * np.repeat(np.asarray(tcfg.input_noise_scale, dtype=np.float64), x.shape[-1] // 3)
    return x + rng.normal(0.0, 1.0, x.shape) * std


class TrainedEpoch(NamedTuple):
    """What train_epoch() returns."""

    mse: float  # the mean training loss over the epoch's batches, all ranks together
    windows: int  # windows (or series) the epoch's batches held
    seconds: float  # its wall time, from before its batches were drawn


class Callback:
    """What a run does besides learning (write, log, report): Trainer.fit calls each hook of its callbacks in their
    order. The defaults do nothing."""

    def on_train_start(self, trainer: Trainer) -> None:
        """Before the first epoch (also when none is left to run)."""

    def on_epoch_start(self, trainer: Trainer) -> None:
        """An epoch, trainer.epoch, begins; its batches are not drawn yet."""

    def on_batch(self, trainer: Trainer, done: int, total: int) -> None:
        """`done` of the epoch's `total` batches are done (0: they are drawn)."""

    def on_epoch_end(self, trainer: Trainer, row: dict[str, float], improved: bool) -> None:
        """An epoch is done and `row` its line of trainer.history; `improved`: its validation MSE is a new best."""

    def on_train_end(self, trainer: Trainer) -> None:
        """The epochs are over, without an error."""


class Trainer:
    """A run's network, optimiser and stopping state, and its steps: `batches(epoch)`, `train_epoch()`,
    `validate()`, and `fit()`, which runs the epochs until max_epochs or the patience is spent.

    The network is initialised from the seed at construction (or from `init`'s weights: a warm start), then, when
    resuming, takes `prev`'s weights, optimiser state and history.
    """

    def __init__(self, run: RunConfig, data: Prepared, prev: Checkpoint | None = None,
                 callbacks: Sequence[Callback] = (), init: Checkpoint | None = None) -> None:
        self.run, self.data, self.callbacks = run, data, list(callbacks)
        torch.manual_seed(run.train.seed)
        self.model = BcilLSTM(run.model).to(run.device)
        if init is not None:  # a warm start: the weights only; the optimiser, the epochs and the history are new
            self.model.load_state_dict(init.model.state_dict())
        self.opt = torch.optim.Adam(self.model.parameters(), lr=run.train.lr)
        self.net: torch.nn.Module = self.model  # what the batches go through: the model, or DDP around it
        if run.shard.active:
            from torch.nn.parallel import DistributedDataParallel

            self.net = DistributedDataParallel(self.model)
        self.start_epoch, self.best_val, self.bad = 0, math.inf, 0
        self.history: list[dict[str, float]] = []
        self.best_epoch = 0
        self.resumed = prev is not None
        if prev is not None:
            self.model.load_state_dict(prev.model.state_dict())
            if prev.optimizer_state:
                self.opt.load_state_dict(prev.optimizer_state)
            self.start_epoch, self.best_val, self.bad = prev.epoch, prev.best_val, prev.bad_epochs
            self.history = list(prev.history)
            self.best_epoch = int(min(self.history, key=lambda r: r["val_mse"])["epoch"]) if self.history else 0
        self.epoch = self.start_epoch  # the epoch under way, or between epochs the last one done
        self.stopped = self.bad >= run.train.patience
        self._loss = torch.nn.MSELoss()

    @property
    def stopped_early(self) -> bool:
        """Whether the patience ran out before max_epochs."""
        return self.stopped and self.epoch < self.run.train.max_epochs

    def checkpoint(self) -> Checkpoint:
        """The run as it stands after `epoch`: what best.pt, last.pt and epoch_NNN.pt hold."""
        r = self.run
        return Checkpoint(
            model=self.model,
            x_norm=self.data.x_norm,
            y_norm=self.data.y_norm,
            model_cfg=r.model,
            data_cfg=r.data,
            train_cfg=r.train,
            epoch=self.epoch,
            best_val=self.best_val,
            bad_epochs=self.bad,
            history=self.history,
            fingerprint=r.data_fingerprint,
            files=list(r.files),
            precision=r.precision,
        )

    def lr(self, epoch: int) -> float:
        """Epoch `epoch`'s learning rate: lr, or with the cosine schedule from lr down to lr/20 over max_epochs (a
        noisy TBPTT loss settles instead of jumping between epochs)."""
        tcfg = self.run.train
        if tcfg.lr_schedule != "cosine":
            return tcfg.lr
        frac = (epoch - 1) / max(tcfg.max_epochs - 1, 1)
        return tcfg.lr * (0.05 + 0.95 * 0.5 * (1.0 + math.cos(math.pi * frac)))

    def batches(self, epoch: int) -> list[Batch]:
        """Epoch `epoch`'s mini-batches, in order, on the device: drawn (and noised) from default_rng((seed, epoch))
        alone, so that every rank, and a resumed run, draws the same ones."""
        tcfg, dcfg, ws = self.run.train, self.run.data, self.data.train
        rng = np.random.default_rng((tcfg.seed, epoch))

        def dev(a: np.ndarray) -> torch.Tensor:  # to the device once; the windows below are views of it
            return torch.from_numpy(a).to(device=self.run.device, dtype=torch.float32)

        chunks: list[Batch] = []
        if dcfg.stateful:
            # Truncated backpropagation through whole series: window after window of the same series, the
            # state carried (detached) from one to the next, so the network learns to run from t=0 on.
            for idx, length in ws.series_batches(rng.permutation(ws.n_series), tcfg.batch_size):
                x, y = ws.series_batch(idx, length)
                xt, yt = dev(_noisy(x, tcfg, rng)), dev(y)
                for c in range(0, length, dcfg.window):
                    chunks.append((xt[:, c : c + dcfg.window], yt[:, c : c + dcfg.window], c == 0))
        else:
            order = rng.permutation(len(ws))
            for i in range(0, len(order), tcfg.batch_size):
                x, y = ws.batch(order[i : i + tcfg.batch_size])
                chunks.append((dev(_noisy(x, tcfg, rng)), dev(y), True))
        return chunks

    def train_epoch(self) -> TrainedEpoch:
        """One epoch (the next: `epoch` + 1) of optimiser steps over its batches."""
        self.epoch += 1
        tcfg, shard, device = self.run.train, self.run.shard, self.run.device
        self.model.train()
        if tcfg.lr_schedule == "cosine":
            for group in self.opt.param_groups:
                group["lr"] = self.lr(self.epoch)
        t0 = time.perf_counter()
        for cb in self.callbacks:
            cb.on_epoch_start(self)
        chunks = self.batches(self.epoch)
        state: State | None = None
        # the epoch's loss is summed on the device: one host sync an epoch, not one a batch
        total = torch.zeros((), device=device)
        n_windows = 0
        for cb in self.callbacks:
            cb.on_batch(self, 0, len(chunks))
        for n_batches, (xb, yb, first) in enumerate(chunks, 1):
            if first:
                state = None
            # this rank's series of the batch, its loss weighted by its share (DDP averages the gradients)
            lo, hi = shard.rows(xb.shape[0])
            share = (hi - lo) / xb.shape[0]
            xt, yt = (xb[lo:hi], yb[lo:hi]) if hi > lo else (xb[:1], yb[:1])  # an empty shard weighs 0
            self.opt.zero_grad(set_to_none=True)
            with torch.autocast(device.type, dtype=torch.bfloat16, enabled=self.run.precision == "bf16"):
                pred, new_state = self.net(xt, state)
            loss = self._loss(pred.float(), yt) * share  # the loss and its gradient's start stay float32
            (loss * shard.world if shard.active else loss).backward()
            if tcfg.clip_grad is not None:
                torch.nn.utils.clip_grad_norm_(self.model.parameters(), tcfg.clip_grad)
            self.opt.step()
            if self.run.data.stateful:
                state = (new_state[0].detach().float(), new_state[1].detach().float())
            total += loss.detach()
            n_windows += xb.shape[0]
            for cb in self.callbacks:
                cb.on_batch(self, n_batches, len(chunks))
        if shard.active:  # the batch's loss is the sum of the ranks' weighted shares
            import torch.distributed as dist

            dist.all_reduce(total)
        seconds = time.perf_counter() - t0
        return TrainedEpoch(float(total) / max(len(chunks), 1), n_windows, seconds)

    def validate(self) -> float | None:
        """The validation MSE of the network as it is, or None without validation episodes."""
        if self.data.val is None:
            return None
        return evaluate(self.model, self.data.val, self.run.train.batch_size, self.run.device, self.run.data.stateful)

    def fit(self) -> None:
        """The epochs from `epoch` on, until max_epochs or the patience is spent.

        :raises Diverged: an epoch's training or validation loss, or a weight, is not finite
        """
        tcfg = self.run.train
        for cb in self.callbacks:
            cb.on_train_start(self)
        with mkldnn(True):  # oneDNN's LSTM kernels are the fast ones for batched training on CPU
            while self.epoch < tcfg.max_epochs and not self.stopped:
                train_mse, n_windows, seconds = self.train_epoch()
                epoch = self.epoch
                if not math.isfinite(train_mse):
                    raise Diverged(epoch, "training loss", train_mse)
                # Without validation episodes the stopping rule falls back to the training loss.
                val = self.validate()
                val_mse = train_mse if val is None else val
                finite = all(bool(torch.isfinite(p).all()) for p in self.model.parameters())
                if not math.isfinite(val_mse) or not finite:
                    raise Diverged(epoch, "validation loss", val_mse)
                improved = val_mse < self.best_val - tcfg.min_delta
                if improved:
                    self.best_val, self.bad, self.best_epoch = val_mse, 0, epoch
                else:
                    self.bad += 1
                row = {
                    "epoch": epoch,
                    "train_mse": train_mse,
                    "val_mse": val_mse,
                    "best_val_mse": self.best_val,
                    "lr": float(self.opt.param_groups[0]["lr"]),
                    "seconds": seconds,
                    "series_per_s": n_windows / seconds if seconds > 0 else 0.0,
                }
                self.history.append(row)
                self.stopped = self.bad >= tcfg.patience
                for cb in self.callbacks:
                    cb.on_epoch_end(self, row, improved)
        for cb in self.callbacks:
            cb.on_train_end(self)
