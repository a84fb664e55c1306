"""HDF5 episode writer: the control thread only copies numbers; a separate writer appends and flushes.

Flow of one sample: `EpisodeRecorder.__call__` (control thread, a few us) copies the CycleSample into a row of a
preallocated, recycled block (100 rows); a full block is appended to a bounded hand-off deque, which the writer polls
every 10 ms. The writer appends the block to every dataset, updates `n_samples` and flushes the file. A flushed
file is consistent on disk, so a SIGKILL loses at most the unflushed tail (see docs/data-format.md).

The writer runs in a separate process by default (`writer="process"`; a relay thread moves blocks from the deque
into a pipe): h5py holds the GIL for the whole of each call, milliseconds per block, and a writer *thread* makes the
1 kHz control thread wait for the GIL when it wakes up (the figures and their command: docs/performance.md,
"Recording"). `writer="thread"` remains for platforms where starting a process is not wanted. A writer process also
finishes the file cleanly when the recording process is killed: it reads EOF on its pipe (or sees its parent gone),
closes the file and exits. The writer side lives in recording/sink.py.

Why a polled deque and not queue.Queue / multiprocessing.Queue: waking a thread blocked on a queue costs the control
thread a futex wake-up, a context switch and the GIL per hand-off; appending to a deque wakes nobody.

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
import math
import multiprocessing as mp
import multiprocessing.process
import os
import queue
import shutil
import threading
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np
import numpy.typing as npt

from kinova_bcil.errors import RecordingError
from kinova_bcil.fileio import check_writable
from kinova_bcil.interrupt import quiet_start
from kinova_bcil.recording import schema
from kinova_bcil.recording.sink import (
    COL_ARMS,
    COL_EXTRAS,
    COL_K,
    COL_T,
    Begin,
    Block,
    Close,
    CounterSnapshot,
    DequeSource,
    End,
    Ended,
    Message,
    Opened,
    Reply,
    WriterCounters,
    _now_iso,
    process_main,
    relay,
    serve,
)
from kinova_bcil.types import N_JOINTS, CycleSample

WriterKind = Literal["process", "thread"]
F64 = npt.NDArray[np.float64]

_REPLY_TIMEOUT = 60.0  # s: longest wait for the writer to open a file or drain an episode (a slow disk)
_QUEUE_FULL_STEP = 0.0002  # s: how finely a producer facing a full queue checks for room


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


@dataclass(slots=True)
class _HandOffCounts:
    """The producer's side of one episode's hand-offs."""

    max_queue_depth: int = 0
    queue_full_events: int = 0
    dropped_blocks: int = 0
    dropped_samples: int = 0


class _HandOff:
    """The recycled block pool and the bounded hand-off deque between the control thread and the writer.

    Blocks are preallocated and touched once here: a fresh block per hand-off costs the control thread page faults
    (docs/performance.md). A block is reused only after `bound + 1` later hand-offs succeeded; by then the bounded
    queue guarantees the writer has taken it and finished with it (it handles one block at a time). The deque's
    append and len are atomic under the GIL and wake nobody; the producer bounds it itself.
    """

    def __init__(self, n_values: int, bound: int, put_timeout: float) -> None:
        self.bound = bound
        self.put_timeout = put_timeout
        self.dq: collections.deque[Message] = collections.deque()
        self._pool = [np.zeros(n_values, dtype=np.float64) for _ in range(bound + 2)]
        for b in self._pool:
            b.fill(0.0)  # touch the pages now, not in the control thread
        self._next = 0

    def take_block(self, rows: int, width: int) -> F64:
        """The next block of the pool as a contiguous (rows, width) array (pickles without a copy)."""
        flat = self._pool[self._next % len(self._pool)]
        self._next += 1
        return flat[: rows * width].reshape(rows, width)

    def put_block(self, msg: Block, counts: _HandOffCounts) -> bool:
        """Queue a block for the writer, waiting up to put_timeout for room; False when it was dropped."""
        dq, bound = self.dq, self.bound
        if len(dq) >= bound:
            counts.queue_full_events += 1
            deadline = time.perf_counter() + self.put_timeout
            while len(dq) >= bound:
                if time.perf_counter() >= deadline:
                    counts.dropped_blocks += 1
                    counts.dropped_samples += msg.data.shape[0]
                    return False
                time.sleep(_QUEUE_FULL_STEP)
        dq.append(msg)
        depth = len(dq)
        if depth > counts.max_queue_depth:
            counts.max_queue_depth = depth
        return True

    def send(self, msg: Message) -> None:
        """Queue a control message (begin, end, close, an episode's tail): never dropped, not time-critical."""
        self.dq.append(msg)


class RecordingFile:
    """An episode file open for recording: `begin_episode` returns the listener of each episode in turn. Use as a
    context manager, or call close().

    :param path: the HDF5 file (docs/data-format.md).
    :param resume: append to an existing file (created when missing); without it an existing file is refused, so
        a recording can never overwrite demonstrations.
    :param writer: "process" (default) or "thread", see the module doc.
    :param block_rows: rows per block (each block is one append and flush).
    :param queue_blocks: bound of the hand-off queue, in blocks (64 x 100 rows = 6.4 s at 1 kHz).
    :param put_timeout: longest wait (s) of the producer for room in a full queue before a block is dropped.
    :param min_free_bytes: refuse to start with less free disk than this (bytes).
    :param fsync: also ask the disk to commit each block (survives power loss, costs write time).
    :param notes: the file's `notes` attribute (a new file only).
    :param max_extras: most extras signals an episode may record (sizes the preallocated block pool).
    :raises RecordingError: a bad argument, a file that exists without `resume`, a folder that cannot be written,
        too little free disk, or a file the writer cannot open (another format, an unknown version).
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
        self.handoff = _HandOff(block_rows * (COL_EXTRAS + max_extras), queue_blocks, put_timeout)
        self.put_timeout = put_timeout
        self._closed = False
        self._current: EpisodeRecorder | None = None
        self.queue_blocks = queue_blocks
        args = (str(self.path), resume, fsync, notes)
        self._relay: threading.Thread | None = None
        self._worker: threading.Thread | multiprocessing.process.BaseProcess
        if writer == "process":
            ctx = mp.get_context("spawn")  # fork would copy the locks other threads of the control process hold
            self._counters: WriterCounters = ctx.RawValue(WriterCounters)
            child_in, self._pipe = ctx.Pipe(duplex=False)
            self._replies, child_out = ctx.Pipe(duplex=False)
            self._worker = ctx.Process(
                target=process_main,
                args=(*args, child_in, child_out, self._counters),
                name="bcil-recorder",
                daemon=True,
            )
            with quiet_start():  # a Ctrl-C at its start-up is the recording process's to handle
                self._worker.start()
            # Only the child keeps these ends: the parent's death then reads as EOF in the child.
            child_in.close()
            child_out.close()
            self._relay = threading.Thread(
                target=relay, args=(self.handoff.dq, self._pipe), name="bcil-recorder-relay", daemon=True
            )
            self._relay.start()
        else:
            self._counters = WriterCounters()
            self._outbox: queue.Queue[Reply] = queue.Queue()
            self._worker = threading.Thread(
                target=serve,
                args=(*args, DequeSource(self.handoff.dq), self._outbox, self._counters, lambda: True),
                name="bcil-recorder",
                daemon=True,
            )
            self._worker.start()
        reply = self._reply("open the file")
        if not isinstance(reply, Opened):
            self.handoff.send(Close())  # the relay thread's cue to end; without it _join waits out its timeout
            self._join()
            raise RecordingError(str(reply.error))
        self._next_index = (max(reply.indices) + 1) if reply.indices else 0
        self._n_existing = len(reply.indices)
        self._created = not existed  # removed again at close when nothing was recorded into it
        self._rows_seen = 0  # samples handed to this file's episodes, written or not
        atexit.register(self.close)

    def counters(self) -> CounterSnapshot:
        """What the writer has done so far in this file (all episodes)."""
        return CounterSnapshot.of(self._counters)

    @property
    def episodes_before(self) -> int:
        """Episodes the file held when it was opened."""
        return self._n_existing

    def _get_reply(self, timeout: float) -> Reply:
        if self.writer == "process":
            if self._replies.poll(timeout):
                try:
                    reply: Reply = self._replies.recv()
                except EOFError:
                    raise queue.Empty from None
                return reply
            raise queue.Empty
        return self._outbox.get(timeout=timeout)

    def _reply(self, what: str) -> Reply:
        deadline = time.monotonic() + _REPLY_TIMEOUT
        while True:
            try:
                return self._get_reply(0.2)
            except queue.Empty:
                if not self._worker.is_alive():
                    raise RecordingError(f"{self.path}: the writer stopped unexpectedly ({what})") from None
                if time.monotonic() > deadline:
                    raise RecordingError(f"{self.path}: the writer did not answer in time ({what})") from None

    def begin_episode(self, attrs: dict[str, Any], extras: Sequence[str] | None = None) -> EpisodeRecorder:
        """Start the next episode (ep_NNNN) and return its listener.

        :param attrs: episode attributes (docs/data-format.md); `control_period` (s) is required, the others
            default.
        :param extras: names of the CycleSample.extras signals to record; None takes the keys of the first sample
            (the first max_extras of them).
        :returns: the EpisodeRecorder to call with each CycleSample, then to end().
        :raises RecordingError: the file is closed, the previous episode has not ended, too many extras, or an
            attribute that cannot be stored.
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
        self.handoff.send(Begin(name, encoded))
        rec = EpisodeRecorder(self, name, extras, self.counters())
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
            self.handoff.send(Close())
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
            if self._worker.is_alive():  # stuck past its timeout; it ignores SIGTERM (sink.process_main)
                self._worker.kill()
                self._worker.join()
            self._pipe.close()
            self._replies.close()

    def __enter__(self) -> RecordingFile:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class EpisodeRecorder:
    """The listener of one episode: call it with each CycleSample (in the control thread), then end() it."""

    def __init__(
        self, owner: RecordingFile, name: str, extras: Sequence[str] | None, counters0: CounterSnapshot
    ) -> None:
        self._owner = owner
        self._handoff = owner.handoff
        self.name = name
        self._rows = owner.block_rows
        self._keys: tuple[str, ...] | None = tuple(extras) if extras is not None else None
        self._buf: F64 | None = None
        self._arms: F64 | None = None
        self._i = 0
        self._counters0 = counters0
        self.ended = False
        self.samples_recorded = 0
        self.counts = _HandOffCounts()
        self.listener_time_max = 0.0
        if self._keys is not None:
            self._new_buffer()

    def _new_buffer(self) -> None:
        assert self._keys is not None
        self._buf = self._handoff.take_block(self._rows, COL_EXTRAS + len(self._keys))
        # (rows, 12, 6) view: one assignment copies all twelve arm vectors of a sample.
        self._arms = self._buf[:, COL_ARMS:COL_EXTRAS].reshape(self._rows, 12, N_JOINTS)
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
        buf[i, COL_T] = sample.t
        buf[i, COL_K] = sample.k
        arms[i] = (
            ms.theta, ms.dtheta, ms.tau, ms.tau_raw, m.cmd, m.tau_ref,
            ss.theta, ss.dtheta, ss.tau, ss.tau_raw, s.cmd, s.tau_ref,
        )  # fmt: skip
        if self._keys:
            ex = sample.extras
            for j, key in enumerate(self._keys):
                buf[i, COL_EXTRAS + j] = ex.get(key, math.nan)
        self._i = i + 1
        self.samples_recorded += 1
        if self._i == self._rows:
            if self._handoff.put_block(Block(self.name, buf, self._keys), self.counts):
                self._new_buffer()
            else:
                self._i = 0  # dropped: this block was never queued, so it is refilled in place
        dt = time.perf_counter() - t0
        if dt > self.listener_time_max:
            self.listener_time_max = dt

    @property
    def dropped_samples(self) -> int:
        return self.counts.dropped_samples

    def stats(self) -> RecordingStats:
        now = self._owner.counters()
        c0 = self._counters0
        return RecordingStats(
            samples_recorded=self.samples_recorded,
            samples_written=int(now.samples_written - c0.samples_written),
            blocks_written=int(now.blocks_written - c0.blocks_written),
            max_queue_depth=self.counts.max_queue_depth,
            queue_full_events=self.counts.queue_full_events,
            dropped_blocks=self.counts.dropped_blocks,
            dropped_samples=self.counts.dropped_samples,
            write_time_total=float(now.write_time_total - c0.write_time_total),
            write_time_max=float(now.write_time_max),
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
        if self._buf is not None and self._keys is not None and self._i > 0:
            tail = self._buf[: self._i].copy()
            # The tail is not time-critical: wait as long as needed rather than drop it.
            self._handoff.send(Block(self.name, tail, self._keys))
        try:
            encoded, json_keys = schema.encode_attrs(attrs or {})
        except TypeError as exc:  # never lose the episode's end over a bad extra attribute
            encoded, json_keys = {"end_attrs_error": str(exc)}, []
        self._handoff.send(End(self.name, bool(completed), self.counts.dropped_samples, encoded, json_keys))
        reply = owner._reply(f"end {self.name}")
        stats = self.stats()
        error = None if isinstance(reply, Opened) else reply.error
        if not isinstance(reply, Ended) or error is not None:
            raise RecordingError(str(error))
        if self.counts.dropped_samples:
            raise RecordingError(
                f"{owner.path}: episode {self.name} lost {self.counts.dropped_samples} samples "
                f"({self.counts.dropped_blocks} blocks) because the writer fell behind; it is marked incomplete"
            )
        return stats
