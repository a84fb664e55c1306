"""The checkpoint file (best.pt, last.pt, epoch_NNN.pt): plain containers torch.save writes and torch.load reads
with weights_only, so that loading one runs no code; a file of another kind or schema is one LearningError line.
"""

from __future__ import annotations

import io
import zipfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

from kinova_bcil.config import DataConfig, ModelConfig, TrainConfig
from kinova_bcil.errors import LearningError, first_line
from kinova_bcil.fileio import atomic_path
from kinova_bcil.learning.model import BcilLSTM
from kinova_bcil.learning.normalize import MinMaxNormalizer

SCHEMA = "kinova-bcil-lstm"
SCHEMA_VERSION = 1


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
