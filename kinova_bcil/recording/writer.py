"""HDF5 episode writer: the control thread only copies numbers; a separate writer appends and flushes.

Flow of one sample: `EpisodeRecorder.__call__` (control thread, a few us) copies the CycleSample into a row of a
preallocated, recycled block (100 rows); a full block is appended to a bounded hand-off deque, which the writer polls
every 10 ms. The writer appends the block to every dataset, updates `n_samples` and flushes the file. A flushed
file is consistent on disk, so a SIGKILL loses at most the unflushed tail (see docs/data-format.md).

The writer runs in a separate process by default (`writer="process"`; a relay thread moves blocks from the deque
into a pipe): h5py holds the GIL for the whole of each call (about 1.5-2.3 ms per 100-row block of 14 datasets
here), and a writer *thread* makes the 1 kHz control thread wait for the GIL when it wakes up. The numbers behind
that choice come from benchmarks/bench_recording.py. `writer="thread"` remains for platforms where starting a process
is not wanted. A writer process also finishes the file cleanly when the recording process is killed: it reads EOF
on its pipe (or sees its parent gone), closes the file and exits.

Why a polled deque and not queue.Queue / multiprocessing.Queue: waking a thread blocked on a queue cost the control
thread 40-50 us per hand-off here (futex wake-up, context switch, GIL); appending to a deque wakes nobody.

Queue-full policy: when `queue_blocks` blocks are already waiting, the producer counts a queue-full event and waits
(polling every 0.2 ms) up to `put_timeout` (default 20 ms, twenty control cycles) for room; if there is still none
the block is dropped and counted (`dropped_blocks`, `dropped_samples`). A dropped block is never silent: the episode
is marked `completed = False` with its `dropped_samples` attribute set, and `end()` raises RecordingError after
finishing the file. Stalling the loop without limit is not an option: the arms' watchdogs would stop them.
"""

from __future__ import annotations

import atexit
import collections
import contextlib
import datetime as _dt
import errno
import json
import math
import multiprocessing as mp
import multiprocessing.process
import os
import queue
import shutil
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from multiprocessing.connection import Connection
from pathlib import Path
from typing import Any, Literal

import h5py
import numpy as np
import numpy.typing as npt

from kinova_bcil.errors import RecordingError
from kinova_bcil.fileio import check_writable
from kinova_bcil.recording import schema
from kinova_bcil.types import N_JOINTS, CycleSample

WriterKind = Literal["process", "thread"]
F64 = npt.NDArray[np.float64]

# Packed block columns: 0 time, 1 k, then arm-major / field-major (6 each), then extras.
_COL_T = 0
_COL_K = 1
_COL_ARMS = 2
_N_ARM_COLS = len(schema.ARMS) * len(schema.ARM_FIELDS) * N_JOINTS  # 72
_COL_EXTRAS = _COL_ARMS + _N_ARM_COLS

_REPLY_TIMEOUT = 60.0  # s: longest wait for the writer to open a file or drain an episode (a slow disk)
# bytes of free disk below which the writer ends the episode: enough for the file's metadata to be finished cleanly
DISK_RESERVE = 64 * 2**20
_POLL = 0.5  # s: how often an idle writer process checks its parent is alive
# s: how often the writer thread / relay thread looks for new blocks. Polling, because waking a thread blocked on a
# queue costs the 1 kHz control thread 40-50 us per hand-off (a futex wake-up and the GIL; measured here), while a
# 10 ms poll costs it nothing and adds at most 10 ms of latency to a block that waits 100 ms for its rows anyway.
_POLL_WRITER = 0.01
_QUEUE_FULL_STEP = 0.0002  # s: how finely a producer facing a full queue checks for room


def _now_iso() -> str:
    return _dt.datetime.now(_dt.UTC).isoformat(timespec="milliseconds")


@dataclass(frozen=True, slots=True)
class RecordingStats:
    """What the recorder did in one episode. Times in s."""

    samples_recorded: int  # rows received by the listener
    samples_written: int  # rows appended and flushed by the writer
    blocks_written: int
    max_queue_depth: int  # largest number of blocks waiting in the queue (producer's view)
    queue_full_events: int  # hand-offs that found the queue full (the producer then waited)
    dropped_blocks: int
    dropped_samples: int
    write_time_total: float  # s spent appending + flushing
    write_time_max: float  # s for the slowest block
    listener_time_max: float  # s: slowest single __call__ (includes a hand-off)

    def as_dict(self) -> dict[str, float | int]:
        return asdict(self)


