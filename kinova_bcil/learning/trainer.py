"""The training phase's entry, train(): the data, the checkpoint to resume and the precision checked before anything
is created, then the model folder taken (folder.py) and a Trainer (training.py) run in it with the callbacks
that write the checkpoints, metrics.csv and TensorBoard's scalars and say the progress (callbacks.py).

What was defined here and moved to a module of its own is still importable from here (__all__).
"""

from __future__ import annotations

import contextlib
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import torch

from kinova_bcil.config import DataConfig, ModelConfig, TrainConfig
from kinova_bcil.errors import LearningError
from kinova_bcil.learning.callbacks import (
    METRICS_FIELDS,
    Checkpoints,
    MetricsCSV,
    Progress,
    ProgressReport,
    TensorBoard,
    Ticker,
)
from kinova_bcil.learning.checkpoint import (
    LEGACY_TORCH_MAGIC,
    SCHEMA,
    SCHEMA_VERSION,
    Checkpoint,
    load_checkpoint,
    not_torch_file,
    save_checkpoint,
    state_mismatch,
)
from kinova_bcil.learning.dataset import EpisodeLike, Prepared, prepare
from kinova_bcil.learning.distributed import Shard
from kinova_bcil.learning.evaluation import channel_rms, describe_rms, evaluate
from kinova_bcil.learning.folder import (
    OWN_FILES,
    OWN_PATTERNS,
    REPLACED,
    STAGING,
    holds_model,
    model_folder,
    model_folder_error,
    occupied_error,
)
from kinova_bcil.learning.precision import bf16_unavailable, mkldnn, pick_device, precision_line, resolve_precision
from kinova_bcil.learning.training import Callback, Diverged, RunConfig, Trainer
from kinova_bcil.learning.training import _noisy as _noisy  # tests/test_learning.py imports it from here

__all__ = [
    "LEGACY_TORCH_MAGIC",
    "METRICS_FIELDS",
    "OWN_FILES",
    "OWN_PATTERNS",
    "REPLACED",
    "SCHEMA",
    "SCHEMA_VERSION",
    "STAGING",
    "Checkpoint",
    "Progress",
    "Ticker",
    "TrainResult",
    "bf16_unavailable",
    "channel_rms",
    "describe_rms",
    "evaluate",
    "holds_model",
    "load_checkpoint",
    "mkldnn",
    "model_folder",
    "model_folder_error",
    "not_torch_file",
    "pick_device",
    "precision_line",
    "resolve_precision",
    "save_checkpoint",
    "state_mismatch",
    "train",
]


@dataclass
class TrainResult:
    out_dir: Path
    epochs_run: int
    best_val: float
    best_epoch: int
    stopped_early: bool
    history: list[dict[str, float]] = field(default_factory=list)
    # best.pt's RMS error per output channel on the validation episodes, in SI units (channel_rms); None without
    # validation episodes
    val_rms: list[float] | None = None
    precision: str = "float32"  # the arithmetic that ran: "float32" or "bf16"


