"""Sessions: open the arms, run a cycle on the runner, and always leave the arms stopped.

The runs a Rig (`tasks.rig`) makes of its arms (teleop, play); they take configs and transports and know nothing
of the simulator. The Rig builds the simulated world, if any, and the gravity models of its arms.
"""

from __future__ import annotations

import collections
import contextlib
import sys
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass

import numpy as np

from kinova_bcil.config import (
    ArmConfig,
    CalibrationConfig,
    GainsConfig,
    LoopConfig,
    TransportConfig,
    default_arm,
    default_loop,
    paper_gains,
)
from kinova_bcil.control.bilateral import BilateralController
from kinova_bcil.drivers.arms import Arm, make_arms
from kinova_bcil.drivers.gravity import ArmGravity
from kinova_bcil.drivers.kinova_gen2 import GravityModel
from kinova_bcil.errors import SafetyError
from kinova_bcil.runtime.loop import Listener, Runner, RunResult
from kinova_bcil.tasks.cycles import (
    ExtrasFn,
    PlayCycle,
    PredictionTrack,
    Predictor,
    SharedCycle,
    ShareSchedule,
    TeleopCycle,
)
from kinova_bcil.tasks.metrics import SAFE_FORCE
from kinova_bcil.types import CycleSample


@dataclass(slots=True)
class ControlSetup:
    gains: GainsConfig
    calibration: CalibrationConfig
    loop: LoopConfig
    arm: ArmConfig
    # the host's gravity model of each arm with its tool, by channel; None: every arm's the bare arm's. A Rig
    # (tasks.rig) sets it from its own transports; a mapping that misses an arm's channel is refused (make_arms)
    gravity: dict[str, GravityModel] | None = None

    @classmethod
    def demo(cls, calibration: CalibrationConfig) -> ControlSetup:
        """The demo's setup with this calibration: Table II's gains, the default loop (1 ms) and arm limits."""
        return cls(paper_gains(), calibration, default_loop(), default_arm())

    def controller(self) -> BilateralController:
        return BilateralController(self.gains, self.calibration, self.loop.control_period)


@contextlib.contextmanager
def open_arms(transports: Sequence[TransportConfig], setup: ControlSetup) -> Iterator[list[Arm]]:
    """Connect and enable every arm; on the way out (normal, exception, Ctrl-C) stop and close each one."""
    arms: list[Arm] = []
    try:
        arms.extend(make_arms(transports, setup.arm, setup.loop, setup.gains.mode, gravity=setup.gravity))
        for a in arms:
            a.connect()
        for a in arms:
            a.enable(setup.gains.mode)
        yield arms
    finally:
        for a in arms:
            a.close()


def host_gravity(slave_channel: str, mop_length: float, master_channel: str | None = None,
                 calibration: CalibrationConfig | None = None) -> dict[str, GravityModel]:
    """The gravity models the host subtracts from the actuators' torque: the slave holds a mop of `mop_length` (m),
    the master's hand is bare; both arms' links as `calibration`'s identified gravity (nominal without one). For
    ControlSetup.gravity."""
    out: dict[str, GravityModel] = {slave_channel: ArmGravity.from_calibration(calibration, "mop", mop_length)}
    if master_channel is not None:
        out[master_channel] = ArmGravity.from_calibration(calibration, "none")
    return out


class _Printer:
    """The one thread (normal priority, daemon) that prints the status lines handed to it: a terminal that stops
    reading (Ctrl-S, a full pipe) then blocks this thread, never the control loop, which only appends to a deque."""

    _lock = threading.Lock()
    _instance: _Printer | None = None

    def __init__(self) -> None:
        self.lines: collections.deque[tuple[Callable[[str], None], str]] = collections.deque(maxlen=64)
        self.wake = threading.Event()
        threading.Thread(target=self._run, name="bcil-status-line", daemon=True).start()

    @classmethod
    def get(cls) -> _Printer:
        with cls._lock:
            if cls._instance is None:
                cls._instance = cls()
            return cls._instance

    def put(self, emit: Callable[[str], None], text: str) -> None:
        self.lines.append((emit, text))
        self.wake.set()

    def _run(self) -> None:
        while True:
            self.wake.wait()
            self.wake.clear()
            while self.lines:
                emit, text = self.lines.popleft()
                with contextlib.suppress(Exception):  # a closed stderr ends the status, not the run
                    emit(text)


class StatusLine:
    """A listener that calls `emit(text)` about every `every` seconds of loop time: rate, position error, force sum.

    `emit` runs in a printing thread of its own (started with the first StatusLine, before the loop's real-time
    policy), so a slow or stopped terminal never holds up a cycle."""

    def __init__(self, emit: Callable[[str], None], every: float = 1.0, period: float = 0.001) -> None:
        self.emit = emit
        self.every_k = max(1, round(every / period))
        self._wall0 = time.perf_counter()
        self._k0 = 0
        self._printer = _Printer.get()

    def __call__(self, s: CycleSample) -> None:
        if s.k % self.every_k or s.k == 0:
            return
        now = time.perf_counter()
        rate = (s.k - self._k0) / max(now - self._wall0, 1e-9)
        self._wall0, self._k0 = now, s.k
        err = float(np.max(np.abs(s.master.state.theta - s.slave.state.theta)))
        fsum = float(np.max(np.abs(s.master.state.tau + s.slave.state.tau)))
        contact = s.extras.get("pad_force", float("nan"))
        self._printer.put(self.emit, f"t={s.t:7.2f} s  rate={rate / 1000:6.2f} kHz  |theta_m-theta_s|max={err:.4f} "
                          f"rad  |tau_m+tau_s|max={fsum:6.2f} Nm  pad force={contact:5.1f} N")


