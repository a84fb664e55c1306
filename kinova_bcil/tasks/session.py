"""Sessions: open the arms, run a cycle on the runner, and always leave the arms stopped.

These are the functions the CLI commands call (teleop, record, play); they take configs and transports and know
nothing of the simulator. A simulated world, if any, is built beforehand by `tasks.mopping`.
"""

from __future__ import annotations

import contextlib
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass

import numpy as np

from kinova_bcil.config import ArmConfig, CalibrationConfig, GainsConfig, LoopConfig, TransportConfig
from kinova_bcil.control.bilateral import BilateralController
from kinova_bcil.drivers.arms import Arm, make_arms
from kinova_bcil.runtime.loop import Listener, Runner, RunResult
from kinova_bcil.tasks.cycles import ExtrasFn, PlayCycle, Predictor, TeleopCycle
from kinova_bcil.types import CycleSample


@dataclass(slots=True)
class ControlSetup:
    gains: GainsConfig
    calibration: CalibrationConfig
    loop: LoopConfig
    arm: ArmConfig

    def controller(self) -> BilateralController:
        return BilateralController(self.gains, self.calibration, self.loop.control_period)


@contextlib.contextmanager
def open_arms(transports: Sequence[TransportConfig], setup: ControlSetup) -> Iterator[list[Arm]]:
    """Connect and enable every arm; on the way out (normal, exception, Ctrl-C) stop and close each one."""
    arms: list[Arm] = []
    try:
        arms.extend(make_arms(transports, setup.arm, setup.loop, setup.gains.mode))
        for a in arms:
            a.connect()
        for a in arms:
            a.enable(setup.gains.mode)
        yield arms
    finally:
        for a in arms:
            a.close()


class StatusLine:
    """A listener that calls `emit(text)` about every `every` seconds of loop time: rate, position error, force sum."""

    def __init__(self, emit: Callable[[str], None], every: float = 1.0, period: float = 0.001) -> None:
        self.emit = emit
        self.every_k = max(1, round(every / period))
        self._wall0 = time.perf_counter()
        self._k0 = 0

    def __call__(self, s: CycleSample) -> None:
        if s.k % self.every_k or s.k == 0:
            return
        now = time.perf_counter()
        rate = (s.k - self._k0) / max(now - self._wall0, 1e-9)
        self._wall0, self._k0 = now, s.k
        err = float(np.max(np.abs(s.master.state.theta - s.slave.state.theta)))
        fsum = float(np.max(np.abs(s.master.state.tau + s.slave.state.tau)))
        contact = s.extras.get("pad_force", float("nan"))
        self.emit(
            f"t={s.t:7.2f} s  rate={rate / 1000:6.2f} kHz  |theta_m-theta_s|max={err:.4f} rad  "
            f"|tau_m+tau_s|max={fsum:6.2f} Nm  pad force={contact:5.1f} N"
        )


def run_teleop(
    master: TransportConfig,
    slave: TransportConfig,
    setup: ControlSetup,
    duration: float,
    realtime: bool = False,
    listeners: Sequence[Listener] = (),
    extras: ExtrasFn | None = None,
    on_runner: Callable[[Runner], None] | None = None,
) -> RunResult:
    with open_arms([master, slave], setup) as arms:
        cycle = TeleopCycle(setup.controller(), extras)
        runner = Runner(arms, cycle, setup.loop, realtime=realtime, listeners=listeners)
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
) -> RunResult:
    arm = setup.arm
    limits = (
        arm.arr("joint_lower"),
        arm.arr("joint_upper"),
        arm.arr("velocity_limit"),
        arm.arr("torque_limit"),
    )
    with open_arms([slave], setup) as arms:
        cycle = PlayCycle(
            setup.controller(), setup.loop.decimation, predictor=predictor, replay=replay, limits=limits, extras=extras,
            blend_in=blend_in,
        )
        runner = Runner(arms, cycle, setup.loop, realtime=realtime, listeners=listeners)
        if on_runner:
            on_runner(runner)
        return runner.run(duration)


def format_faults(faults: dict[str, int]) -> str:
    """One line of the run's non-zero fault counters (RunResult.faults), for a summary; "no faults" when clean.

    Names are the runner's (missed_cycles, refused_cycles, max_consecutive_missed) and each arm's driver counters
    prefixed arm0 / arm1 (master, slave in teleoperation); docs/safety.md says what each one means."""
    shown = [f"{k}={v}" for k, v in sorted(faults.items()) if v and k not in ("arm0.clamped", "arm1.clamped")]
    return "faults: " + (", ".join(shown) if shown else "none")
