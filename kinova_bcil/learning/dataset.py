"""From 1 ms episodes to the training series of Sec. III-B.

Input at network step k: the slave's (theta, dtheta, tau) = 18 values. Target: the master's (theta, dtheta, tau) one
network period (20 ms) later, because the network is updated every 20 ms and predicts the next master response.

Phase-shift augmentation (the paper's "20 times augmented", after Rahmatizadeh et al.): a 1 ms episode holds 20
different 20 ms grids, one per phase offset p = 0..19; series p takes samples p, p+20, p+40, ... So each episode gives
factor = network_period / control_period series, each stepping at the network period, and the target of the input at
sample i is sample i + factor.

Everything here is arrays in, arrays out; `load_episodes` is the only function that touches a file.
"""

from __future__ import annotations

import hashlib
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from kinova_bcil.config import DataConfig
from kinova_bcil.errors import LearningError, first_line

# the checks every data set's episodes pass (export-dataset's too), kept in one place
from kinova_bcil.recording.admit import ArmTraceLike as ArmTraceLike
from kinova_bcil.recording.admit import EpisodeLike as EpisodeLike
from kinova_bcil.recording.admit import Intake
from kinova_bcil.recording.admit import arm_features as arm_features
from kinova_bcil.recording.admit import episode_features as episode_features

FloatArray = npt.NDArray[np.float64]
IntArray = npt.NDArray[np.int64]

N_FEATURES = 18


def offset_master(slave: FloatArray, master: FloatArray, factor: int) -> FloatArray:
    """The master's rows as offset targets: row j >= factor holds master[j] - slave[j - factor] on the angle and
    velocity channels (0-11), the torque absolute, so that phase_series pairs input i with master[i + factor] -
    slave[i]. Rows below `factor` are never a target and are left as they are."""
    out = np.array(master, dtype=np.float64, copy=True)
    if factor < out.shape[0]:
        out[factor:, :12] -= slave[: out.shape[0] - factor, :12]
    return out


def phase_series(slave: FloatArray, master: FloatArray, factor: int) -> list[tuple[FloatArray, FloatArray]]:
    """The `factor` phase-shifted series of one episode, offset p = 0..factor-1 in order.

    Series p: inputs slave[p + factor k], targets master[p + factor (k + 1)], for every k whose target exists, i.e.
    T_p = floor((N - 1 - factor - p) / factor) + 1 steps (0 when the episode is too short for that offset).
    """
    if factor < 1:
        raise LearningError(f"augmentation factor must be >= 1, got {factor}")
    n = slave.shape[0]
    out = []
    for p in range(factor):
        idx = np.arange(p, n - factor, factor)
        out.append((slave[idx], master[idx + factor]))
    return out


@dataclass(frozen=True)
class WindowSet:
    """All series of some episodes laid end to end, plus where each window starts.

    Windows are gathered lazily by index (`batch`), so memory holds each series once, not once per window.
    """

    x: FloatArray  # (S, 18) inputs of all series, concatenated
    y: FloatArray  # (S, 18) targets
    starts: IntArray  # (W,) row in x where each window starts
    window: int  # network steps per window
    n_series: int
    bounds: IntArray | None = None  # (n_series, 2): row in x where each series starts, and its length

    def series_batch(self, which: IntArray, length: int) -> tuple[FloatArray, FloatArray]:
        """(B, length, 18) inputs and targets: the first `length` steps of series `which` (for stateful training)."""
        assert self.bounds is not None
        rows = self.bounds[which, 0][:, None] + np.arange(length)[None, :]
        return self.x[rows], self.y[rows]

    def series_batches(self, order: IntArray, batch_size: int) -> list[tuple[IntArray, int]]:
        """Batches of whole series in `order` (for stateful training and evaluation): (series indices, common
        length in whole windows); a batch whose shortest series is under one window is left out."""
        assert self.bounds is not None
        out = []
        for i in range(0, len(order), batch_size):
            idx = order[i : i + batch_size]
            n_win = int(self.bounds[idx, 1].min()) // self.window
            if n_win > 0:
                out.append((idx, n_win * self.window))
        return out

    def __len__(self) -> int:
        return int(self.starts.shape[0])

    def batch(self, which: IntArray) -> tuple[FloatArray, FloatArray]:
        """(B, window, 18) inputs and targets of windows `which`."""
        rows = self.starts[which][:, None] + np.arange(self.window)[None, :]
        return self.x[rows], self.y[rows]


def make_windows(series: Sequence[tuple[FloatArray, FloatArray]], window: int, stride: int) -> WindowSet:
    """Cut windows of `window` steps every `stride` steps from each series; a window never spans two series."""
    if window < 1 or stride < 1:
        raise LearningError("window and stride must be >= 1 network step")
    xs, ys, starts, bounds = [], [], [], []
    offset = 0
    for x, y in series:
        t = x.shape[0]
        if t >= window:
            starts.append(offset + np.arange(0, t - window + 1, stride, dtype=np.int64))
        xs.append(x)
        ys.append(y)
        bounds.append((offset, t))
        offset += t
    if not xs:
        raise LearningError("no series to cut windows from")
    st = np.concatenate(starts) if starts else np.zeros(0, dtype=np.int64)
    return WindowSet(
        x=np.concatenate(xs, axis=0), y=np.concatenate(ys, axis=0), starts=st, window=window, n_series=len(xs),
        bounds=np.asarray(bounds, dtype=np.int64),
    )