# --------------------------------------------------------------------------------------------------------------
# The writer side: owns the h5py.File. Runs in the writer thread or the writer process, never in the control thread.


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
        col = _COL_ARMS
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
        columns: list[tuple[h5py.Dataset, Any]] = [(self.time, data[:, _COL_T]), (self.k, data[:, _COL_K])]
        columns += [(ds, data[:, sl]) for ds, sl in self.arm]
        columns += [(ds, data[:, _COL_EXTRAS + j]) for j, ds in enumerate(self.extras.values())]
        for ds, values in columns:
            ds.resize(n1, axis=0)
            ds[n0:n1] = values
        self.n = n1
        if n0 == 0:
            self.t_first = float(data[0, _COL_T])
        self.t_last = float(data[-1, _COL_T])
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
                raise RecordingError(f"{path}: cannot open as HDF5 for appending ({_first_line(exc)})") from None
            try:
                schema.validate_file_attrs(self.f.attrs, path)
            except RecordingError:
                self.f.close()
                raise
        else:
            try:
                self.f = h5py.File(path, "w-")
            except OSError as exc:
                raise RecordingError(f"{path}: cannot create ({_first_line(exc)})") from None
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
        for key, value in attrs.items():
            g.attrs[key] = value
        self.episodes[name] = _EpisodeSink(g, str(attrs.get("cmd_unit", "rad/s")))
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
    return _first_line(exc)


def _first_line(exc: BaseException) -> str:
    text = str(exc).strip().splitlines()
    return text[0] if text else type(exc).__name__


# Counters shared with the producer: [blocks_written, samples_written, write_time_total, write_time_max].
_N_COUNTERS = 4


class _DequeSource:
    """The writer thread's inbox: the producer's deque, polled (see _POLL_WRITER for why not a blocking queue)."""

    def __init__(self, dq: collections.deque[tuple[Any, ...]]) -> None:
        self.dq = dq

    def get(self, timeout: float) -> tuple[Any, ...]:
        try:
            return self.dq.popleft()
        except IndexError:
            time.sleep(_POLL_WRITER)
            raise queue.Empty from None


class _PipeSource:
    """The writer process's inbox: the read end of the pipe the relay thread writes to."""

    def __init__(self, conn: Connection) -> None:
        self.conn = conn

    def get(self, timeout: float) -> tuple[Any, ...]:
        if self.conn.poll(timeout):
            msg: tuple[Any, ...] = self.conn.recv()  # EOFError when the recording process is gone
            return msg
        raise queue.Empty


class _PipeOutbox:
    def __init__(self, conn: Connection) -> None:
        self.conn = conn

    def put(self, msg: tuple[Any, ...]) -> None:
        with contextlib.suppress(OSError):  # the parent may be gone; nobody to tell
            self.conn.send(msg)


def _serve(
    path: str,
    resume: bool,
    fsync: bool,
    notes: str,
    inbox: Any,
    outbox: Any,
    counters: Any,
    parent_alive: Callable[[], bool],
) -> None:
    """The writer's loop, the same in a thread and in a process."""
    c = np.frombuffer(counters, dtype=np.float64, count=_N_COUNTERS)
    try:
        sink = _FileSink(path, resume, fsync, notes)
    except RecordingError as exc:
        outbox.put(("error", str(exc)))
        return
    except Exception as exc:  # a writer must answer, whatever happened
        outbox.put(("error", f"{path}: cannot open ({_first_line(exc)})"))
        return
    outbox.put(("ok", sink.indices))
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
            kind = msg[0]
            try:
                if kind == "block":
                    if error is None:
                        t0 = time.perf_counter()
                        sink.block(msg[1], msg[2], msg[3])
                        dt = time.perf_counter() - t0
                        c[0] += 1
                        c[1] += msg[2].shape[0]
                        c[2] += dt
                        c[3] = max(c[3], dt)
                elif kind == "begin":
                    if error is None:
                        sink.begin(msg[1], msg[2])
                elif kind == "end":
                    if error is None:
                        sink.end(*msg[1:])
                    else:
                        sink.fail(msg[1], error, *msg[4:6])  # the end attributes (faults, end_reason) too
                        sink.episodes.pop(msg[1], None)
                    outbox.put(("ok", None) if error is None else ("error", error))
                    error = None
                elif kind == "close":
                    break
            except Exception as exc:  # e.g. disk full: cut the episode back now, report at its end()
                error = f"{path}: writing {msg[1] if len(msg) > 1 else ''} failed ({_reason(exc)})"
                if kind == "block":
                    sink.fail(msg[1], error)
    finally:
        sink.close()
        outbox.put(("closed", error))


