"""The writer side of a recording: owns the h5py.File, in the writer process (or thread), never in the control
thread.

The producer (recording/writer.py: RecordingFile, EpisodeRecorder) packs samples into blocks laid out as below and
sends the messages defined here; `serve` applies them to the file and answers with the replies defined here. The
module doc of recording/writer.py tells the whole flow and why it is shaped so.
"""

from __future__ import annotations

import collections
import contextlib
import ctypes
import datetime as _dt
import errno
import json
import math
import multiprocessing.process
import os
import queue
import shutil
import time
from collections.abc import Callable, Sequence
from multiprocessing.connection import Connection
from typing import Any, NamedTuple, Protocol

import h5py
import numpy as np
import numpy.typing as npt

from kinova_bcil.errors import RecordingError, first_line
from kinova_bcil.recording import schema
from kinova_bcil.types import N_JOINTS

F64 = npt.NDArray[np.float64]

# Packed block columns: 0 time, 1 k, then arm-major / field-major (6 each), then extras.
COL_T = 0
COL_K = 1
COL_ARMS = 2
N_ARM_COLS = len(schema.ARMS) * len(schema.ARM_FIELDS) * N_JOINTS  # 72
COL_EXTRAS = COL_ARMS + N_ARM_COLS

# bytes of free disk below which the writer ends the episode: enough for the file's metadata to be finished cleanly
DISK_RESERVE = 64 * 2**20
_POLL = 0.5  # s: how often an idle writer process checks its parent is alive
# s: how often the writer thread / relay thread looks for new blocks: polling wakes nobody in the control thread,
# where a blocking queue's wake-up costs it tens of us per hand-off (docs/performance.md, bench_recording.py)
POLL_WRITER = 0.01


# --------------------------------------------------------------------------------------------------------------
# Messages, producer -> writer. NamedTuples: as cheap to build and pickle as the tuples they replace.


class Begin(NamedTuple):
    """Create episode `name` with its encoded attributes."""

    name: str
    attrs: dict[str, Any]


class Block(NamedTuple):
    """Append `data` (rows x columns, the layout above) to episode `name`; `extras` names the extras columns."""

    name: str
    data: F64
    extras: tuple[str, ...]


class End(NamedTuple):
    """Finish episode `name`: completion, samples dropped by the producer, attributes known only at the end."""

    name: str
    completed: bool
    dropped: int
    attrs: dict[str, Any]
    json_keys: list[str]


class Close(NamedTuple):
    """Close the file and stop the writer (and the relay thread)."""


Message = Begin | Block | End | Close


# Replies, writer -> producer.


class Opened(NamedTuple):
    """The file is open; `indices` are the episode indices it already holds."""

    indices: list[int]


class Failed(NamedTuple):
    """The file could not be opened."""

    error: str


class Ended(NamedTuple):
    """The answer to End: `error` is None when every block of the episode reached the disk."""

    error: str | None


class Closed(NamedTuple):
    """The writer closed the file; `error` is the last write error, if any."""

    error: str | None


Reply = Opened | Failed | Ended | Closed


class WriterCounters(ctypes.Structure):
    """What the writer did, in memory shared with the producer (the writer adds, the producer reads)."""

    _fields_ = [
        ("blocks_written", ctypes.c_double),
        ("samples_written", ctypes.c_double),
        ("write_time_total", ctypes.c_double),  # s spent appending and flushing
        ("write_time_max", ctypes.c_double),  # s for the slowest block
    ]


class CounterSnapshot(NamedTuple):
    """A copy of WriterCounters at one moment; subtract two to get what happened in between."""

    blocks_written: float
    samples_written: float
    write_time_total: float
    write_time_max: float

    @classmethod
    def of(cls, c: WriterCounters) -> CounterSnapshot:
        return cls(c.blocks_written, c.samples_written, c.write_time_total, c.write_time_max)


def _now_iso() -> str:
    return _dt.datetime.now(_dt.UTC).isoformat(timespec="milliseconds")