def split_episodes(
    n: int, val_fraction: float = 0.2, val_episodes: int | None = None, seed: int = 0
) -> tuple[IntArray, IntArray]:
    """Indices of training and validation episodes: the split is by episode, never inside one.

    val_episodes overrides val_fraction; a positive fraction holds out at least one episode. At least one episode
    is always left for training.
    """
    if n < 1:
        raise LearningError("no episodes")
    k = val_episodes if val_episodes is not None else (max(1, round(val_fraction * n)) if val_fraction > 0 else 0)
    if k >= n:
        raise LearningError(
            f"{n} episode(s) cannot be split into training and {k} validation episode(s); "
            "record more or lower the validation count (0 trains without validation)"
        )
    perm = np.random.default_rng(seed).permutation(n)
    return np.sort(perm[k:]).astype(np.int64), np.sort(perm[:k]).astype(np.int64)


@dataclass(frozen=True)
class Prepared:
    """Normalised training and validation windows and the normalisers fitted on the training episodes."""

    train: WindowSet
    val: WindowSet | None
    x_norm: Any  # MinMaxNormalizer (typed Any to keep this module free of a cycle)
    y_norm: Any
    train_names: list[str]
    val_names: list[str]


def prepare(episodes: Sequence[EpisodeLike], cfg: DataConfig, norms: tuple[Any, Any] | None = None) -> Prepared:
    """Episodes -> split -> normaliser fitted on the training episodes -> phase series -> windows.

    :param norms: (x_norm, y_norm) to use instead of fitting them: a warm start keeps its network's units"""
    from kinova_bcil.learning.normalize import MinMaxNormalizer

    if not episodes:
        raise LearningError("no episodes to train on")
    for ep in episodes:
        period = (getattr(ep, "attrs", None) or {}).get("control_period")
        if period is not None and abs(float(period) - cfg.control_period) > 1e-12:
            raise LearningError(
                f"episode {getattr(ep, 'name', '?')} was sampled every {float(period):g} s, "
                f"the data configuration expects {cfg.control_period:g} s"
            )
    feats = [episode_features(ep) for ep in episodes]
    names = [str(getattr(ep, "name", f"#{i}")) for i, ep in enumerate(episodes)]
    tr, va = split_episodes(len(episodes), cfg.val_fraction, cfg.val_episodes, cfg.seed)
    if cfg.target == "offset":
        feats = [(s, offset_master(s, m, cfg.factor)) for s, m in feats]
        skip = cfg.factor  # rows that are never a target do not set the targets' range
    else:
        skip = 0
    if norms is not None:
        x_norm, y_norm = norms
    else:
        x_norm = MinMaxNormalizer.fit(np.concatenate([feats[i][0] for i in tr]), cfg.norm_range)
        y_norm = MinMaxNormalizer.fit(np.concatenate([feats[i][1][skip:] for i in tr]), cfg.norm_range)

    def windows(idx: IntArray, what: str) -> WindowSet:
        series = []
        for i in idx:
            s, m = feats[i]
            series += phase_series(x_norm.transform(s), y_norm.transform(m), cfg.factor)
        ws = make_windows(series, cfg.window, cfg.stride)
        if len(ws) == 0:
            longest = max((x.shape[0] for x, _ in series), default=0)
            raise LearningError(
                f"{what} episodes are too short for one window of {cfg.window} steps "
                f"({cfg.window * cfg.network_period:g} s); longest series has {longest} steps: lower --window"
            )
        return ws

    train = windows(tr, "training")
    val = windows(va, "validation") if len(va) else None
    return Prepared(train, val, x_norm, y_norm, [names[i] for i in tr], [names[i] for i in va])


def fingerprint(paths: Sequence[Path | str]) -> str:
    """sha256 over the bytes of the training files, in the given order: ties a checkpoint to its data."""
    h = hashlib.sha256()
    for p in paths:
        try:
            with open(p, "rb") as f:
                for chunk in iter(lambda: f.read(1 << 20), b""):
                    h.update(chunk)
        except OSError as e:
            raise LearningError(f"{p}: cannot read: {e.strerror or e}") from None
    return h.hexdigest()


def load_episodes(paths: Sequence[Path | str], include_play: bool = False) -> list[EpisodeLike]:
    """Read every episode of the given HDF5 files through recording.reader; any failure is one LearningError line.

    A file given twice, or an episode found twice (the same samples in two files), is refused: it would sit in
    training and validation at once. Runs of `bcil play` (episode attribute kind = play) are left out unless
    `include_play`: they are the policy's own motion, not demonstrations."""
    try:
        from kinova_bcil.recording.reader import read_episodes
    except ImportError as e:
        raise LearningError(f"the episode reader is not available: {e}") from None
    out: list[EpisodeLike] = []
    intake = Intake()
    skipped = 0
    for p in paths:
        intake.file(p)
        try:
            eps = read_episodes(p)
        except LearningError:
            raise
        except Exception as e:  # the reader's own error types, h5py's OSError, a KeyError for a missing field
            raise LearningError(f"{p}: cannot read episodes: {first_line(e)}") from None
        for ep in eps:
            if (getattr(ep, "attrs", None) or {}).get("kind") == "play" and not include_play:
                skipped += 1
                continue
            intake.episode(p, ep)  # fail now, naming the file, when a field is malformed or an episode repeats
            out.append(ep)
    if not out:
        left = f" ({skipped} play run(s) left out; --include-play takes them)" if skipped else ""
        raise LearningError(f"no episodes in {', '.join(str(p) for p in paths)}{left} that are completed; `bcil "
                            "inspect` lists what each file holds (an episode cut short, or with no samples, is not)")
    return out
