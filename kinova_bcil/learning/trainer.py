"""The training phase (Sec. III-B): Adam on the MSE of the normalised master response, mini-batches of 100 series.

Validation every epoch on held-out episodes, early stopping on the validation MSE, checkpoints `best.pt` and
`last.pt` in the output folder, `metrics.csv` rewritten atomically each epoch, resume from `last.pt`.

Repeatable: the weights are initialised from torch.manual_seed(seed) and epoch e shuffles with
numpy.random.default_rng((seed, e)), so a resumed run draws the same batches as an uninterrupted one; the optional
input noise (TrainConfig.input_noise) is drawn from the same generator.
"""

from __future__ import annotations

import contextlib
import csv
import io
import math
import time
import zipfile
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from kinova_bcil.config import DataConfig, ModelConfig, TrainConfig
from kinova_bcil.errors import LearningError, first_line
from kinova_bcil.fileio import atomic_path, atomic_write_text
from kinova_bcil.learning.dataset import EpisodeLike, Prepared, WindowSet, prepare
from kinova_bcil.learning.distributed import Shard
from kinova_bcil.learning.folder import (
    OWN_FILES,
    OWN_PATTERNS,
    holds_model,
    model_folder,
    model_folder_error,
    occupied_error,
)
from kinova_bcil.learning.model import BcilLSTM
from kinova_bcil.learning.normalize import MinMaxNormalizer
from kinova_bcil.learning.precision import bf16_unavailable, mkldnn, pick_device, precision_line, resolve_precision

# the names other modules, tests and benchmarks import from here, also those now defined in a module of their own
__all__ = [
    "METRICS_FIELDS",
    "OWN_FILES",
    "OWN_PATTERNS",
    "SCHEMA",
    "SCHEMA_VERSION",
    "Checkpoint",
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
    "pick_device",
    "precision_line",
    "resolve_precision",
    "save_checkpoint",
    "train",
]

SCHEMA = "kinova-bcil-lstm"
SCHEMA_VERSION = 1
METRICS_FIELDS = ["epoch", "train_mse", "val_mse", "best_val_mse", "lr", "seconds", "series_per_s"]


@dataclass
class Checkpoint:
    """Everything needed to run the policy or to resume training."""

    model: BcilLSTM
    x_norm: MinMaxNormalizer
    y_norm: MinMaxNormalizer
    model_cfg: ModelConfig
    data_cfg: DataConfig
    train_cfg: TrainConfig
    epoch: int
    best_val: float
    bad_epochs: int
    history: list[dict[str, float]]
    fingerprint: str
    files: list[str]
    optimizer_state: dict[str, Any] | None = None
    # the arithmetic the run really used ("float32" or "bf16"); train_cfg.precision is what was asked (maybe "auto")
    precision: str = "float32"

    @classmethod
    def untrained(cls, model: BcilLSTM, norm: MinMaxNormalizer) -> Checkpoint:
        """A checkpoint of `model` as it is, `norm` on both sides and no training behind it: for tests and benchmarks
        of the policy's arithmetic, where what the weights learnt does not matter."""
        return cls(model=model, x_norm=norm, y_norm=norm, model_cfg=model.cfg, data_cfg=DataConfig(),
                   train_cfg=TrainConfig(), epoch=0, best_val=0.0, bad_epochs=0, history=[], fingerprint="", files=[])


def save_checkpoint(path: Path, ck: Checkpoint, optimizer: torch.optim.Optimizer | None = None) -> None:
    """Plain containers only (tensors, numbers, strings, lists), so loading needs no pickle of our classes."""
    blob = {
        "schema": SCHEMA,
        "version": SCHEMA_VERSION,
        "model_state": {k: v.detach().cpu() for k, v in ck.model.state_dict().items()},
        "x_norm": ck.x_norm.to_dict(),
        "y_norm": ck.y_norm.to_dict(),
        "model_config": ck.model_cfg.model_dump(mode="json"),
        "data_config": ck.data_cfg.model_dump(mode="json"),
        "train_config": ck.train_cfg.model_dump(mode="json"),
        "epoch": ck.epoch,
        "best_val": ck.best_val,
        "bad_epochs": ck.bad_epochs,
        "history": ck.history,
        "fingerprint": ck.fingerprint,
        "files": ck.files,
        "precision": ck.precision,
        "optimizer_state": optimizer.state_dict() if optimizer is not None else ck.optimizer_state,
    }
    buf = io.BytesIO()
    torch.save(blob, buf)
    try:
        with atomic_path(path) as tmp:
            tmp.write_bytes(buf.getvalue())
    except OSError as e:
        raise LearningError(f"cannot write {path}: {e.strerror or e}") from None


