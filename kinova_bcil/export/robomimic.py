"""Demonstrations as a robomimic HDF5 file (its docs/datasets/overview.md layout), written with h5py.

    data/                     attrs: total (frames), env_args (JSON)
        demo_<i>/             attrs: num_samples, source_file, source_episode, mop_length
            obs/slave_theta, obs/slave_dtheta, obs/slave_tau, obs/<extra>   (N, 6) or (N, 1)
            next_obs/...      the same, one frame later (the last frame repeated)
            actions           (N, 18) the master's theta, dtheta, tau: what the network predicts
            states            (N, 18) the slave's theta, dtheta, tau
            rewards, dones    (N,) zeros; dones is 1 on the last frame
"""

from __future__ import annotations

import io
import json
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from kinova_bcil.export.lerobot import ExportError, ExportSummary, admitted_frames, completed_episodes, task_of
from kinova_bcil.fileio import atomic_path, write_error
from kinova_bcil.recording.admit import Intake
from kinova_bcil.recording.reader import read_episode


class _GuardedFile(io.FileIO):
    """The file HDF5 writes through (h5py's file-object driver). The first failed write (a full disk, a quota) is
    kept in `error` and every write from then on is dropped as if done, so HDF5 itself never meets the error: it
    does not survive one (its objects then fail to close one by one, and the process dies of a segfault). The
    file is thrown away and `error` reported instead."""

    error: OSError | None = None

    def write(self, b: Any) -> int:
        view = memoryview(b).cast("B")
        done = 0
        while self.error is None and done < len(view):
            try:
                done += super().write(view[done:]) or 0
            except OSError as e:
                self.error = e
        if done < len(view):
            self.seek(len(view) - done, os.SEEK_CUR)
        return len(view)

    def truncate(self, size: int | None = None) -> int:
        if self.error is None:
            try:
                return super().truncate(size)
            except OSError as e:
                self.error = e
        return self.tell() if size is None else size


def export_robomimic(inputs: Sequence[Path], out: Path, fps: int = 1000) -> ExportSummary:
    """Write every completed episode of `inputs` as one robomimic HDF5 file `out` (which must not exist).

    :param inputs: HDF5 episode files.
    :param out: the robomimic file; written beside itself, then renamed.
    :param fps: frames per second (1/s); must divide every episode's rate.
    :returns: what was written.
    :raises ExportError: no completed episode, a bad fps, an existing out, or a write that failed (a full disk):
        then nothing is left behind.
    :raises LearningError: what training refuses too: a file or an episode given twice, NaN or infinity.
    """
    out = Path(out)
    if out.exists():
        raise ExportError(f"{out}: exists; choose another --out")
    intake = Intake()  # what training refuses, export refuses: the same checks (recording.admit)
    chosen, skipped, extras = completed_episodes(inputs, intake)
    if not chosen:
        raise ExportError("no completed episode in " + ", ".join(str(p) for p in inputs))
    total = 0
    tasks: list[str] = []
    try:
        with atomic_path(out) as tmp, _GuardedFile(tmp, "w+") as raw:
            with h5py.File(raw, "w") as f:
                data = f.create_group("data")
                for e, (path, name) in enumerate(chosen):
                    ep = read_episode(path, name)
                    total += _write_demo(data.create_group(f"demo_{e}"), intake, ep, path, name, fps, extras)
                    if task_of(ep) not in tasks:
                        tasks.append(task_of(ep))
                    if raw.error is not None:  # the disk is full: the rest would be dropped too
                        break
                data.attrs["total"] = total
                data.attrs["env_args"] = json.dumps({"env_name": "kinova-bcil-mopping", "type": 0, "env_kwargs": {
                    "fps": fps, "tasks": tasks, "action": "master theta, dtheta, tau (rad, rad/s, Nm)"}})
            if raw.error is not None:
                raise raw.error
    except OSError as e:
        raise ExportError(f"{out}: cannot write the robomimic file: {write_error(e)}") from None
    return ExportSummary(out, len(chosen), total, fps, tasks, 1, skipped)


def _write_demo(g: h5py.Group, intake: Intake, ep: Any, path: Path, name: str, fps: int,
                extras: Sequence[str]) -> int:
    """One episode as robomimic's demo_<i> group, admitted as training admits it; returns its frame count."""
    fr = admitted_frames(intake, path, ep, fps, extras)
    n = int(fr["timestamp"].shape[0])
    g.attrs.update({"num_samples": n, "source_file": str(path), "source_episode": name, "mop_length": ep.mop_length})
    obs = {"slave_theta": fr["observation.state"][:, :6], "slave_dtheta": fr["observation.state"][:, 6:12],
           "slave_tau": fr["observation.state"][:, 12:]}
    for i, x in enumerate(extras):
        obs[x] = fr["extras"][:, i : i + 1]
    for key, v in obs.items():
        g.create_dataset(f"obs/{key}", data=v)
        g.create_dataset(f"next_obs/{key}", data=np.concatenate([v[1:], v[-1:]]))
    g.create_dataset("actions", data=fr["action"])
    g.create_dataset("states", data=fr["observation.state"])
    g.create_dataset("rewards", data=np.zeros(n, dtype=np.float32))
    dones = np.zeros(n, dtype=np.int64)
    dones[-1] = 1
    g.create_dataset("dones", data=dones)
    return n