class _EpisodeSink:
    def __init__(self, group: h5py.Group, cmd_unit: str) -> None:
        self.group = group
        self.n = 0
        self.n_flushed = 0  # rows of the last block whose flush succeeded: all the disk is known to hold
        self.t_first = math.nan
        self.t_last = math.nan
        self.extras: dict[str, h5py.Dataset] = {}
        self.period = float(group.attrs["control_period"])

        def make(parent: h5py.Group, name: str, width: int, dtype: Any, unit: str) -> h5py.Dataset:
            shape: tuple[int, ...] = (0, width) if width else (0,)
            maxshape: tuple[int | None, ...] = (None, width) if width else (None,)
            chunks: tuple[int, ...] = (schema.CHUNK_ROWS, width) if width else (schema.CHUNK_ROWS,)
            ds = parent.create_dataset(name, shape=shape, maxshape=maxshape, chunks=chunks, dtype=dtype)
            ds.attrs["unit"] = unit
            return ds

        self.time = make(group, "time", 0, np.float64, schema.TIME_UNIT)
        self.k = make(group, "k", 0, np.int64, "1")
        self.arm: list[tuple[h5py.Dataset, slice]] = []
        col = COL_ARMS
        for arm in schema.ARMS:
            g = group.create_group(arm)
            for fld in schema.ARM_FIELDS:
                unit = cmd_unit if fld == "cmd" else schema.FIELD_UNITS[fld]
                self.arm.append((make(g, fld, N_JOINTS, np.float64, unit), slice(col, col + N_JOINTS)))
                col += N_JOINTS

    def append(self, data: F64, extras_names: Sequence[str]) -> None:
        n = data.shape[0]
        if n == 0:
            return
        n0, n1 = self.n, self.n + n
        if extras_names and not self.extras:
            eg = self.group.require_group(schema.EXTRAS_GROUP)
            for name in extras_names:
                ds = eg.create_dataset(
                    name, shape=(0,), maxshape=(None,), chunks=(schema.CHUNK_ROWS,), dtype=np.float64
                )
                ds.attrs["unit"] = ""
                self.extras[name] = ds
        columns: list[tuple[h5py.Dataset, Any]] = [(self.time, data[:, COL_T]), (self.k, data[:, COL_K])]
        columns += [(ds, data[:, sl]) for ds, sl in self.arm]
        columns += [(ds, data[:, COL_EXTRAS + j]) for j, ds in enumerate(self.extras.values())]
        for ds, values in columns:
            ds.resize(n1, axis=0)
            ds[n0:n1] = values
        self.n = n1
        if n0 == 0:
            self.t_first = float(data[0, COL_T])
        self.t_last = float(data[-1, COL_T])
        # n_samples is updated after the rows exist: a reader trusting n_samples never reads unwritten rows.
        self.group.attrs["n_samples"] = self.n
        self.group.attrs["duration"] = self.duration()

    def duration(self) -> float:
        return 0.0 if self.n == 0 else self.t_last - self.t_first + self.period