# torch.save's format before 1.6 (no zip): a pickle that opens with this magic number; torch.load still reads it
LEGACY_TORCH_MAGIC = b"\x80\x02\x8a\x0a\x6c\xfc\x9c\x46\xf9\x20\x6a\xa8\x50\x19"


def not_torch_file(path: Path) -> str | None:
    """Why `path` is no file torch.save wrote (a zip archive with its data.pkl, or the legacy pickle), or None.

    Asked before torch.load, whose words for any other bytes are the unpickler's ("weights only load failed",
    "invalid load key") and would send a user looking for Python objects in a file that is just not a checkpoint."""
    with open(path, "rb") as f:
        head = f.read(len(LEGACY_TORCH_MAGIC))
    if head.startswith(LEGACY_TORCH_MAGIC):
        return None
    if not head:
        return "an empty file"
    if not head.startswith(b"PK\x03\x04"):
        return "not the zip archive torch.save writes"
    try:
        with zipfile.ZipFile(path) as z:
            names = z.namelist()
    except (zipfile.BadZipFile, OSError, ValueError):
        return "a zip archive cut short or damaged"
    if not any(n.endswith("/data.pkl") for n in names):
        return "a zip archive without torch's data.pkl"
    return None


def state_mismatch(model: torch.nn.Module, state: Any) -> str | None:
    """What of `state` does not fit `model`'s own state_dict, in one line (the first key of each kind and the counts),
    or None when load_state_dict would take it: torch's own message spans a line per key."""
    if not isinstance(state, dict):
        return f"model_state is a {type(state).__name__}, not a mapping of tensors"
    want = model.state_dict()
    missing = [k for k in want if k not in state]
    extra = [k for k in state if k not in want]
    wrong = [k for k in want if k in state and (
        not isinstance(state[k], torch.Tensor) or tuple(state[k].shape) != tuple(want[k].shape))]
    if not (missing or extra or wrong):
        return None
    parts = []
    if wrong:
        got = state[wrong[0]]
        has = f"shape {tuple(got.shape)}" if isinstance(got, torch.Tensor) else f"a {type(got).__name__}"
        parts.append(f"{wrong[0]} has {has}, the model needs {tuple(want[wrong[0]].shape)}")
    if missing:
        parts.append(f"{missing[0]} is missing")
    if extra:
        parts.append(f"{extra[0]} is not in the model")
    counts = ", ".join(f"{n} {what}" for n, what in ((len(wrong), "of the wrong shape"), (len(missing), "missing"),
                                                      (len(extra), "not in the model")) if n)
    return f"{'; '.join(parts)} ({counts}, of the {len(want)} tensors the model holds)"


