"""The fixed-rate runner: read every arm, compute, command every arm, hand the sample to listeners.

It knows arms only through `ArmLike` (read, command, stop) and the control law only through `Cycle`, so the same
runner serves teleoperation (master + slave), autonomous play (slave + network), identification (one arm) and any
other pairing. Safety lives here as much as in the driver:

- a missed reply (ReplyTimeout) or a refused reading (ReadingRefused: a value outside the physical range) is ridden
  through for at most `max_missed_cycles` consecutive cycles by holding the last command (zero commanded
  acceleration) on every arm and reusing the last state; one more stops all arms. Every arm is read every cycle,
  even after another one missed, so each meets (and counts) its own faults and a lock-step world keeps one clock;
- a transport failure (TransportError: bus-off, a dead adapter) stops all arms at once: an arm the host cannot
  reach can be neither held nor stopped by the host, and its own watchdog brakes it;
- a cycle that starts more than `max_missed_cycles` periods after its deadline (real-time mode) stops all arms;
- any exception, Ctrl-C, or the end of the run stops every arm before `run` returns or raises.
"""

from __future__ import annotations

import math
import sys
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from kinova_bcil.config import LoopConfig
from kinova_bcil.drivers.kinova_gen2 import ReadingRefused
from kinova_bcil.errors import ReplyTimeout, SafetyError
from kinova_bcil.runtime.clock import CycleStats, Tick, make_clock
from kinova_bcil.types import ArmState, CycleSample, Vec6


class ArmLike(Protocol):
    @property
    def name(self) -> str: ...

    def read(self) -> ArmState: ...

    def command(self, cmd: Vec6) -> Vec6: ...

    def stop(self) -> None: ...


class Cycle(Protocol):
    def reset(self, states: Sequence[ArmState]) -> None: ...

    def compute(self, tick: Tick, states: Sequence[ArmState]) -> list[Vec6]:
        """Commands for each arm, in the order of the runner's arms."""
        ...

    def sample(self, tick: Tick, states: Sequence[ArmState], sent: Sequence[Vec6]) -> CycleSample: ...


Listener = Callable[[CycleSample], None]


@dataclass(slots=True)
class RunResult:
    cycles: int
    completed: bool
    reason: str
    stats: dict[str, float]
    missed: int = 0  # cycles with a missed reply or a refused reading, ridden through
    extras: dict[str, float] = field(default_factory=dict)
    faults: dict[str, int] = field(default_factory=dict)  # Runner.fault_counts() at the end of the run


class Runner:
    def __init__(
        self,
        arms: Sequence[ArmLike],
        cycle: Cycle,
        loop: LoopConfig,
        realtime: bool = False,
        listeners: Sequence[Listener] = (),
    ) -> None:
        self.arms = list(arms)
        self.cycle = cycle
        self.loop = loop
        self.clock = make_clock(loop.control_period, realtime)
        self.listeners = list(listeners)
        self.stats = CycleStats()
        self.stop_event = threading.Event()
        self.missed = 0  # cycles held (a miss or a refusal on any arm)
        self.refused = 0  # of those, cycles with a refused reading
        self.max_consecutive = 0
        self._last_states: list[ArmState] = []
        self._last_cmds: list[Vec6] = []

    def request_stop(self) -> None:
        self.stop_event.set()

    def fault_counts(self) -> dict[str, int]:
        """The runner's counters and every arm's own (arms that offer `fault_counts()`), keyed "arm<i>.<name>"."""
        out = {"missed_cycles": self.missed, "refused_cycles": self.refused,
               "max_consecutive_missed": self.max_consecutive}
        for i, a in enumerate(self.arms):
            fc = getattr(a, "fault_counts", None)
            if callable(fc):
                out.update({f"arm{i}.{k}": int(v) for k, v in fc().items()})
        for listener in self.listeners:  # a guard listener's own counts (tasks.session.ForceGuard)
            fc = getattr(listener, "fault_counts", None)
            if callable(fc):
                out.update({k: int(v) for k, v in fc().items()})
        return out

    def run(self, duration: float | None = None, max_cycles: int | None = None) -> RunResult:
        """Run until `duration` (s of loop time), `max_cycles`, or request_stop(); always stops every arm."""
        T = self.loop.control_period
        n_max = max_cycles if max_cycles is not None else (round(duration / T) if duration is not None else None)
        old_switch = sys.getswitchinterval()
        if self.clock.realtime:
            # a writer thread holding the GIL for the default 5 ms would wreck a 1 kHz loop
            sys.setswitchinterval(2e-4)
        wall0 = time.perf_counter()
        reason = "duration reached"
        completed = False
        try:
            states = [a.read() for a in self.arms]
            self.cycle.reset(states)
            self._last_states = states
            self._last_cmds = [np.zeros(6) for _ in self.arms]
            self.clock.start()
            consecutive = 0
            late_limit = (self.loop.max_missed_cycles + 1) * T
            k = 0
            while n_max is None or k < n_max:
                if self.stop_event.is_set():
                    reason = "stopped by request"
                    break
                tick = self.clock.next()
                t0 = time.perf_counter()
                if tick.lateness > late_limit:
                    raise SafetyError(
                        f"missed the control deadline by {tick.lateness * 1e3:.1f} ms at t={tick.t:.3f} s"
                    )
                states = []
                fault: SafetyError | ReplyTimeout | None = None
                for a in self.arms:
                    try:
                        states.append(a.read())
                    except (ReplyTimeout, ReadingRefused) as e:  # zero-cost try on the healthy path (3.11)
                        fault = fault or e
                if fault is not None:
                    consecutive += 1
                    self.missed += 1
                    if isinstance(fault, ReadingRefused):
                        self.refused += 1
                    self.max_consecutive = max(self.max_consecutive, consecutive)
                    if consecutive > self.loop.max_missed_cycles:
                        raise SafetyError(
                            f"{fault} ({consecutive} cycles in a row, bound {self.loop.max_missed_cycles}): "
                            "stopping all arms"
                        ) from None
                    for a, c in zip(self.arms, self._last_cmds, strict=True):
                        a.command(c)  # hold: zero commanded acceleration, and keep the arm's watchdog fed
                    sample = self.cycle.sample(tick, self._last_states, self._last_cmds)
                    sample.extras["stale"] = 1.0
                    for listener in self.listeners:
                        listener(sample)
                    self.stats.add(time.perf_counter() - t0, tick.lateness)
                    k += 1
                    continue
                consecutive = 0
                cmds = self.cycle.compute(tick, states)
                for c in cmds:
                    # a sum is finite exactly when every term is (barring an overflow past 1e308, refused too)
                    if not math.isfinite(sum(c.tolist())):
                        raise SafetyError(f"the controller produced a non-finite command at t={tick.t:.3f} s")
                sent = [a.command(c) for a, c in zip(self.arms, cmds, strict=True)]
                self._last_states = states
                self._last_cmds = sent
                if self.listeners:
                    sample = self.cycle.sample(tick, states, sent)
                    sample.extras["stale"] = 0.0
                    for listener in self.listeners:
                        listener(sample)
                self.stats.add(time.perf_counter() - t0, tick.lateness)
                k += 1
            else:
                completed = True
            if self.stop_event.is_set() and not completed:
                reason = "stopped by request"
        finally:
            for a in self.arms:
                a.stop()
            sys.setswitchinterval(old_switch)
            self.stats.wall = time.perf_counter() - wall0
            self.stats.overruns = self.clock.overruns
        return RunResult(self.stats.n, completed, reason, self.stats.summary(T), self.missed,
                         faults=self.fault_counts())