class _FileSink:
    """Opens / creates / validates the file and applies the producer's messages to it."""

    def __init__(self, path: str, resume: bool, fsync: bool, notes: str) -> None:
        self.path = path
        self.fsync = fsync
        self.folder = os.path.dirname(os.path.abspath(path))
        exists = os.path.exists(path)
        if exists and not resume:
            raise RecordingError(f"{path}: file exists; pass --resume to append episodes to it")
        if exists:
            try:
                self.f = h5py.File(path, "r+")
            except OSError as exc:
                raise RecordingError(f"{path}: cannot open as HDF5 for appending ({first_line(exc)})") from None
            try:
                schema.validate_file_attrs(self.f.attrs, path)
            except RecordingError:
                self.f.close()
                raise
        else:
            try:
                self.f = h5py.File(path, "w-")
            except OSError as exc:
                raise RecordingError(f"{path}: cannot create ({first_line(exc)})") from None
            self.f.attrs["format"] = schema.FORMAT_NAME
            self.f.attrs["format_version"] = schema.FORMAT_VERSION
            self.f.attrs["created"] = _now_iso()
            self.f.attrs["software_version"] = schema.software_version()
            self.f.attrs["notes"] = notes
        self.root = self.f.require_group(schema.EPISODES_GROUP)
        self.indices = sorted(i for i in (schema.episode_index(n) for n in self.root) if i >= 0)
        self.episodes: dict[str, _EpisodeSink] = {}
        self.flush()

    def flush(self) -> None:
        self.f.flush()
        if self.fsync:
            os.fsync(self.f.id.get_vfd_handle())

    def begin(self, name: str, attrs: dict[str, Any]) -> None:
        if name in self.root:
            raise RecordingError(f"{self.path}: episode {name} already exists")
        g = self.root.create_group(name)
        try:
            for key, value in attrs.items():
                g.attrs[key] = value
            self.episodes[name] = _EpisodeSink(g, str(attrs.get("cmd_unit", "rad/s")))
        except BaseException:
            # a group without its attributes would make every reader refuse the file: take it back; where even
            # that fails (a full disk), the readers skip a group that lacks them (reader.half_made)
            with contextlib.suppress(Exception):
                del self.root[name]
            raise
        self.flush()

    def block(self, name: str, data: F64, extras_names: Sequence[str]) -> None:
        ep = self.episodes[name]
        # HDF5 cannot survive a write that meets a full disk (its metadata ends up pointing past the end of the
        # file), so the episode stops while there is room to finish the file cleanly
        free = shutil.disk_usage(self.folder).free
        if free < DISK_RESERVE:
            raise DiskNearlyFull(
                f"only {free / 2**20:.1f} MiB left on the disk (reserve {DISK_RESERVE / 2**20:.0f} MiB): recording "
                f"stopped after {ep.n_flushed} samples, the last block written in full"
            )
        ep.append(data, extras_names)
        self.flush()
        ep.n_flushed = ep.n

    def fail(self, name: str, reason: str, attrs: dict[str, Any] | None = None,
             json_keys: Sequence[str] = ()) -> None:
        """After a failed write (a full disk): cut the episode back to its last block flushed in full, mark it
        incomplete with the reason. Best effort: the attributes may not reach a disk that is full."""
        ep = self.episodes.get(name)
        if ep is None:
            return
        g = ep.group
        with contextlib.suppress(Exception):
            ep.n = ep.n_flushed
            g.attrs["n_samples"] = ep.n_flushed
            g.attrs["completed"] = False
            g.attrs["write_error"] = reason
            g.attrs["duration"] = ep.duration() if ep.n_flushed else 0.0
            for key, value in (attrs or {}).items():
                g.attrs[key] = value
            old = json.loads(str(g.attrs.get("json_attrs", "[]")))
            g.attrs["json_attrs"] = schema.json_dumps_list(sorted(set(old) | set(json_keys)))
        with contextlib.suppress(Exception):
            self.flush()

    def end(
        self, name: str, completed: bool, dropped: int, attrs: dict[str, Any] | None = None,
        json_keys: Sequence[str] = (),
    ) -> None:
        ep = self.episodes.pop(name)
        if attrs:
            # attributes known only at the end (the run's fault counts); JSON names join those of begin
            for key, value in attrs.items():
                ep.group.attrs[key] = value
            old = json.loads(str(ep.group.attrs.get("json_attrs", "[]")))
            ep.group.attrs["json_attrs"] = schema.json_dumps_list(sorted(set(old) | set(json_keys)))
        ep.group.attrs["dropped_samples"] = dropped
        ep.group.attrs["duration"] = ep.duration()
        ep.group.attrs["n_samples"] = ep.n
        ep.group.attrs["completed"] = bool(completed and dropped == 0)
        self.flush()

    def close(self) -> None:
        # Open episodes stay completed=False: their end() never came. A failing close (a full disk) was reported
        # already, through the failed write before it.
        with contextlib.suppress(Exception):
            self.flush()
        with contextlib.suppress(Exception):
            self.f.close()


class DiskNearlyFull(OSError):
    """Free space fell below DISK_RESERVE while recording."""


def _reason(exc: BaseException) -> str:
    """What went wrong, in words: h5py hides errno behind long messages, a full disk must still say so."""
    text = str(exc)
    if isinstance(exc, DiskNearlyFull):
        return text
    errno_ = getattr(exc, "errno", None)
    if errno_ == errno.ENOSPC or "no space left" in text.lower() or "errno = 28" in text.lower():
        return "No space left on device: the disk is full"
    if errno_ == errno.EDQUOT or "quota" in text.lower():
        return "Disk quota exceeded"
    return first_line(exc)


class Inbox(Protocol):
    def get(self, timeout: float) -> Message: ...


class Outbox(Protocol):
    def put(self, msg: Reply) -> None: ...