# N: above SAFE_FORCE (tasks.metrics, 60 N) every excursion is warned of and counted; above STOP_FORCE the run stops
STOP_FORCE = 2.0 * SAFE_FORCE


class ForceGuard:
    """A listener on the pad's normal force (the world's `pad_force` extra, N), the same in teleop, record and play.

    Above SAFE_FORCE: one warning line per excursion (`emit`) and counts (`fault_counts`: excess_force_events,
    excess_force_samples, excess_force_peak_N, in the run's faults and a recorded episode's). Above STOP_FORCE:
    SafetyError, which stops every arm. Without a `pad_force` signal (real arms carry no pad sensor) it does nothing.
    """

    def __init__(self, emit: Callable[[str], None] | None = None) -> None:
        self.emit = emit or (lambda text: print(text, file=sys.stderr))
        self.events = 0
        self.samples = 0
        self.peak = 0.0
        self._above = False

    def __call__(self, s: CycleSample) -> None:
        f = s.extras.get("pad_force")
        if f is None:
            return
        if f > STOP_FORCE:
            raise SafetyError(f"pad force {f:.0f} N at t={s.t:.3f} s, above the stop force {STOP_FORCE:.0f} N: "
                              "stopping all arms")
        if f > SAFE_FORCE:
            self.samples += 1
            self.peak = max(self.peak, f)
            if not self._above:
                self.events += 1
                # the excess in hundredths: a force of 60.04 N read "60.0 N above the safe 60 N"
                self.emit(f"warning: t={s.t:.2f} s: pad force {f:.1f} N, {f - SAFE_FORCE:.2f} N above the safe "
                          f"{SAFE_FORCE:.0f} N (the run stops at {STOP_FORCE:.0f} N)")
        self._above = f > SAFE_FORCE

    def fault_counts(self) -> dict[str, int]:
        return {"excess_force_events": self.events, "excess_force_samples": self.samples,
                "excess_force_peak_N": round(self.peak)}


def arm_limits(arm: ArmConfig) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(joint lower rad, joint upper rad, velocity limit rad/s, torque limit Nm): what a prediction is checked by."""
    return arm.arr("joint_lower"), arm.arr("joint_upper"), arm.arr("velocity_limit"), arm.arr("torque_limit")


def run_teleop(
    master: TransportConfig,
    slave: TransportConfig,
    setup: ControlSetup,
    duration: float,
    realtime: bool = False,
    listeners: Sequence[Listener] = (),
    extras: ExtrasFn | None = None,
    on_runner: Callable[[Runner], None] | None = None,
    shared: tuple[Predictor, float | ShareSchedule] | None = None,
) -> RunResult:
    """Teleoperate the slave from the master for `duration` s; the arms are stopped however the run ends.

    :param shared: (policy, share): the slave's law follows (1 - share) master + share policy prediction, the
        operator still on the master (`SharedCycle`, DAgger's mixed policy), share constant or a `ShareSchedule`
        over the run; None: plain teleoperation.
    :returns: the runner's result.
    :raises SafetyError: a bound was crossed (the arms are stopped first)."""
    with open_arms([master, slave], setup) as arms:
        if shared is None:
            cycle = TeleopCycle(setup.controller(), extras)
        else:
            track = PredictionTrack(setup.loop.decimation, predictor=shared[0], limits=arm_limits(setup.arm))
            cycle = SharedCycle(setup.controller(), track, shared[1], extras)
        runner = Runner(arms, cycle, setup.loop, realtime=realtime, listeners=[ForceGuard(), *listeners])
        if on_runner:
            on_runner(runner)
        return runner.run(duration)


def run_play(
    slave: TransportConfig,
    setup: ControlSetup,
    duration: float,
    predictor: Predictor | None = None,
    replay: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None,
    realtime: bool = False,
    listeners: Sequence[Listener] = (),
    extras: ExtrasFn | None = None,
    on_runner: Callable[[Runner], None] | None = None,
    blend_in: float = 0.0,
    force_channel: bool = True,
) -> RunResult:
    with open_arms([slave], setup) as arms:
        cycle = PlayCycle(
            setup.controller(), setup.loop.decimation, predictor=predictor, replay=replay,
            limits=arm_limits(setup.arm), extras=extras,
            blend_in=blend_in, force_channel=force_channel,
        )
        runner = Runner(arms, cycle, setup.loop, realtime=realtime, listeners=[ForceGuard(), *listeners])
        if on_runner:
            on_runner(runner)
        result = runner.run(duration)
        result.refused_predictions = cycle.refused
        return result


def format_faults(faults: dict[str, int]) -> str:
    """One line of the run's non-zero fault counters (RunResult.faults), for a summary; "no faults" when clean.

    Names are the runner's (missed_cycles, refused_cycles, max_consecutive_missed) and each arm's driver counters
    prefixed arm0 / arm1 (master, slave in teleoperation); docs/safety.md says what each one means."""
    quiet = ("arm0.clamped", "arm1.clamped", "excess_force_peak_N")
    shown = [f"{k}={v}" for k, v in sorted(faults.items()) if v and k not in quiet]
    if faults.get("excess_force_events"):
        shown.append(f"excess_force_peak_N={faults['excess_force_peak_N']}")
    return "faults: " + (", ".join(shown) if shown else "none")