def load_checkpoint(path: Path | str) -> Checkpoint:
    """Load a checkpoint; a missing file, another schema or version, or a malformed one is one LearningError line."""
    p = Path(path)
    if p.is_dir():
        p = p / "best.pt"
    if not p.is_file():
        raise LearningError(f"{p}: no such checkpoint")
    try:
        why = not_torch_file(p)
    except OSError as e:
        raise LearningError(f"{p}: cannot read: {e.strerror or e}") from None
    if why is not None:
        raise LearningError(f"{p}: not a torch checkpoint ({why})")
    try:
        blob = torch.load(p, map_location="cpu", weights_only=True)
    except Exception as e:
        first = first_line(e)
        if "weights only" in str(e).lower() or "weights_only" in str(e):
            # never relay torch's advice to load with weights_only=False: that runs whatever code the file holds
            first = "it holds Python objects beyond tensors and plain data, which are never loaded"
        raise LearningError(f"{p}: not a readable checkpoint ({first})") from None
    if not isinstance(blob, dict) or blob.get("schema") != SCHEMA:
        got = blob.get("schema") if isinstance(blob, dict) else type(blob).__name__
        raise LearningError(f"{p}: checkpoint schema is {got!r}, expected {SCHEMA!r}")
    if blob.get("version") != SCHEMA_VERSION:
        raise LearningError(
            f"{p}: checkpoint schema version {blob.get('version')!r}, this program reads version {SCHEMA_VERSION}"
        )
    try:
        mcfg = ModelConfig.model_validate(blob["model_config"])
        model = BcilLSTM(mcfg)
        mismatch = state_mismatch(model, blob["model_state"])
        if mismatch is not None:
            raise LearningError(f"the weights do not fit the model of its model_config ({mcfg.num_layers} x "
                                f"{mcfg.hidden_size} LSTM): {mismatch}")
        model.load_state_dict(blob["model_state"])
        return Checkpoint(
            model=model.eval(),
            x_norm=MinMaxNormalizer.from_dict(blob["x_norm"]),
            y_norm=MinMaxNormalizer.from_dict(blob["y_norm"]),
            model_cfg=mcfg,
            data_cfg=DataConfig.model_validate(blob["data_config"]),
            train_cfg=TrainConfig.model_validate(blob["train_config"]),
            epoch=int(blob["epoch"]),
            best_val=float(blob["best_val"]),
            bad_epochs=int(blob["bad_epochs"]),
            history=list(blob["history"]),
            fingerprint=str(blob["fingerprint"]),
            files=list(blob["files"]),
            optimizer_state=blob.get("optimizer_state"),
            precision=str(blob.get("precision", blob["train_config"].get("precision", "float32"))),
        )
    except LearningError as e:
        raise LearningError(f"{p}: {e}") from None
    except Exception as e:
        raise LearningError(f"{p}: malformed checkpoint: {first_line(e)}") from None


def _series_batches(ws: WindowSet, order: np.ndarray, batch_size: int) -> list[tuple[np.ndarray, int]]:
    """Batches of whole series for stateful training: (series indices, common length in whole windows)."""
    assert ws.bounds is not None
    out = []
    for i in range(0, len(order), batch_size):
        idx = order[i : i + batch_size]
        n_win = int(ws.bounds[idx, 1].min()) // ws.window
        if n_win > 0:
            out.append((idx, n_win * ws.window))
    return out