class DequeSource:
    """The writer thread's inbox: the producer's deque, polled (see POLL_WRITER for why not a blocking queue)."""

    def __init__(self, dq: collections.deque[Message]) -> None:
        self.dq = dq

    def get(self, timeout: float) -> Message:
        try:
            return self.dq.popleft()
        except IndexError:
            time.sleep(POLL_WRITER)
            raise queue.Empty from None


class _PipeSource:
    """The writer process's inbox: the read end of the pipe the relay thread writes to."""

    def __init__(self, conn: Connection) -> None:
        self.conn = conn

    def get(self, timeout: float) -> Message:
        if self.conn.poll(timeout):
            msg: Message = self.conn.recv()  # EOFError when the recording process is gone
            return msg
        raise queue.Empty


class _PipeOutbox:
    def __init__(self, conn: Connection) -> None:
        self.conn = conn

    def put(self, msg: Reply) -> None:
        with contextlib.suppress(OSError):  # the parent may be gone; nobody to tell
            self.conn.send(msg)


def serve(
    path: str,
    resume: bool,
    fsync: bool,
    notes: str,
    inbox: Inbox,
    outbox: Outbox,
    counters: WriterCounters,
    parent_alive: Callable[[], bool],
) -> None:
    """The writer's loop, the same in a thread and in a process."""
    c = counters
    try:
        sink = _FileSink(path, resume, fsync, notes)
    except RecordingError as exc:
        outbox.put(Failed(str(exc)))
        return
    except Exception as exc:  # a writer must answer, whatever happened
        outbox.put(Failed(f"{path}: cannot open ({first_line(exc)})"))
        return
    outbox.put(Opened(sink.indices))
    error: str | None = None
    try:
        while True:
            try:
                msg = inbox.get(timeout=_POLL)
            except queue.Empty:
                if not parent_alive():
                    break  # the recording process died: close the file cleanly, episodes stay incomplete
                continue
            except (EOFError, OSError):
                break  # the recording process died (possibly mid-message): close the file cleanly
            try:
                if isinstance(msg, Block):
                    if error is None:
                        t0 = time.perf_counter()
                        sink.block(msg.name, msg.data, msg.extras)
                        dt = time.perf_counter() - t0
                        c.blocks_written += 1
                        c.samples_written += msg.data.shape[0]
                        c.write_time_total += dt
                        c.write_time_max = max(c.write_time_max, dt)
                elif isinstance(msg, Begin):
                    if error is None:
                        sink.begin(msg.name, msg.attrs)
                elif isinstance(msg, End):
                    if error is None:
                        sink.end(msg.name, msg.completed, msg.dropped, msg.attrs, msg.json_keys)
                    else:
                        sink.fail(msg.name, error, msg.attrs, msg.json_keys)  # the end attributes (faults) too
                        sink.episodes.pop(msg.name, None)
                    outbox.put(Ended(error))
                    error = None
                elif isinstance(msg, Close):
                    break
            except Exception as exc:  # e.g. disk full: cut the episode back now, report at its end()
                name = getattr(msg, "name", "")
                error = f"{path}: writing {name} failed ({_reason(exc)})"
                if isinstance(msg, Block):
                    sink.fail(msg.name, error)
    finally:
        sink.close()
        outbox.put(Closed(error))


def process_main(
    path: str, resume: bool, fsync: bool, notes: str, inbox: Connection, outbox: Connection,
    counters: WriterCounters,
) -> None:
    """Entry point of the writer process (spawned by RecordingFile)."""
    parent = multiprocessing.process.parent_process()

    def alive() -> bool:
        return parent is not None and parent.is_alive()

    serve(path, resume, fsync, notes, _PipeSource(inbox), _PipeOutbox(outbox), counters, parent_alive=alive)


def relay(dq: collections.deque[Message], conn: Connection) -> None:
    """Process mode: move messages from the producer's deque into the pipe to the writer process.

    Runs in a thread of the recording process. Polling (not a blocking queue) keeps the control thread's hand-off
    free of thread wake-ups; the pipe write itself releases the GIL, and a full pipe only blocks this thread.
    """
    while True:
        try:
            msg = dq.popleft()
        except IndexError:
            time.sleep(POLL_WRITER)
            continue
        try:
            conn.send(msg)
        except OSError:
            return  # the writer process is gone; the producer notices through its reply wait
        if isinstance(msg, Close):
            return
