"""How well a network predicts a WindowSet: the MSE in normalised units (validation, early stopping) and the RMS
error per output channel in its own unit (what the slave's law will feel).
"""

from __future__ import annotations

from collections.abc import Callable, Iterator, Sequence
from typing import Any

import numpy as np
import torch

from kinova_bcil.learning.dataset import WindowSet
from kinova_bcil.learning.model import BcilLSTM
from kinova_bcil.learning.normalize import MinMaxNormalizer


def _eval_batches(ws: WindowSet, batch_size: int, stateful: bool) -> Iterator[tuple[np.ndarray, np.ndarray]]:
    """Evaluation batches of (inputs, targets): whole series from t=0 when stateful (how the policy runs in play),
    else the windows of `ws` in order, each from a zero state."""
    if stateful:
        for idx, length in ws.series_batches(np.arange(ws.n_series), batch_size):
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


def describe_rms(rms: Sequence[float]) -> str:
    """One line of channel_rms's 18 values: theta in mrad, dtheta in mrad/s, tau in Nm, joints 0-5."""
    r = np.asarray(rms, dtype=np.float64)
    if r.shape != (18,):
        return f"validation RMS error per channel: {np.round(r, 4).tolist()}"
    th, dth, tau = (" ".join(f"{v:.2f}" for v in part) for part in (1e3 * r[:6], 1e3 * r[6:12], r[12:]))
    return f"validation RMS error of best.pt, joints 0-5: theta {th} mrad; dtheta {dth} mrad/s; tau {tau} Nm"
