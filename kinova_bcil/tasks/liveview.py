"""A live view of a run in rerun: both arms' joints and torques, the pad force and the arms' poses.

`LiveView` is a listener that costs the control loop one copy of a few (6,) arrays every `every` cycles: the copy
goes into a bounded buffer and a thread of its own turns batches of them into rerun columns (`send_columns`), sent
to a spawned viewer (`--view`) or saved to an .rrd file (`--view-save`) for `rerun FILE.rrd` later. A full buffer
drops the oldest snapshot and counts it, never blocks the loop. benchmarks/bench_view.py measures the cycle's cost.

Works the same with real arms: it sees only the loop's samples; the poses come from the arm's DH kinematics.
"""

from __future__ import annotations

import collections
import contextlib
import os
import sys
import tempfile
import threading
from pathlib import Path
from typing import Any

import numpy as np

from kinova_bcil.drivers.model import forward_kinematics
from kinova_bcil.errors import BcilError
from kinova_bcil.types import CycleSample

ARMS = ("master", "slave")
FIELDS = ("theta", "dtheta", "tau")
UNITS = {"theta": "rad", "dtheta": "rad/s", "tau": "Nm"}
POSE_EVERY = 5  # snapshots per pose drawn: the joint chain needs fewer updates than the plots
BATCH = 64  # snapshots per send_columns call


class ViewError(BcilError):
    """The live view cannot be started."""


def _rerun() -> Any:
    try:
        import rerun as rr
    except ImportError:
        raise ViewError("the live view needs rerun: pip install 'kinova-bcil[view]'") from None
    return rr


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def _beside(target: Path) -> Path:
    """An empty temporary file in `target`'s folder, named after it (hidden, .tmp.rrd)."""
    fd, tmp = tempfile.mkstemp(prefix=f".{target.name}.", suffix=".tmp.rrd", dir=target.parent if str(target.parent)
                               else ".")
    os.close(fd)
    return Path(tmp)


class LiveView:
    """Streams a run's samples to rerun, off the control loop's thread.

    :param period: the control period (s).
    :param rate: snapshots per second of loop time (1/s); at most 1 / period.
    :param spawn: start a rerun viewer and stream to it.
    :param save: write the stream to this .rrd file instead (or as well).
    :param capacity: snapshots the buffer holds before the oldest is dropped.
    :raises ViewError: rerun not installed, or neither spawn nor save asked for.
    """

    def __init__(self, period: float, rate: float = 100.0, spawn: bool = False, save: Path | None = None,
                 capacity: int = 20_000, app_id: str = "kinova-bcil") -> None:
        if not spawn and save is None:
            raise ViewError("the live view needs a viewer (--view) or a file (--view-save FILE.rrd)")
        rr = _rerun()
        if spawn and sys.platform.startswith("linux") and not (os.environ.get("DISPLAY")
                                                               or os.environ.get("WAYLAND_DISPLAY")):
            # the viewer is a desktop program: started here it would die at once and the stream would wait on it
            raise ViewError("no display for the rerun viewer here (DISPLAY is not set): use --view-save FILE.rrd "
                            "and open it with `rerun FILE.rrd` where there is one")
        self._rr = rr
        self.every = max(1, round(1.0 / (rate * period)))
        self._buf: collections.deque[tuple[Any, ...]] = collections.deque(maxlen=capacity)
        self.dropped = 0
        self.sent = 0
        self._wake = threading.Event()
        self._done = threading.Event()
        self._error: BaseException | None = None
        self.rec = rr.RecordingStream(app_id)
        # the stream goes to a file beside `save`, renamed onto it by close(): an earlier .rrd there is replaced
        # only by a finished one, and a run killed midway leaves no half-written file under the name
        self._save = Path(save) if save is not None else None
        self._tmp: Path | None = None
        try:
            if self._save is not None:
                self._tmp = _beside(self._save)
                self.rec.save(self._tmp)
            if spawn:
                self.rec.spawn(connect=True)
        except Exception as e:
            self._discard()
            raise ViewError(f"the live view could not start: {str(e).splitlines()[0] if str(e) else e}") from None
        self._thread = threading.Thread(target=self._run, name="live-view", daemon=True)
        self._thread.start()

    def _discard(self) -> None:
        if self._tmp is not None:
            with contextlib.suppress(OSError):
                self._tmp.unlink()

    def __call__(self, s: CycleSample) -> None:
        if s.k % self.every:
            return
        m, sl = s.master.state, s.slave.state
        if len(self._buf) == self._buf.maxlen:
            self.dropped += 1
        # np.array copies: the loop may reuse its arrays in the next cycle
        self._buf.append((s.t, np.array(m.theta), np.array(m.dtheta), np.array(m.tau), np.array(sl.theta),
                          np.array(sl.dtheta), np.array(sl.tau), s.extras.get("pad_force", np.nan)))
        if len(self._buf) >= BATCH:
            self._wake.set()

    def _run(self) -> None:
        try:
            while not self._done.is_set():
                self._wake.wait(0.1)
                self._wake.clear()
                self._drain()
            self._drain()
        except BaseException as e:  # reported by close()
            self._error = e

    def _drain(self) -> None:
        rr, rec = self._rr, self.rec
        while self._buf:
            batch = [self._buf.popleft() for _ in range(min(BATCH, len(self._buf)))]
            cols = list(zip(*batch, strict=True))
            t = np.asarray(cols[0], dtype=np.float64)
            times = [rr.TimeColumn("loop", duration=t)]
            for a, arm in enumerate(ARMS):
                for f, fld in enumerate(FIELDS):
                    values = np.stack(cols[1 + 3 * a + f])
                    rec.send_columns(f"{arm}/{fld}", indexes=times,
                                     columns=rr.Scalars.columns(scalars=values).partition([6] * len(t)))
            rec.send_columns("slave/pad_force", indexes=times,
                             columns=rr.Scalars.columns(scalars=np.asarray(cols[7], dtype=np.float64)))
            for i in range(0, len(batch), POSE_EVERY):
                rec.set_time("loop", duration=float(t[i]))
                for a, arm in enumerate(ARMS):
                    chain = np.array([T[:3, 3] for T in forward_kinematics(batch[i][1 + 3 * a])])
                    rec.log(f"pose/{arm}", rr.LineStrips3D([chain], colors=[(80, 160, 255) if a else (255, 160, 60)]))
            self.sent += len(batch)

    def close(self) -> dict[str, int]:
        """Send what is buffered and close the stream; returns counts (sent, dropped). Raises ViewError when the
        sending thread failed."""
        self._done.set()
        self._wake.set()
        self._thread.join()
        try:
            self.rec.flush()
            self.rec.disconnect()
        except Exception as e:  # a viewer closed (or never opened) mid-run: the stream has nowhere to go
            self._error = self._error or e
        if self._save is not None and self._tmp is not None:
            try:  # what was streamed is kept even when the view failed midway: the run's record up to then
                os.chmod(self._tmp, 0o666 & ~_umask())  # mkstemp's 0600 is for the half-written file only
                os.replace(self._tmp, self._save)
            except OSError as e:
                self._discard()
                self._error = self._error or e
        if self._error is not None:
            raise ViewError(f"the live view failed: {type(self._error).__name__}: {self._error}")
        return {"sent": self.sent, "dropped": self.dropped}

