"""Demonstrations as a LeRobotDataset (layout v3.0), written with pyarrow; no dependency on the lerobot package.

The layout follows LeRobot's own code (datasets/utils.py: paths, default features, info.json template;
datasets/dataset_metadata.py: the episodes table and its statistics):

    meta/info.json                            codebase_version, fps, features, totals, chunk and file sizes, paths
    meta/stats.json                           min, max, mean, std, count of every feature over the whole data set
    meta/tasks.parquet                        task (the pandas index) -> task_index
    meta/episodes/chunk-000/file-000.parquet  one row per episode: its range, tasks, files and per-feature stats
    data/chunk-CCC/file-FFF.parquet           one row per frame; an episode never spans two files
    meta/kinova_bcil.json                     not LeRobot's: units and the source file and episode of each episode

`observation.state` is the slave's (theta, dtheta, tau) and `action` the master's: the 18 values the paper's network
reads and predicts. The commands, torque references and raw torques of both arms, and the task signals common to
every episode (`extras`), ride along as features of their own. Only completed episodes are exported.

The frame tables and statistics are pure functions of an episode (`episode_frames`, `feature_stats`); reading the
HDF5 and writing the folder happen in `export_lerobot` alone.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import shutil
import tempfile
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from kinova_bcil.errors import BcilError
from kinova_bcil.export.resample import frame_indices
from kinova_bcil.fileio import check_writable, write_error
from kinova_bcil.recording import schema
from kinova_bcil.recording.admit import Intake
from kinova_bcil.recording.reader import ArmTrace, EpisodeData, list_episodes, open_episode_file, read_episode
from kinova_bcil.types import N_JOINTS

CODEBASE_VERSION = "v3.0"
CHUNKS_SIZE = 1000  # files per chunk folder (LeRobot's default)
DATA_FILES_SIZE_IN_MB = 100  # LeRobot's default bound on one data file
VIDEO_FILES_SIZE_IN_MB = 200
DATA_PATH = "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
EPISODES_PATH = "meta/episodes/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
TASKS_PATH = "meta/tasks.parquet"
INDEX_COLUMNS = ("frame_index", "episode_index", "index", "task_index")
STAT_NAMES = ("min", "max", "mean", "std", "count")
ROBOT_TYPE = "kinova_j2n6s300"


class ExportError(BcilError):
    """The demonstrations cannot be exported as asked."""


def _joint_names(suffix: str) -> list[str]:
    return [f"joint_{j + 1}.{suffix}" for j in range(N_JOINTS)]


STATE_NAMES = _joint_names("pos") + _joint_names("vel") + _joint_names("torque")
# (feature, arm, field) of the per-arm extra features
ARM_EXTRAS = tuple((f"{arm}.{fld}", arm, fld) for arm in ("master", "slave") for fld in ("cmd", "tau_ref", "tau_raw"))
UNITS = {
    "observation.state": "rad, rad/s, Nm (theta, dtheta, tau of the slave)",
    "action": "rad, rad/s, Nm (theta, dtheta, tau of the master)",
    "master.tau_ref": "Nm", "slave.tau_ref": "Nm", "master.tau_raw": "Nm", "slave.tau_raw": "Nm",
    "timestamp": "s",
}


def feature_spec(extras: Sequence[str]) -> dict[str, dict[str, Any]]:
    """info.json's `features`: every column's dtype, shape and names (LeRobot's default five included)."""
    feats: dict[str, dict[str, Any]] = {
        "observation.state": {"dtype": "float32", "shape": [18], "names": STATE_NAMES},
        "action": {"dtype": "float32", "shape": [18], "names": STATE_NAMES},
    }
    for key, _arm, fld in ARM_EXTRAS:
        feats[key] = {"dtype": "float32", "shape": [N_JOINTS], "names": _joint_names(fld)}
    if extras:
        feats["extras"] = {"dtype": "float32", "shape": [len(extras)], "names": list(extras)}
    feats["timestamp"] = {"dtype": "float32", "shape": [1], "names": None}
    for key in INDEX_COLUMNS:
        feats[key] = {"dtype": "int64", "shape": [1], "names": None}
    return feats


def task_of(ep: EpisodeData) -> str:
    """The episode's task in words; the mop length is what tells one mopping task from another."""
    if math.isnan(ep.mop_length):
        return "bilateral teleoperation"
    return f"mop the desk with a {ep.mop_length * 1000:.0f} mm mop"


def _state(arm: ArmTrace, idx: npt.NDArray[np.int64]) -> npt.NDArray[np.float64]:
    return np.concatenate([arm.theta[idx], arm.dtheta[idx], arm.tau[idx]], axis=1)


F32_MAX = float(np.finfo(np.float32).max)


def episode_frames(ep: EpisodeData, fps: int, extras: Sequence[str]) -> dict[str, np.ndarray]:
    """One episode's frames at `fps`: the feature columns (float32) and `timestamp`, without the dataset indices.

    :param ep: a read episode.
    :param fps: frames per second; must divide the episode's own rate, so that every frame falls on a sample.
    :param extras: names of the episode's extras to export, in order.
    :returns: feature name -> (M, dim) float32 array; `timestamp` (M,) float32 in s from the episode's start.
    :raises ExportError: for an fps that does not divide the episode's rate, or a value that is not finite (or
        beyond float32's range, where it would become infinite): the statistics would not be JSON.
    """
    rate = 1.0 / ep.control_period
    if abs(rate / fps - round(rate / fps)) > 1e-6:
        raise ExportError(f"episode {ep.name}: --fps {fps} does not divide the episode's rate of {rate:g} samples/s")
    try:
        idx = frame_indices(ep.time, fps, ep.control_period)
    except ValueError as e:
        raise ExportError(f"episode {ep.name}: {e}") from None
    cols: dict[str, np.ndarray] = {
        "observation.state": _state(ep.slave, idx),
        "action": _state(ep.master, idx),
    }
    for key, arm, fld in ARM_EXTRAS:
        cols[key] = getattr(getattr(ep, arm), fld)[idx]
    if extras:
        cols["extras"] = np.stack([ep.extras[name][idx] for name in extras], axis=1)
    cols["timestamp"] = np.arange(idx.shape[0]) / fps
    out: dict[str, np.ndarray] = {}
    for key, v in cols.items():
        bad = ~(np.abs(v) <= F32_MAX)  # NaN compares false: caught here too
        if bad.any():
            rows = bad.reshape(bad.shape[0], -1).any(axis=1)
            what = f"extras/{extras[int(np.argmax(bad.any(axis=0)))]}" if key == "extras" else key
            raise ExportError(f"episode {ep.name}: {what} holds NaN, infinity or a value beyond float32's range "
                              f"(frame {int(np.argmax(rows))}, {int(rows.sum())} frame(s) in all)")
        out[key] = v.astype(np.float32)
    return out


def admitted_frames(intake: Intake, path: Path, ep: EpisodeData, fps: int, extras: Sequence[str]
                    ) -> dict[str, np.ndarray]:
    """`episode_frames` of an episode the intake admits (refusing what training refuses), errors naming `path`."""
    intake.episode(path, ep)
    try:
        return episode_frames(ep, fps, extras)
    except ExportError as e:
        raise ExportError(f"{path}: {e}") from None


def feature_stats(values: np.ndarray) -> dict[str, np.ndarray]:
    """min, max, mean, std (population) over frames of one feature, per dimension, and the frame count.

    :param values: (M,) or (M, dim) values of M >= 1 frames.
    :returns: stat name -> (dim,) float64 array ((1,) for a scalar feature; count as int64 (1,)).
    """
    v = np.asarray(values, dtype=np.float64).reshape(values.shape[0], -1)
    return {"min": v.min(axis=0), "max": v.max(axis=0), "mean": v.mean(axis=0), "std": v.std(axis=0),
            "count": np.array([v.shape[0]], dtype=np.int64)}


def aggregate_stats(parts: Sequence[dict[str, np.ndarray]]) -> dict[str, np.ndarray]:
    """Statistics of the union of frame sets from each set's own (pooled mean and variance): the data set's."""
    n = np.array([int(p["count"][0]) for p in parts], dtype=np.float64)
    w = n / n.sum()
    mean = sum(wi * p["mean"] for wi, p in zip(w, parts, strict=True))
    var = sum(wi * (p["std"] ** 2 + (p["mean"] - mean) ** 2) for wi, p in zip(w, parts, strict=True))
    return {"min": np.min([p["min"] for p in parts], axis=0), "max": np.max([p["max"] for p in parts], axis=0),
            "mean": np.asarray(mean), "std": np.sqrt(np.asarray(var)),
            "count": np.array([int(n.sum())], dtype=np.int64)}


@dataclass
class ExportSummary:
    out: Path
    episodes: int
    frames: int
    fps: int
    tasks: list[str]
    data_files: int
    skipped: int  # incomplete episodes left out


def _pa() -> Any:
    try:
        import pyarrow as pa
        import pyarrow.parquet
    except ImportError:
        raise ExportError("the LeRobot export needs pyarrow: pip install 'kinova-bcil[export]'") from None
    return pa


def _column(pa: Any, values: np.ndarray) -> Any:
    if values.ndim == 1:
        return pa.array(values)
    flat = pa.array(values.reshape(-1))
    return pa.FixedSizeListArray.from_arrays(flat, values.shape[1])


def _frame_table(pa: Any, frames: list[dict[str, np.ndarray]]) -> Any:
    cols = {key: np.concatenate([f[key] for f in frames]) for key in frames[0]}
    return pa.table({key: _column(pa, v) for key, v in cols.items()})


@contextlib.contextmanager
def _staging(out: Path) -> Iterator[Path]:
    """A fresh folder beside `out`, renamed onto it when the body succeeds and removed when it fails."""
    parent = out.parent if str(out.parent) else Path(".")
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise ExportError(f"{out}: exists and is not an empty folder; choose another --out")
    try:
        check_writable(out)
    except OSError as e:
        raise ExportError(str(e)) from None
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.", suffix=".tmp", dir=parent))
    try:
        yield tmp
        mask = os.umask(0)
        os.umask(mask)
        for d in [tmp, *(p for p in tmp.rglob("*") if p.is_dir())]:
            os.chmod(d, 0o777 & ~mask)  # mkdtemp's 0700 is for the staging folder only
        if out.exists():
            out.rmdir()  # empty, checked above
        os.replace(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def _json(path: Path, obj: Any) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    try:  # NaN and Infinity are not JSON: a reader of the data set would fail on the file, or read garbage
        text = json.dumps(obj, indent=4, allow_nan=False)
    except ValueError:
        raise ExportError(f"{path.name}: a statistic is NaN or infinite, which JSON cannot hold; nothing was written"
                          ) from None
    path.write_text(text + "\n", encoding="utf-8")


def _stats_json(stats: dict[str, dict[str, np.ndarray]]) -> dict[str, dict[str, list[float]]]:
    return {key: {name: s[name].tolist() for name in STAT_NAMES} for key, s in stats.items()}


def completed_episodes(inputs: Sequence[Path], intake: Intake | None = None
                       ) -> tuple[list[tuple[Path, str]], int, list[str]]:
    """The completed episodes of every input as (file, name), the count of incomplete ones left out, and the
    extras present in every one of those episodes (sorted; the runner's `stale` flag left out). `intake` refuses
    a file given twice, as training does."""
    chosen: list[tuple[Path, str]] = []
    skipped = 0
    common: set[str] | None = None
    for path in inputs:
        if intake is not None:
            intake.file(path)
        infos = list_episodes(path)
        with open_episode_file(path) as f:
            root = f[schema.EPISODES_GROUP]
            for info in infos:
                if not info.completed:
                    skipped += 1
                    continue
                chosen.append((path, info.name))
                g = root[info.name]
                names = set(g[schema.EXTRAS_GROUP]) if schema.EXTRAS_GROUP in g else set()
                common = names if common is None else common & names
    return chosen, skipped, sorted((common or set()) - {"stale"})


def export_lerobot(inputs: Sequence[Path], out: Path, fps: int = 1000,
                   data_file_mb: float = DATA_FILES_SIZE_IN_MB) -> ExportSummary:
    """Write every completed episode of `inputs` as one LeRobotDataset v3.0 in the new folder `out`.

    :param inputs: HDF5 episode files, exported in order (episode_index runs across them).
    :param out: the dataset folder; must not exist, or be an empty folder. Written beside it, then renamed.
    :param fps: frames per second (1/s); must divide every episode's rate (1000 keeps each 1 ms sample).
    :param data_file_mb: bound on one data file's uncompressed size (MB); episodes are never split.
    :returns: what was written.
    :raises ExportError: no completed episode, a bad fps, an existing --out, pyarrow missing, or a write that
        failed (a full disk): then nothing is left behind.
    :raises RecordingError: an input that is not a readable episode file.
    :raises LearningError: what training refuses too: a file or an episode given twice, NaN or infinity.
    """
    try:
        return _export_lerobot(inputs, Path(out), fps, data_file_mb)
    except OSError as e:  # pyarrow's and json's writes alike; _staging has removed the half-written folder
        raise ExportError(f"{out}: cannot write the dataset: {write_error(e)}") from None


def _export_lerobot(inputs: Sequence[Path], out: Path, fps: int, data_file_mb: float) -> ExportSummary:
    pa = _pa()
    import pyarrow.parquet as pq

    intake = Intake()  # what training refuses, export refuses: the same checks (recording.admit)
    chosen, skipped, extras = completed_episodes(inputs, intake)
    if not chosen:
        raise ExportError("no completed episode in " + ", ".join(str(p) for p in inputs))
    features = feature_spec(extras)
    tasks: dict[str, int] = {}
    ep_rows: list[dict[str, Any]] = []
    ep_stats: list[dict[str, dict[str, np.ndarray]]] = []
    sidecar: list[dict[str, Any]] = []
    frame_bytes = sum(4 * int(np.prod(f["shape"])) if f["dtype"] == "float32" else 8 for f in features.values())
    with _staging(out) as root:
        pending: list[dict[str, np.ndarray]] = []
        pending_rows: list[dict[str, Any]] = []
        file_no = 0
        total = 0

        def flush() -> None:
            nonlocal file_no
            if not pending:
                return
            chunk, fidx = divmod(file_no, CHUNKS_SIZE)
            path = root / DATA_PATH.format(chunk_index=chunk, file_index=fidx)
            path.parent.mkdir(parents=True, exist_ok=True)
            pq.write_table(_frame_table(pa, pending), path)
            for row in pending_rows:
                row["data/chunk_index"], row["data/file_index"] = chunk, fidx
            pending.clear()
            pending_rows.clear()
            file_no += 1

        for e, (path, name) in enumerate(chosen):
            ep = read_episode(path, name)
            frames = admitted_frames(intake, path, ep, fps, extras)
            m = int(frames["timestamp"].shape[0])
            if m == 0:
                raise ExportError(f"{path}: episode {name} is completed but empty")
            task = task_of(ep)
            t_index = tasks.setdefault(task, len(tasks))
            frames["frame_index"] = np.arange(m, dtype=np.int64)
            frames["episode_index"] = np.full(m, e, dtype=np.int64)
            frames["index"] = np.arange(total, total + m, dtype=np.int64)
            frames["task_index"] = np.full(m, t_index, dtype=np.int64)
            pending_frames = sum(int(f["timestamp"].shape[0]) for f in pending)
            if pending and (pending_frames + m) * frame_bytes > data_file_mb * 2**20:
                flush()
            stats = {key: feature_stats(frames[key]) for key in features}
            row: dict[str, Any] = {"episode_index": e, "tasks": [task], "length": m,
                                   "dataset_from_index": total, "dataset_to_index": total + m,
                                   "meta/episodes/chunk_index": 0, "meta/episodes/file_index": 0}
            pending.append(frames)
            pending_rows.append(row)
            ep_rows.append(row)
            ep_stats.append(stats)
            sidecar.append({"episode_index": e, "source_file": os.fspath(path), "source_episode": name,
                            "mop_length": ep.mop_length, "control_period": ep.control_period,
                            "cmd_unit": ep.attrs.get("cmd_unit", "rad/s")})
            total += m
        flush()
        _write_episodes(pa, pq, root, ep_rows, ep_stats, list(features))
        _write_tasks(pa, pq, root, tasks)
        stats_all = {key: aggregate_stats([s[key] for s in ep_stats]) for key in features}
        _json(root / "meta/stats.json", _stats_json(stats_all))
        info = {
            "codebase_version": CODEBASE_VERSION, "robot_type": ROBOT_TYPE,
            "total_episodes": len(ep_rows), "total_frames": total, "total_tasks": len(tasks),
            "chunks_size": CHUNKS_SIZE, "data_files_size_in_mb": math.ceil(data_file_mb),
            "video_files_size_in_mb": VIDEO_FILES_SIZE_IN_MB, "fps": fps,
            "splits": {"train": f"0:{len(ep_rows)}"}, "data_path": DATA_PATH, "video_path": None,
            "features": features,
        }
        _json(root / "meta/info.json", info)
        _json(root / "meta/kinova_bcil.json", {"units": UNITS, "extras": extras, "episodes": sidecar,
                                                "skipped_incomplete": skipped})
    return ExportSummary(out, len(ep_rows), total, fps, list(tasks), file_no, skipped)


def _write_episodes(pa: Any, pq: Any, root: Path, rows: list[dict[str, Any]],
                    stats: list[dict[str, dict[str, np.ndarray]]], keys: list[str]) -> None:
    cols: dict[str, Any] = {}
    for name in ("episode_index", "tasks", "length", "data/chunk_index", "data/file_index", "dataset_from_index",
                 "dataset_to_index", "meta/episodes/chunk_index", "meta/episodes/file_index"):
        cols[name] = pa.array([r[name] for r in rows], type=pa.list_(pa.string()) if name == "tasks" else pa.int64())
    for key in keys:
        for s in STAT_NAMES:
            vals = [st[key][s].tolist() for st in stats]
            cols[f"stats/{key}/{s}"] = pa.array(vals, type=pa.list_(pa.int64() if s == "count" else pa.float64()))
    path = root / EPISODES_PATH.format(chunk_index=0, file_index=0)
    path.parent.mkdir(parents=True, exist_ok=True)
    pq.write_table(pa.table(cols), path)


def _write_tasks(pa: Any, pq: Any, root: Path, tasks: dict[str, int]) -> None:
    # LeRobot reads this file with pandas, which restores `task` as the frame's index from this metadata
    pandas_meta = {"index_columns": ["task"], "column_indexes": [], "columns": [
        {"name": "task_index", "field_name": "task_index", "pandas_type": "int64", "numpy_type": "int64",
         "metadata": None},
        {"name": "task", "field_name": "task", "pandas_type": "unicode", "numpy_type": "object", "metadata": None},
    ], "creator": {"library": "pyarrow", "version": pa.__version__}, "pandas_version": "2.2.0"}
    table = pa.table({"task_index": pa.array(list(tasks.values()), type=pa.int64()),
                      "task": pa.array(list(tasks), type=pa.string())})
    table = table.replace_schema_metadata({"pandas": json.dumps(pandas_meta)})
    pq.write_table(table, root / TASKS_PATH)
