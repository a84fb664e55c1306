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

import contextlib
import gc
import math
import sys
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from kinova_bcil.config import LoopConfig
from kinova_bcil.errors import ReadingRefused, ReplyTimeout, SafetyError
from kinova_bcil.runtime import rt as rt_settings
from kinova_bcil.runtime.clock import CycleStats, RealtimeClock, Tick, make_clock
from kinova_bcil.types import ArmState, CycleSample, Vec6


class ArmLike(Protocol):
    """What the runner needs of an arm (KinovaGen2, the SDK arm, a test double): opened and enabled already."""

    @property
    def name(self) -> str:
        """The arm's name in messages (its channel)."""
        ...

    def read(self) -> ArmState:
        """This cycle's state: theta (rad), dtheta (rad/s), tau and tau_raw (Nm), each (6,), and the time (s).

        :raises ReplyTimeout: a reply did not come in time (the runner rides it through, bounded).
        :raises ReadingRefused: a value is outside the physical range (ridden through like a missed reply).
        :raises TransportError: the bus failed (the runner stops every arm).
        """
        ...

    def command(self, cmd: Vec6) -> Vec6:
        """Send one command, shape (6,), in the arm's mode's unit (rad/s, rad or Nm).

        :returns: what was really sent after the arm's own clamping, shape (6,).
        :raises SafetyError: the command is refused (non-finite, or the arm is not enabled).
        """
        ...

    def stop(self) -> None:
        """Bring the arm to rest and hold it. Never raises: it runs in every exit path."""
        ...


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
    refused_predictions: int = 0  # network outputs the play cycle refused (tasks.session.run_play fills it)
    realtime: str = ""  # what the real-time settings obtained, one line (rt.Applied.line); "" without them


class Runner:
    """The fixed-rate loop over a set of arms and one control law (the module doc lists its safety rules).

    :param arms: the arms, opened and enabled; the cycle's commands come in this order.
    :param cycle: the control law: `reset` once, then `compute` each cycle, and `sample` for the listeners.
    :param loop: control period (s) and `max_missed_cycles`, the consecutive faults ridden through.
    :param realtime: pace to the wall clock (real arms); False steps as fast as possible (the lock-step simulator).
    :param listeners: called with each cycle's CycleSample, in the control thread (a recorder, a monitor).
    :param rt: the control thread's real-time settings in real-time mode (SCHED_FIFO, core, locked memory, GC);
        None takes `runtime.rt.current()` (the CLI's options). Applied from inside `run`'s thread, so only to it.
    """

    def __init__(
        self,
        arms: Sequence[ArmLike],
        cycle: Cycle,
        loop: LoopConfig,
        realtime: bool = False,
        listeners: Sequence[Listener] = (),
        rt: rt_settings.RtSettings | None = None,
    ) -> None:
        self.arms = list(arms)
        self.rt = rt if rt is not None else rt_settings.current()
        self.rt_applied: rt_settings.Applied | None = None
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
        """Run until `duration` (s of loop time), `max_cycles`, or request_stop(); always stops every arm.

        :param duration: run length (s of loop time); None with no `max_cycles` runs until request_stop().
        :param max_cycles: run length in cycles; takes precedence over `duration`.
        :returns: the RunResult: cycles run, whether the run completed, why it ended, the cycle statistics (each
            key names its unit: work_median_us, wall_s) and the fault counters.
        :raises SafetyError: more consecutive faults than `max_missed_cycles`, a missed deadline (realtime), or a
            non-finite command; every arm is stopped first.
        :raises TransportError: the bus failed; every arm is stopped first.
        :raises RealtimeError: a real-time setting was refused and the settings are `required`; before any cycle.
        """
        T = self.loop.control_period
        n_max = max_cycles if max_cycles is not None else (round(duration / T) if duration is not None else None)
        old_switch = sys.getswitchinterval()
        if self.clock.realtime:
            # a writer thread holding the GIL for the default 5 ms would wreck a 1 kHz loop
            sys.setswitchinterval(2e-4)
        wall0 = time.perf_counter()
        reason = "duration reached"
        completed = False
        scope = contextlib.ExitStack()
        young_gc = False
        try:
            if self.clock.realtime and self.rt.any:
                applied = scope.enter_context(rt_settings.ControlThread(self.rt))
                self.rt_applied = applied
                young_gc = applied.gc_out
                wall0 = time.perf_counter()  # locking the memory is set-up, not the run's time
            if isinstance(self.clock, RealtimeClock):
                self.clock.sleep_to_deadline(self.rt_applied is not None and self.rt_applied.fifo)
            gc_threshold = gc.get_threshold()[0]
            if n_max is not None:
                self.stats.reserve(self.stats.n + n_max)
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
                    if young_gc:
                        self._collect_in_slack(gc_threshold)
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
                if young_gc:
                    self._collect_in_slack(gc_threshold)
            else:
                completed = True
            if self.stop_event.is_set() and not completed:
                reason = "stopped by request"
        finally:
            for a in self.arms:
                a.stop()
            scope.close()  # the thread's policy, core and the GC as they were, once the arms are stopped
            sys.setswitchinterval(old_switch)
            self.stats.wall = time.perf_counter() - wall0
            self.stats.overruns = self.clock.overruns
        return RunResult(self.stats.n, completed, reason, self.stats.summary(T), self.missed,
                         faults=self.fault_counts(), realtime=self.rt_applied.line() if self.rt_applied else "")

    def _collect_in_slack(self, threshold: int) -> None:
        """With the automatic GC off: the young generation, once it is due and half a period is left to spare."""
        if gc.get_count()[0] >= threshold and isinstance(self.clock, RealtimeClock) \
                and self.clock.slack() > 0.5 * self.loop.control_period:
            gc.collect(0)
            self.stats.gc_collections += 1
