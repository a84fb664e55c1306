"""The one clock that owns time: lock-step (as fast as the host goes, time = k T) or paced to the wall clock.

Real-time pacing sleeps until shortly before the deadline and spins the rest, because `time.sleep` alone wakes
late by a tenth of the period and more (docs/performance.md, "Small choices"); under SCHED_FIFO (runtime/rt.py) it
sleeps to the deadline instead. A cycle that starts after the next
deadline is an overrun: counted, and the schedule is re-anchored rather than burst through to catch up (bursting
would send commands faster than the arm's servo period).
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

_SPIN = 0.0009  # s of busy-waiting before each deadline: covers sleep's lateness on a VM (docs/performance.md)


@dataclass(slots=True)
class Tick:
    k: int
    t: float  # loop time (s)
    lateness: float  # wall-clock delay of the cycle start after its deadline (s); 0 in lock-step


class LockstepClock:
    realtime = False

    def __init__(self, period: float) -> None:
        self.period = period
        self.k = -1
        self.overruns = 0

    def start(self) -> None:
        self.k = -1

    def next(self) -> Tick:
        self.k += 1
        return Tick(self.k, self.k * self.period, 0.0)


class RealtimeClock:
    """Paced to the wall clock. Normal scheduling: sleep, then spin the last `_SPIN`. Under SCHED_FIFO
    (`sleep_to_deadline`): sleep to the deadline, no spin. A spinning real-time thread is throttled by the kernel
    (sched_rt_runtime_us: a 150 ms stall a second), and a SCHED_FIFO thread wakes ~20 us late (p99 ~40 us on the
    2-core VM; clock_nanosleep on an absolute deadline through ctypes measured the same as time.sleep, which is
    clock_nanosleep since Python 3.11)."""

    realtime = True

    def __init__(self, period: float) -> None:
        self.period = period
        self.k = -1
        self.overruns = 0
        self._t0 = 0.0
        self._next = 0.0
        self._spin = _SPIN

    def sleep_to_deadline(self, on: bool) -> None:
        """Pace by sleeping to the deadline (True: under SCHED_FIFO) or by sleeping and spinning (False)."""
        self._spin = 0.0 if on else _SPIN

    def slack(self) -> float:
        """s left until the next cycle's deadline (negative when it has passed)."""
        return self._next - time.perf_counter()

    def start(self) -> None:
        self.k = -1
        self._t0 = time.perf_counter()
        self._next = self._t0

    def next(self) -> Tick:
        self.k += 1
        deadline = self._next
        spin = self._spin
        now = time.perf_counter()
        if deadline - now > spin:
            time.sleep(deadline - now - spin)
        while True:
            now = time.perf_counter()
            if now >= deadline:
                break
        lateness = now - deadline
        if lateness > self.period:
            self.overruns += 1
            self._next = now + self.period  # re-anchor
        else:
            self._next = deadline + self.period
        return Tick(self.k, now - self._t0, lateness)


def make_clock(period: float, realtime: bool) -> LockstepClock | RealtimeClock:
    return RealtimeClock(period) if realtime else LockstepClock(period)


class CycleStats:
    """Per-cycle timings in preallocated arrays (growing by doubling), summarised at the end."""

    def __init__(self, capacity: int = 65536) -> None:
        self.work = np.zeros(capacity)  # s from cycle start to commands sent and listeners done
        self.lateness = np.zeros(capacity)  # s of start delay after the deadline (real-time mode)
        self.n = 0
        self.overruns = 0
        self.wall = 0.0
        self.gc_collections = 0  # young-generation collections the runner ran in a cycle's slack

    def reserve(self, n: int) -> None:
        """Room for `n` cycles now, so that a known-length run never grows the arrays inside a cycle."""
        if n > len(self.work):
            self.work = np.concatenate([self.work, np.zeros(n - len(self.work))])
            self.lateness = np.concatenate([self.lateness, np.zeros(n - len(self.lateness))])

    def add(self, work: float, lateness: float) -> None:
        if self.n == len(self.work):
            self.work = np.concatenate([self.work, np.zeros(len(self.work))])
            self.lateness = np.concatenate([self.lateness, np.zeros(len(self.lateness))])
        self.work[self.n] = work
        self.lateness[self.n] = lateness
        self.n += 1

    def summary(self, period: float) -> dict[str, float]:
        w = self.work[: self.n]
        late = self.lateness[: self.n]
        if self.n == 0:
            return {"cycles": 0}
        sim_time = self.n * period
        return {
            "cycles": float(self.n),
            "work_median_us": float(np.median(w) * 1e6),
            "work_p99_us": float(np.percentile(w, 99) * 1e6),
            "work_max_us": float(w.max() * 1e6),
            "period_error_median_us": float(np.median(late) * 1e6),
            "period_error_p99_us": float(np.percentile(late, 99) * 1e6),
            "period_error_max_us": float(late.max() * 1e6),
            "overruns": float(self.overruns),
            "overruns_per_min": float(self.overruns / max(sim_time, 1e-9) * 60.0),
            "gc_collections": float(self.gc_collections),
            "wall_s": self.wall,
            "realtime_factor": float(sim_time / self.wall) if self.wall > 0 else float("nan"),
        }