def _noisy(x: np.ndarray, tcfg: TrainConfig, rng: np.random.Generator) -> np.ndarray:
    """Training inputs plus Gaussian noise of std tcfg.input_noise times the channel group's
    tcfg.input_noise_scale (normalised units); x is (..., 18) = theta, dtheta, tau."""
    if tcfg.input_noise <= 0:
        return x
    std = tcfg.input_noise * np.repeat(np.asarray(tcfg.input_noise_scale, dtype=np.float64), x.shape[-1] // 3)
    return x + rng.normal(0.0, 1.0, x.shape) * std


def _eval_batches(ws: WindowSet, batch_size: int, stateful: bool) -> Iterator[tuple[np.ndarray, np.ndarray]]:
    """Evaluation batches of (inputs, targets): whole series from t=0 when stateful (how the policy runs in play),
    else the windows of `ws` in order, each from a zero state."""
    if stateful:
        for idx, length in _series_batches(ws, np.arange(ws.n_series), batch_size):
            yield ws.series_batch(idx, length)
    else:
        for i in range(0, len(ws), batch_size):
            yield ws.batch(np.arange(i, min(i + batch_size, len(ws))))


def evaluate(model: BcilLSTM, ws: WindowSet, batch_size: int, device: torch.device, stateful: bool = False) -> float:
    """Mean squared error (normalised units) over `ws`: its windows, or with `stateful` its whole series."""
    model.eval()
    total, count = 0.0, 0
    with torch.inference_mode():
        for x, y in _eval_batches(ws, batch_size, stateful):
            pred, _ = model(torch.from_numpy(x).to(device=device, dtype=torch.float32))
            yt = torch.from_numpy(y).to(device=device, dtype=torch.float32)
            total += float(torch.sum((pred - yt) ** 2))
            count += yt.numel()
    return total / max(count, 1)


def channel_rms(
    model: Callable[..., tuple[torch.Tensor, Any]],
    ws: WindowSet,
    y_norm: MinMaxNormalizer,
    batch_size: int,
    device: torch.device,
    stateful: bool = False,
) -> np.ndarray:
    """(C,) RMS error of the predictions on `ws`, per output channel, in the channel's own unit (rad, rad/s, Nm).

    The mean of the squared normalised errors over the channels is evaluate()'s MSE; this says where the error
    sits. It matters because the slave's law weighs the channels very differently: an angle error by J Kp (21
    Nm/rad on joint 1), a torque error by Kf (0.05), so a small MSE can hide an angle error that moves the arm.
    """
    if isinstance(model, torch.nn.Module):
        model.eval()
    sq = np.zeros(ws.y.shape[1])
    n = 0
    with torch.inference_mode():
        for x, y in _eval_batches(ws, batch_size, stateful):
            pred, _ = model(torch.from_numpy(x).to(device=device, dtype=torch.float32))
            d = pred.double().cpu().numpy().reshape(-1, y.shape[-1]) - y.reshape(-1, y.shape[-1])
            sq += np.sum(d * d, axis=0)
            n += d.shape[0]
    a, b = y_norm.bounds
    return np.sqrt(sq / max(n, 1)) * (y_norm.hi - y_norm.lo) / (b - a)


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


Progress = Callable[[str], None]
# tick(what, done, total): "epochs" once an epoch, "batches" once a batch (0 at an epoch's start), for progress bars
Ticker = Callable[[str, int, int], None]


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


def _estimate(per_batch: float, measured: int, per_epoch: int, epochs: int) -> str:
    """The wall time of `epochs` epochs of `per_epoch` batches at `per_batch` seconds (over `measured` batches)."""
    total = per_batch * per_epoch * epochs
    return (f"estimate: {total / 60:.1f} min for {epochs} epoch(s) of {per_epoch} batches at {per_batch:.2f} s a "
            f"batch (measured over {measured}; validation adds a little; early stopping may end it sooner)")


def _diverged(epoch: int, what: str, value: float, saved: int, replacing: Path | None = None) -> LearningError:
    if replacing is not None:
        kept = f"{replacing} keeps its earlier model"
    else:
        kept = f"last.pt holds epoch {saved}" if saved else "nothing was saved"
    return LearningError(f"epoch {epoch}: the {what} became {value:g} (the weights diverged; {kept}): "
                         "lower --lr or set --clip-grad")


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
    :raises LearningError: bad data, folder, checkpoint or precision; a loss that turns non-finite
    """
    out = Path(out_dir)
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

    if tcfg.threads is not None:
        torch.set_num_threads(tcfg.threads)
    shard = shard or Shard()
    device = pick_device(tcfg.device)
    if shard.active and device.type == "cuda":
        device = torch.device("cuda", shard.local_rank)
    precision = resolve_precision(tcfg.precision, device)
    data: Prepared = prepare(episodes, dcfg)
    if data.train.x.shape[1] != mcfg.input_size or data.train.y.shape[1] != mcfg.output_size:
        raise LearningError(
            f"data have {data.train.x.shape[1]} inputs / {data.train.y.shape[1]} outputs, "
            f"model expects {mcfg.input_size} / {mcfg.output_size}"
        )
    if not shard.writer:  # the other ranks compute, but write and say nothing
        say, tick = (lambda _s: None), None
    with model_folder(out, resume, force) if shard.writer else contextlib.nullcontext(out) as where:
        res = _train_loop(where, data, mcfg, dcfg, tcfg, prev, device, precision, files, data_fingerprint, say,
                          tick or (lambda _w, _d, _t: None), shard, replacing=out if where != out else None)
    res.out_dir = out  # where the model is now, also when it was trained beside the one it replaced
    return res


def _train_loop(
    out: Path,
    data: Prepared,
    mcfg: ModelConfig,
    dcfg: DataConfig,
    tcfg: TrainConfig,
    prev: Checkpoint | None,
    device: torch.device,
    precision: str,
    files: Sequence[str],
    data_fingerprint: str,
    say: Progress,
    tick: Ticker,
    shard: Shard,
    replacing: Path | None = None,
) -> TrainResult:
    """The epochs, writing into `out`; `replacing`: the model folder whose model a complete run replaces (--force),
    which an incomplete one leaves as it was."""
    last_path, best_path = out / "last.pt", out / "best.pt"
    estimate_pending, t_first = True, 0.0
    say(
        f"{len(data.train_names)} training / {len(data.val_names)} validation episodes; "
        f"{len(data.train)} training windows of {dcfg.window} steps from {data.train.n_series} series; "
        f"device {device}; {precision_line(tcfg.precision, precision, device)}"
    )

    torch.manual_seed(tcfg.seed)
    model = BcilLSTM(mcfg).to(device)
    opt = torch.optim.Adam(model.parameters(), lr=tcfg.lr)
    net: torch.nn.Module = model
    if shard.active:
        from torch.nn.parallel import DistributedDataParallel

        net = DistributedDataParallel(model)
    start_epoch, best_val, bad, history = 0, math.inf, 0, []
    best_epoch = 0
    if prev is not None:
        model.load_state_dict(prev.model.state_dict())
        if prev.optimizer_state:
            opt.load_state_dict(prev.optimizer_state)
        start_epoch, best_val, bad, history = prev.epoch, prev.best_val, prev.bad_epochs, list(prev.history)
        best_epoch = int(min(history, key=lambda r: r["val_mse"])["epoch"]) if history else 0
        say(f"resuming after epoch {start_epoch} (best validation MSE {best_val:.3g})")

    def snapshot(epoch: int) -> Checkpoint:
        return Checkpoint(
            model=model,
            x_norm=data.x_norm,
            y_norm=data.y_norm,
            model_cfg=mcfg,
            data_cfg=dcfg,
            train_cfg=tcfg,
            epoch=epoch,
            best_val=best_val,
            bad_epochs=bad,
            history=history,
            fingerprint=data_fingerprint,
            files=list(files),
            precision=precision,
        )

    tb = _tensorboard(out) if shard.writer else None
    loss_fn = torch.nn.MSELoss()
    stopped = bad >= tcfg.patience
    epoch = start_epoch
    with mkldnn(True):  # oneDNN's LSTM kernels are the fast ones for batched training on CPU
        while epoch < tcfg.max_epochs and not stopped:
            epoch += 1
            model.train()
            if tcfg.lr_schedule == "cosine":
                # from lr down to lr/20 over max_epochs: a noisy TBPTT loss settles instead of jumping between epochs
                frac = (epoch - 1) / max(tcfg.max_epochs - 1, 1)
                lr_now = tcfg.lr * (0.05 + 0.95 * 0.5 * (1.0 + math.cos(math.pi * frac)))
                for group in opt.param_groups:
                    group["lr"] = lr_now
            rng = np.random.default_rng((tcfg.seed, epoch))
            t0 = time.perf_counter()
            def dev(a: np.ndarray) -> torch.Tensor:  # to the device once; the windows below are views of it
                return torch.from_numpy(a).to(device=device, dtype=torch.float32)

            chunks: list[tuple[torch.Tensor, torch.Tensor, bool]] = []
            if dcfg.stateful:
                # Truncated backpropagation through whole series: window after window of the same series, the
                # state carried (detached) from one to the next, so the network learns to run from t=0 on.
                for idx, length in _series_batches(data.train, rng.permutation(data.train.n_series),
                                                   tcfg.batch_size):
                    x, y = data.train.series_batch(idx, length)
                    xt, yt = dev(_noisy(x, tcfg, rng)), dev(y)
                    for c in range(0, length, dcfg.window):
                        chunks.append((xt[:, c : c + dcfg.window], yt[:, c : c + dcfg.window], c == 0))
            else:
                order = rng.permutation(len(data.train))
                for i in range(0, len(order), tcfg.batch_size):
                    x, y = data.train.batch(order[i : i + tcfg.batch_size])
                    chunks.append((dev(_noisy(x, tcfg, rng)), dev(y), True))
            state = None
            # the epoch's loss is summed on the device: one host sync an epoch, not one a batch
            total = torch.zeros((), device=device)
            n_windows = 0
            tick("batches", 0, len(chunks))
            for n_batches, (xb, yb, first) in enumerate(chunks, 1):
                if first:
                    state = None
                # this rank's series of the batch, its loss weighted by its share (DDP averages the gradients)
                lo, hi = shard.rows(xb.shape[0])
                share = (hi - lo) / xb.shape[0]
                xt, yt = (xb[lo:hi], yb[lo:hi]) if hi > lo else (xb[:1], yb[:1])  # an empty shard weighs 0
                opt.zero_grad(set_to_none=True)
                with torch.autocast(device.type, dtype=torch.bfloat16, enabled=precision == "bf16"):
                    pred, new_state = net(xt, state)
                loss = loss_fn(pred.float(), yt) * share  # the loss and its gradient's start stay float32
                (loss * shard.world if shard.active else loss).backward()
                if tcfg.clip_grad is not None:
                    torch.nn.utils.clip_grad_norm_(model.parameters(), tcfg.clip_grad)
                opt.step()
                if dcfg.stateful:
                    state = (new_state[0].detach().float(), new_state[1].detach().float())
                total += loss.detach()
                n_windows += xb.shape[0]
                tick("batches", n_batches, len(chunks))
                if estimate_pending:  # the first batch sets oneDNN's kernels up: time the next three
                    t_first = time.perf_counter() if n_batches == 1 else t_first
                    if n_batches == min(4, len(chunks)):
                        estimate_pending = False
                        measured = max(n_batches - 1, 1)
                        per = (time.perf_counter() - (t_first if n_batches > 1 else t0)) / measured
                        say(_estimate(per, measured, len(chunks), tcfg.max_epochs - epoch + 1))
            n_batches = len(chunks)
            if shard.active:  # the batch's loss is the sum of the ranks' weighted shares
                import torch.distributed as dist

                dist.all_reduce(total)
            seconds = time.perf_counter() - t0
            train_mse = float(total) / max(n_batches, 1)
            saved = epoch - 1 if last_path.is_file() else 0
            if not math.isfinite(train_mse):
                raise _diverged(epoch, "training loss", train_mse, saved, replacing)
            # Without validation episodes the stopping rule falls back to the training loss.
            val_mse = (
                evaluate(model, data.val, tcfg.batch_size, device, dcfg.stateful) if data.val is not None else train_mse
            )
            if not math.isfinite(val_mse) or not all(bool(torch.isfinite(p).all()) for p in model.parameters()):
                raise _diverged(epoch, "validation loss", val_mse, saved, replacing)
            improved = val_mse < best_val - tcfg.min_delta
            if improved:
                best_val, bad, best_epoch = val_mse, 0, epoch
            else:
                bad += 1
            row = {
                "epoch": epoch,
                "train_mse": train_mse,
                "val_mse": val_mse,
                "best_val_mse": best_val,
                "lr": float(opt.param_groups[0]["lr"]),
                "seconds": seconds,
                "series_per_s": n_windows / seconds if seconds > 0 else 0.0,
            }
            history.append(row)
            if shard.writer:
                if improved:
                    save_checkpoint(best_path, snapshot(epoch), opt)
                save_checkpoint(last_path, snapshot(epoch), opt)
                if epoch in tcfg.snapshot_epochs:
                    save_checkpoint(out / f"epoch_{epoch:03d}.pt", snapshot(epoch))
                _write_metrics(out / "metrics.csv", history)
            if tb is not None:
                tb.add_scalar("mse/train", train_mse, epoch)
                tb.add_scalar("mse/val", val_mse, epoch)
            say(
                f"epoch {epoch}/{tcfg.max_epochs}  train {train_mse:.4g}  val {val_mse:.4g}"
                f"{'  *' if improved else ''}  {row['series_per_s']:.0f} series/s"
            )
            stopped = bad >= tcfg.patience
            tick("epochs", epoch, tcfg.max_epochs)
    if tb is not None:
        tb.close()
    if stopped and epoch < tcfg.max_epochs:
        say(f"stopped early: {tcfg.patience} epochs without a better validation MSE")
    val_rms = None
    if data.val is not None and shard.writer and best_path.is_file():
        best = load_checkpoint(best_path).model.to(device)
        val_rms = channel_rms(best, data.val, data.y_norm, tcfg.batch_size, device, dcfg.stateful).tolist()
        say(describe_rms(val_rms))
    return TrainResult(
        out_dir=out,
        epochs_run=epoch - start_epoch,
        best_val=best_val,
        best_epoch=best_epoch,
        stopped_early=stopped and epoch < tcfg.max_epochs,
        history=history,
        val_rms=val_rms,
        precision=precision,
    )


def describe_rms(rms: Sequence[float]) -> str:
    """One line of channel_rms's 18 values: theta in mrad, dtheta in mrad/s, tau in Nm, joints 0-5."""
    r = np.asarray(rms, dtype=np.float64)
    if r.shape != (18,):
        return f"validation RMS error per channel: {np.round(r, 4).tolist()}"
    th, dth, tau = (" ".join(f"{v:.2f}" for v in part) for part in (1e3 * r[:6], 1e3 * r[6:12], r[12:]))
    return f"validation RMS error of best.pt, joints 0-5: theta {th} mrad; dtheta {dth} mrad/s; tau {tau} Nm"
