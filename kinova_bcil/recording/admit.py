"""What recorded episodes must be to enter a data set: one check for every path data takes (`bcil train`, `bcil
export-dataset`, the demo and the evaluation), so that none admits what another refuses.

An episode enters when its six angle, velocity and torque fields of each arm are (N, 6), equally long and finite;
a file given twice, or an episode whose samples another input already holds, is refused: it would be counted twice
(in training and validation at once). Every refusal is one LearningError line naming the file and the episode.
"""

from __future__ import annotations

import hashlib
import os
from pathlib import Path
from typing import Protocol

import numpy as np
import numpy.typing as npt

from kinova_bcil.errors import LearningError

FloatArray = npt.NDArray[np.float64]


class ArmTraceLike(Protocol):
    @property
    def theta(self) -> FloatArray: ...  # (N, 6) rad
    @property
    def dtheta(self) -> FloatArray: ...  # (N, 6) rad/s
    @property
    def tau(self) -> FloatArray: ...  # (N, 6) Nm, gravity-free


class EpisodeLike(Protocol):
    """What a data set needs of a recorded episode (recording.reader.EpisodeData has this shape)."""

    @property
    def name(self) -> str: ...
    @property
    def time(self) -> FloatArray: ...  # (N,) s
    @property
    def master(self) -> ArmTraceLike: ...
    @property
    def slave(self) -> ArmTraceLike: ...


def arm_features(arm: ArmTraceLike, who: str = "arm") -> FloatArray:
    """(N, 18) = [theta (6), dtheta (6), tau (6)], in that order (the paper's order); LearningError unless every
    field is (N, 6), the three are equally long, and every value is finite."""
    parts = []
    for field in ("theta", "dtheta", "tau"):
        try:
            a = np.asarray(getattr(arm, field), dtype=np.float64)
        except AttributeError:
            raise LearningError(f"{who} has no field '{field}'") from None
        if a.ndim != 2 or a.shape[1] != 6:
            raise LearningError(f"{who}.{field} has shape {a.shape}, expected (N, 6)")
        parts.append(a)
    n = {p.shape[0] for p in parts}
    if len(n) != 1:
        raise LearningError(f"{who}: theta, dtheta and tau have different lengths {sorted(n)}")
    out = np.concatenate(parts, axis=1)
    finite = np.isfinite(out)
    if not finite.all():
        row, col = (int(x) for x in np.argwhere(~finite)[0])
        field, joint = ("theta", "dtheta", "tau")[col // 6], col % 6 + 1
        raise LearningError(
            f"{who} contains NaN or infinity ({field} of joint {joint} at sample {row}, "
            f"{int((~finite).any(axis=1).sum())} sample(s) in all)"
        )
    return out


def episode_features(ep: EpisodeLike) -> tuple[FloatArray, FloatArray]:
    """(slave (N, 18), master (N, 18)) of one episode, checked for shape and finiteness."""
    name = getattr(ep, "name", "?")
    try:
        s_arm, m_arm = ep.slave, ep.master
    except AttributeError as e:
        raise LearningError(f"episode {name}: missing arm ({e})") from None
    s = arm_features(s_arm, f"episode {name} slave")
    m = arm_features(m_arm, f"episode {name} master")
    if s.shape[0] != m.shape[0]:
        raise LearningError(f"episode {name}: master has {m.shape[0]} samples, slave {s.shape[0]}")
    return s, m


class Intake:
    """The inputs of one data set as they are taken in: `file` for each input file, then `episode` for each of its
    episodes read. Holds what it has seen, so that a file or an episode given twice is refused."""

    def __init__(self) -> None:
        self._files: dict[tuple[int, int], Path | str] = {}
        self._episodes: dict[str, str] = {}  # sha256 of the master's angles -> file:episode

    def file(self, path: Path | str) -> None:
        """Refuse a path that is no file, or one given already (under this name or another: a link, a copy
        of the path with ./)."""
        if not Path(path).exists():
            raise LearningError(f"{path}: no such file")
        if Path(path).is_dir():
            raise LearningError(f"{path}: is a folder, not an episode file")
        st = os.stat(path)  # any other kind of file is the reader's to refuse
        key = (st.st_dev, st.st_ino)
        if key in self._files:
            raise LearningError(f"{path}: given twice (also as {self._files[key]}); give each file once")
        self._files[key] = path

    def episode(self, path: Path | str, ep: EpisodeLike) -> None:
        """Refuse an episode whose fields are malformed or not finite, or whose samples were taken in already."""
        try:
            episode_features(ep)
        except LearningError as e:
            raise LearningError(f"{path}: {e}") from None
        key = hashlib.sha256(np.ascontiguousarray(ep.master.theta).tobytes()).hexdigest()
        where = f"{path}:{getattr(ep, 'name', '?')}"
        if key in self._episodes:
            raise LearningError(f"{where} holds the same samples as {self._episodes[key]}; give each episode once")
        self._episodes[key] = where