def train(
    episodes: Sequence[EpisodeLike],
    out_dir: Path | str,
    model_cfg: ModelConfig | None = None,
    data_cfg: DataConfig | None = None,
    train_cfg: TrainConfig | None = None,
    *,
    files: Sequence[str] = (),
    data_fingerprint: str = "",
    resume: bool = False,
    force: bool = False,
    progress: Progress | None = None,
    tick: Ticker | None = None,
    shard: Shard | None = None,
    init: Path | str | None = None,
) -> TrainResult:
    """Train, validate each epoch, stop early, write best.pt / last.pt / metrics.csv into out_dir.

    Nothing is created before the data, the checkpoint to resume and the precision are checked; the folder is
    locked while training.

    :param resume: continue from out_dir/last.pt
    :param force: replace the model in an occupied folder (otherwise refused)
    :param progress: receives the progress lines (an estimate of the wall time after the first batches, one line
        an epoch)
    :param tick: receives (what, done, total) for progress bars: "batches" each batch, "epochs" each epoch
    :param shard: this process's rank among torchrun's (learning.distributed); rank 0 alone writes and reports
    :param init: a warm start: a checkpoint whose weights and normalisers the run starts from, with a fresh
        optimiser and its own epochs (the model configuration must be the checkpoint's); not with `resume`
    :raises LearningError: bad data, folder, checkpoint or precision; a loss that turns non-finite
    """
    out = Path(out_dir)
    if init is not None and resume:
        raise LearningError("a warm start (init) and resume exclude each other: resume continues last.pt")
    if (why := model_folder_error(out_dir)) is not None:
        raise LearningError(why)
    if (why := occupied_error(out, resume, force)) is not None:
        raise LearningError(why)
    say = progress or (lambda _s: None)
    last_path = out / "last.pt"

    prev: Checkpoint | None = None
    if resume:
        if not last_path.is_file():
            raise LearningError(f"{out}: no last.pt to resume from")
        prev = load_checkpoint(last_path)
        if data_fingerprint and prev.fingerprint and prev.fingerprint != data_fingerprint:
            raise LearningError(f"{last_path}: was trained on other data files (fingerprint differs); cannot resume")
        # The run's identity comes from the checkpoint; only the epoch budget and the device may change on resume.
        model_cfg, data_cfg = prev.model_cfg, prev.data_cfg
        new = train_cfg or prev.train_cfg
        train_cfg = prev.train_cfg.model_copy(update={"max_epochs": new.max_epochs, "device": new.device})
    mcfg = model_cfg or ModelConfig()
    dcfg = data_cfg or DataConfig()
    tcfg = train_cfg or TrainConfig()
    start: Checkpoint | None = None
    if init is not None:
        if not Path(init).is_file():
            raise LearningError(f"{init}: no such checkpoint to start from")
        start = load_checkpoint(init)
        if start.model_cfg != mcfg:
            raise LearningError(f"{init}: its network ({start.model_cfg.num_layers} x {start.model_cfg.hidden_size}) "
                                f"is not the one configured ({mcfg.num_layers} x {mcfg.hidden_size})")

    if tcfg.threads is not None:
        torch.set_num_threads(tcfg.threads)
    shard = shard or Shard()
    device = pick_device(tcfg.device)
    if shard.active and device.type == "cuda":
        device = torch.device("cuda", shard.local_rank)
    precision = resolve_precision(tcfg.precision, device)
    data: Prepared = prepare(episodes, dcfg, None if start is None else (start.x_norm, start.y_norm))
    if data.train.x.shape[1] != mcfg.input_size or data.train.y.shape[1] != mcfg.output_size:
        raise LearningError(
            f"data have {data.train.x.shape[1]} inputs / {data.train.y.shape[1]} outputs, "
            f"model expects {mcfg.input_size} / {mcfg.output_size}"
        )
    run = RunConfig(model=mcfg, data=dcfg, train=tcfg, device=device, precision=precision, files=tuple(files),
                    data_fingerprint=data_fingerprint, shard=shard)
    with model_folder(out, resume, force) if shard.writer else contextlib.nullcontext(out) as where:
        # the other ranks compute, but write and say nothing
        callbacks: list[Callback] = [Checkpoints(where), MetricsCSV(where), TensorBoard(where),
                                     ProgressReport(say, tick or (lambda _w, _d, _t: None))] if shard.writer else []
        res = _run(run, data, prev, where, callbacks, say, replacing=out if where != out else None, init=start)
    res.out_dir = out  # where the model is now, also when it was trained beside the one it replaced
    return res


def _run(run: RunConfig, data: Prepared, prev: Checkpoint | None, out: Path, callbacks: Sequence[Callback],
         say: Progress, replacing: Path | None, init: Checkpoint | None = None) -> TrainResult:
    """The epochs, writing into `out`; `replacing`: the model folder whose model a complete run replaces (--force),
    which an incomplete one leaves as it was."""
    trainer = Trainer(run, data, prev, callbacks, init=init)
    try:
        trainer.fit()
    except Diverged as e:
        if replacing is not None:
            kept = f"{replacing} keeps its earlier model"
        else:
            saved = e.epoch - 1 if (out / "last.pt").is_file() else 0
            kept = f"last.pt holds epoch {saved}" if saved else "nothing was saved"
        raise LearningError(e.line(kept)) from None
    best_path, tcfg = out / "best.pt", run.train
    val_rms = None
    if data.val is not None and run.shard.writer and best_path.is_file():
        best = load_checkpoint(best_path).model.to(run.device)
        val_rms = channel_rms(best, data.val, data.y_norm, tcfg.batch_size, run.device, run.data.stateful).tolist()
        say(describe_rms(val_rms))
    return TrainResult(
        out_dir=out,
        epochs_run=trainer.epoch - trainer.start_epoch,
        best_val=trainer.best_val,
        best_epoch=trainer.best_epoch,
        stopped_early=trainer.stopped_early,
        history=trainer.history,
        val_rms=val_rms,
        precision=run.precision,
    )