def _process_main(
    path: str, resume: bool, fsync: bool, notes: str, inbox: Connection, outbox: Connection, counters: Any
) -> None:
    parent = multiprocessing.process.parent_process()

    def alive() -> bool:
        return parent is not None and parent.is_alive()

    _serve(path, resume, fsync, notes, _PipeSource(inbox), _PipeOutbox(outbox), counters, parent_alive=alive)


def _relay(dq: collections.deque[tuple[Any, ...]], conn: Connection, sent: list[int]) -> None:
    """Process mode: move messages from the producer's deque into the pipe to the writer process.

    Runs in a thread of the recording process. Polling (not a blocking queue) keeps the control thread's hand-off
    free of thread wake-ups; the pipe write itself releases the GIL, and a full pipe only blocks this thread.
    """
    while True:
        try:
            msg = dq.popleft()
        except IndexError:
            time.sleep(_POLL_WRITER)
            continue
        try:
            conn.send(msg)
        except OSError:
            return  # the writer process is gone; the producer notices through _reply
        sent[0] += 1
        if msg[0] == "close":
            return


# --------------------------------------------------------------------------------------------------------------
# The producer side.


class RecordingFile:
    """An episode file open for recording. Use as a context manager, or call close().

    path: the HDF5 file. resume: append to an existing file (created when missing); without it an existing file is
    refused so a recording can never overwrite demonstrations. writer: "process" (default) or "thread", see the
    module doc. queue_blocks: bound of the hand-off queue, in blocks (64 x 100 rows = 6.4 s at 1 kHz).
    block_rows: rows per block (each block is one append + flush).
    put_timeout: longest wait (s) of the producer for room in a full queue before a block is dropped.
    min_free_bytes: refuse to start with less free disk than this. fsync: also ask the disk to commit each block
    (survives power loss, costs write time). max_extras: most extras signals an episode may record (sizes the
    preallocated block pool).
    """

    def __init__(
        self,
        path: str | os.PathLike[str],
        *,
        resume: bool = False,
        writer: WriterKind = "process",
        block_rows: int = 100,
        queue_blocks: int = 64,
        put_timeout: float = 0.02,
        min_free_bytes: int = 256 * 2**20,
        fsync: bool = False,
        notes: str = "",
        max_extras: int = 16,
    ) -> None:
        self.path = Path(path)
        if writer not in ("process", "thread"):
            raise RecordingError(f"{path}: unknown writer {writer!r} (process or thread)")
        if block_rows < 1 or queue_blocks < 1:
            raise RecordingError(f"{path}: block_rows and queue_blocks must be at least 1")
        try:
            check_writable(self.path)
        except OSError as exc:
            raise RecordingError(str(exc)) from None
        parent = self.path.parent if str(self.path.parent) else Path(".")
        free = shutil.disk_usage(parent).free
        if free < min_free_bytes:
            raise RecordingError(
                f"{self.path}: only {free / 2**20:.0f} MiB free on the disk, "
                f"need at least {min_free_bytes / 2**20:.0f} MiB"
            )
        existed = self.path.exists()
        if existed and not resume:
            raise RecordingError(f"{self.path}: file exists; pass --resume to append episodes to it")
        self.writer: WriterKind = writer
        self.block_rows = block_rows
        self.max_extras = max_extras
        # Block pool: allocating a fresh 60 kB block per hand-off costs 20-40 us of page faults in the control
        # thread (measured), so blocks are preallocated, touched once here, and recycled. A block is reused only
        # after queue_blocks + 1 later hand-offs succeeded; by then the bounded queue guarantees the writer has
        # taken it (and finished with it: it handles one block at a time). See EpisodeRecorder._hand_off.
        width = _COL_EXTRAS + max_extras
        self._pool = [np.zeros(block_rows * width, dtype=np.float64) for _ in range(queue_blocks + 2)]
        for b in self._pool:
            b.fill(0.0)  # touch the pages now, not in the control thread
        self._pool_next = 0
        self.put_timeout = put_timeout
        self._closed = False
        self._current: EpisodeRecorder | None = None
        self.queue_blocks = queue_blocks
        args = (str(self.path), resume, fsync, notes)
        # The hand-off queue: a deque (append and len are atomic under the GIL and wake nobody), bounded by the
        # producer itself against queue_blocks.
        self._dq: collections.deque[tuple[Any, ...]] = collections.deque()
        self._relay: threading.Thread | None = None
        self._worker: threading.Thread | multiprocessing.process.BaseProcess
        if writer == "process":
            ctx = mp.get_context("spawn")  # fork would copy the locks other threads of the control process hold
            self._counters: Any = ctx.RawArray("d", _N_COUNTERS)
            child_in, self._pipe = ctx.Pipe(duplex=False)
            self._replies, child_out = ctx.Pipe(duplex=False)
            self._worker = ctx.Process(
                target=_process_main,
                args=(*args, child_in, child_out, self._counters),
                name="bcil-recorder",
                daemon=True,
            )
            self._worker.start()
            # Only the child keeps these ends: the parent's death then reads as EOF in the child.
            child_in.close()
            child_out.close()
            self._relay = threading.Thread(
                target=_relay, args=(self._dq, self._pipe, [0]), name="bcil-recorder-relay", daemon=True
            )
            self._relay.start()
        else:
            self._counters = mp.RawArray("d", _N_COUNTERS)
            self._outbox: queue.Queue[tuple[Any, ...]] = queue.Queue()
            self._worker = threading.Thread(
                target=_serve,
                args=(*args, _DequeSource(self._dq), self._outbox, self._counters, lambda: True),
                name="bcil-recorder",
                daemon=True,
            )
            self._worker.start()
        reply = self._reply("open the file")
        if reply[0] != "ok":
            self._dq.append(("close",))  # the relay thread's cue to end; without it _join waits out its timeout
            self._join()
            raise RecordingError(str(reply[1]))
        self._next_index = (max(reply[1]) + 1) if reply[1] else 0
        self._n_existing = len(reply[1])
        self._created = not existed  # removed again at close when nothing was recorded into it
        self._rows_seen = 0  # samples handed to this file's episodes, written or not
        atexit.register(self.close)

    @property
    def counters(self) -> F64:
        return np.frombuffer(self._counters, dtype=np.float64, count=_N_COUNTERS)

    @property
    def episodes_before(self) -> int:
        """Episodes the file held when it was opened."""
        return self._n_existing

    def _get_reply(self, timeout: float) -> tuple[Any, ...]:
        if self.writer == "process":
            if self._replies.poll(timeout):
                try:
                    reply: tuple[Any, ...] = self._replies.recv()
                except EOFError:
                    raise queue.Empty from None
                return reply
            raise queue.Empty
        return self._outbox.get(timeout=timeout)

    def _reply(self, what: str) -> tuple[Any, ...]:
        deadline = time.monotonic() + _REPLY_TIMEOUT
        while True:
            try:
                return self._get_reply(0.2)
            except queue.Empty:
                if not self._worker.is_alive():
                    raise RecordingError(f"{self.path}: the writer stopped unexpectedly ({what})") from None
                if time.monotonic() > deadline:
                    raise RecordingError(f"{self.path}: the writer did not answer in time ({what})") from None

    def _send(self, msg: tuple[Any, ...]) -> None:
        """Queue a control message (begin, end, close, an episode's tail): never dropped, not time-critical."""
        self._dq.append(msg)

    def begin_episode(self, attrs: dict[str, Any], extras: Sequence[str] | None = None) -> EpisodeRecorder:
        """Start the next episode (ep_NNNN) and return its listener.

        attrs: episode attributes (docs/data-format.md); `control_period` (s) is required, the others default.
        extras: names of the CycleSample.extras signals to record; None takes the keys of the first sample (the
        first max_extras of them).
        """
        if self._closed:
            raise RecordingError(f"{self.path}: file is closed")
        if self._current is not None and not self._current.ended:
            raise RecordingError(f"{self.path}: episode {self._current.name} has not ended")
        if extras is not None and len(extras) > self.max_extras:
            raise RecordingError(f"{self.path}: {len(extras)} extras signals, at most max_extras={self.max_extras}")
        if "control_period" not in attrs:
            raise RecordingError(f"{self.path}: begin_episode needs attrs['control_period'] (s)")
        full: dict[str, Any] = {
            "mop_length": math.nan,
            "operator": "",
            "seed": -1,
            "gains": {},
            "calibration": {},
            "loop": {},
            "cmd_unit": "rad/s",
            "notes": "",
            "kind": "demonstration",
            **attrs,
        }
        try:
            encoded, json_keys = schema.encode_attrs(full)
        except TypeError as exc:
            raise RecordingError(f"{self.path}: {exc}") from None
        try:
            encoded["control_period"] = float(encoded["control_period"])
            encoded["mop_length"] = float(encoded["mop_length"])
            encoded["seed"] = int(encoded["seed"])
        except (TypeError, ValueError) as exc:
            raise RecordingError(f"{self.path}: bad episode attribute ({exc})") from None
        if not encoded["control_period"] > 0:
            raise RecordingError(f"{self.path}: control_period must be positive (s)")
        encoded.update(
            software_version=schema.software_version(),
            start_time=_now_iso(),
            duration=0.0,
            n_samples=0,
            completed=False,  # becomes True only at a clean end(): a cut episode reads as incomplete
            dropped_samples=0,
            json_attrs=schema.json_dumps_list(json_keys),
        )
        name = schema.episode_name(self._next_index)
        self._next_index += 1
        self._send(("begin", name, encoded))
        rec = EpisodeRecorder(self, name, extras, self.counters.copy())
        self._current = rec
        return rec

    def close(self) -> None:
        """End a running episode as incomplete, drain the writer and close the file. Idempotent."""
        if self._closed:
            return
        if self._current is not None and not self._current.ended:
            with contextlib.suppress(RecordingError):
                self._current.end(completed=False)
        self._closed = True
        with contextlib.suppress(Exception):
            atexit.unregister(self.close)
        with contextlib.suppress(Exception):
            self._send(("close",))
        self._join()
        if self._created and self._rows_seen == 0:
            # a file this run created whose episodes never received a sample (a run that failed before its
            # first cycle): removed, so that the rerun is not refused with "file exists"
            with contextlib.suppress(OSError):
                self.path.unlink()

    def _join(self) -> None:
        if self._relay is not None:
            self._relay.join(timeout=_REPLY_TIMEOUT)
        self._worker.join(timeout=_REPLY_TIMEOUT)
        if isinstance(self._worker, multiprocessing.process.BaseProcess):
            if self._worker.is_alive():
                self._worker.terminate()
            self._pipe.close()
            self._replies.close()

    def __enter__(self) -> RecordingFile:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class EpisodeRecorder:
    """The listener of one episode: call it with each CycleSample (in the control thread), then end() it."""

    def __init__(self, owner: RecordingFile, name: str, extras: Sequence[str] | None, counters0: F64) -> None:
        self._owner = owner
        self.name = name
        self._rows = owner.block_rows
        self._keys: tuple[str, ...] | None = tuple(extras) if extras is not None else None
        self._buf: F64 | None = None
        self._arms: F64 | None = None
        self._i = 0
        self._counters0 = counters0
        self.ended = False
        self.samples_recorded = 0
        self.max_queue_depth = 0
        self.queue_full_events = 0
        self.dropped_blocks = 0
        self.dropped_samples = 0
        self.listener_time_max = 0.0
        if self._keys is not None:
            self._new_buffer()

    def _new_buffer(self) -> None:
        assert self._keys is not None
        owner = self._owner
        width = _COL_EXTRAS + len(self._keys)
        flat = owner._pool[owner._pool_next % len(owner._pool)]
        owner._pool_next += 1
        # The first rows*width values of the flat block, as a contiguous (rows, width) array: pickles without a copy.
        self._buf = flat[: self._rows * width].reshape(self._rows, width)
        # (rows, 12, 6) view: one assignment copies all twelve arm vectors of a sample.
        self._arms = self._buf[:, _COL_ARMS:_COL_EXTRAS].reshape(self._rows, 12, N_JOINTS)
        self._i = 0

    def __call__(self, sample: CycleSample) -> None:
        t0 = time.perf_counter()
        if self.ended:
            raise RecordingError(f"{self._owner.path}: episode {self.name} has ended")
        if self._buf is None:
            self._keys = tuple(sample.extras)[: self._owner.max_extras]
            self._new_buffer()
        buf, arms, i = self._buf, self._arms, self._i
        assert buf is not None and arms is not None and self._keys is not None
        m, s = sample.master, sample.slave
        ms, ss = m.state, s.state
        buf[i, _COL_T] = sample.t
        buf[i, _COL_K] = sample.k
        arms[i] = (
            ms.theta, ms.dtheta, ms.tau, ms.tau_raw, m.cmd, m.tau_ref,
            ss.theta, ss.dtheta, ss.tau, ss.tau_raw, s.cmd, s.tau_ref,
        )  # fmt: skip
        if self._keys:
            ex = sample.extras
            for j, key in enumerate(self._keys):
                buf[i, _COL_EXTRAS + j] = ex.get(key, math.nan)
        self._i = i + 1
        self.samples_recorded += 1
        if self._i == self._rows:
            if self._hand_off(buf):
                self._new_buffer()
            else:
                self._i = 0  # dropped: this block was never queued, so it is refilled in place
        dt = time.perf_counter() - t0
        if dt > self.listener_time_max:
            self.listener_time_max = dt

    def _hand_off(self, block: F64) -> bool:
        """Queue a block for the writer; True when queued (the block then belongs to the writer until recycled)."""
        owner = self._owner
        dq, bound = owner._dq, owner.queue_blocks
        if len(dq) >= bound:
            self.queue_full_events += 1
            deadline = time.perf_counter() + owner.put_timeout
            while len(dq) >= bound:
                if time.perf_counter() >= deadline:
                    self.dropped_blocks += 1
                    self.dropped_samples += block.shape[0]
                    return False
                time.sleep(_QUEUE_FULL_STEP)
        dq.append(("block", self.name, block, self._keys))
        depth = len(dq)
        if depth > self.max_queue_depth:
            self.max_queue_depth = depth
        return True

    def stats(self) -> RecordingStats:
        c = self._owner.counters - self._counters0
        return RecordingStats(
            samples_recorded=self.samples_recorded,
            samples_written=int(c[1]),
            blocks_written=int(c[0]),
            max_queue_depth=self.max_queue_depth,
            queue_full_events=self.queue_full_events,
            dropped_blocks=self.dropped_blocks,
            dropped_samples=self.dropped_samples,
            write_time_total=float(c[2]),
            write_time_max=float(self._owner.counters[3]),
            listener_time_max=self.listener_time_max,
        )

    def end(self, completed: bool = True, attrs: dict[str, Any] | None = None) -> RecordingStats:
        """Hand over the partial block, wait until everything is on disk, write duration and completion.

        attrs: further episode attributes known only now (e.g. the run's fault counts), stored like begin's.

        Raises RecordingError when the writer failed or samples were dropped (the file is finished first).
        """
        if self.ended:
            return self.stats()
        self.ended = True
        owner = self._owner
        owner._rows_seen += self.samples_recorded
        if self._buf is not None and self._i > 0:
            tail = self._buf[: self._i].copy()
            # The tail is not time-critical: wait as long as needed rather than drop it.
            owner._send(("block", self.name, tail, self._keys))
        try:
            encoded, json_keys = schema.encode_attrs(attrs or {})
        except TypeError as exc:  # never lose the episode's end over a bad extra attribute
            encoded, json_keys = {"end_attrs_error": str(exc)}, []
        owner._send(("end", self.name, bool(completed), self.dropped_samples, encoded, json_keys))
        reply = owner._reply(f"end {self.name}")
        stats = self.stats()
        if reply[0] != "ok":
            raise RecordingError(str(reply[1]))
        if self.dropped_samples:
            raise RecordingError(
                f"{owner.path}: episode {self.name} lost {self.dropped_samples} samples "
                f"({self.dropped_blocks} blocks) because the writer fell behind; it is marked incomplete"
            )
        return stats
