"""Teleoperation throughput and real-time pacing, with the bare physics in the same run as the baseline.

    python benchmarks/bench_teleop.py [--seconds S] [--realtime-seconds R] [--repeat N]

1. Lock-step: two simulated arms through the CAN transport with the operator and the mopping world, as a multiple
   of real time, beside the bare physics of the same run: the run's own calls on the two simulated arms (each
   period's step, with the operator's hand and the pad's contact, and each command as the bus applied it),
   recorded once and replayed on a fresh pair of arms, with no transport, driver or control law. The replay ends
   in the run's final state to the bit, which the bench checks. Each is run N times, interleaved, and the table
   gives the best and the median: on a shared VM other work only ever slows a run down.
2. What a lock-step cycle is made of: each part timed on its own in the same run (best of several repeats, so the
   sum comes out below the loop's mean, which also pays for cache misses and the operator's 5 ms tail).
3. Real-time mode at 1 ms: period error (start lateness) median and p99, overruns per minute. A run the runner
   stops (a VM stall past the deadline rule raises SafetyError) is reported with its reason, the cycle it stopped
   at and the statistics of the cycles before, after the lock-step table.
"""

from __future__ import annotations

import argparse
import time
import timeit
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from kinova_bcil.config import TransportConfig, default_arm, default_loop, paper_calibration, paper_gains
from kinova_bcil.drivers.kinova_gen2 import KinovaGen2
from kinova_bcil.drivers.sim import registry
from kinova_bcil.drivers.sim.arm import SimArm
from kinova_bcil.drivers.sim.config import SimConfig
from kinova_bcil.errors import SafetyError
from kinova_bcil.runtime.loop import Runner
from kinova_bcil.tasks.mopping import MoppingWorld, build_world
from kinova_bcil.tasks.operator import OperatorConfig
from kinova_bcil.tasks.session import ControlSetup, host_gravity, run_teleop

Call = tuple[Callable[..., object], tuple[object, ...]]


@dataclass
class WorldCalls:
    """A lock-step teleoperation run's calls on its two simulated arms, in order (arm, method, arguments), the
    arms' watchdog timeouts (set through a property by the mode change, so not among the calls) and their final
    joint angles."""

    calls: list[tuple[str, str, tuple[object, ...]]] = field(default_factory=list)
    watchdog: dict[str, float] = field(default_factory=dict)
    final: dict[str, np.ndarray] = field(default_factory=dict)


_RECORDED = ("set_mode", "set_position_command", "set_torque_command")


def _world_calls(seconds: float) -> WorldCalls:
    """The calls of a lock-step run of `teleop`. Recording costs a little, so this is a run of its own beside the
    timed ones."""
    rec = WorldCalls()
    arms: dict[str, SimArm] = {}

    def record(w: MoppingWorld) -> None:
        assert w.master is not None
        arms.update(master=w.master, slave=w.slave)
        for ch, arm in arms.items():
            for name in _RECORDED:
                method = getattr(arm, name)

                def logged(*args: object, _f: Callable[..., object] = method, _ch: str = ch, _n: str = name) -> object:
                    rec.calls.append((_ch, _n, args))
                    return _f(*args)

                setattr(arm, name, logged)
            step = arm.step

            def logged_step(_f: Callable[[], None] = step, _ch: str = ch, _arm: SimArm = arm) -> None:
                # the bus writes each 0x14's target straight into the actuators' list: the step carries them
                rec.calls.append((_ch, "step", (list(_arm.position_targets),)))
                _f()

            arm.step = logged_step  # type: ignore[method-assign]

    _, stop = teleop(seconds, realtime=False, on_world=record)
    if stop is not None:
        raise SystemExit(f"lock-step teleoperation {stop}")
    # the arms outlive the world's release from the registry
    rec.watchdog = {ch: arm.watchdog_timeout for ch, arm in arms.items()}
    rec.final = {ch: np.array(arm.qpos) for ch, arm in arms.items()}
    return rec


def bare_physics(rec: WorldCalls) -> tuple[float, bool]:
    """The run's own world (physics, servo, operator, contact) replayed from its recorded calls, as a multiple of
    real time, and whether the replay reproduced the run's final state to the bit."""
    w = build_world(0.50, OperatorConfig())
    try:
        assert w.master is not None
        arms = {"master": w.master, "slave": w.slave}
        for ch, arm in arms.items():
            arm.watchdog_timeout = rec.watchdog[ch]
        def stepper(arm: SimArm) -> Callable[[list[float]], None]:
            targets, step = arm.position_targets, arm.step

            def set_and_step(t: list[float]) -> None:
                targets[:] = t
                step()

            return set_and_step

        steppers = {ch: stepper(arm) for ch, arm in arms.items()}
        program: list[Call] = [(steppers[ch] if name == "step" else getattr(arms[ch], name), args)
                               for ch, name, args in rec.calls]
        periods = sum(1 for ch, name, _ in rec.calls if ch == "master" and name == "step")
        t0 = time.perf_counter()
        for fn, args in program:
            fn(*args)
        wall = time.perf_counter() - t0
        same = all(np.array_equal(np.array(arm.qpos), rec.final[ch]) for ch, arm in arms.items())
    finally:
        w.release()
    return periods * w.slave.period / wall, same


def _best_us(fn: Callable[[], object], n: int = 2000, repeat: int = 5) -> float:
    return min(timeit.repeat(fn, number=n, repeat=repeat)) / n * 1e6


def cycle_parts() -> list[tuple[str, float]]:
    """Microseconds per control period of each part of a two-arm lock-step cycle, timed alone."""
    parts: list[tuple[str, float]] = []
    w = build_world(0.50, OperatorConfig())
    try:
        for arm in (w.master, w.slave):
            assert arm is not None
            arm.set_mode("position")  # the actuators' loops, holding
        m, s = w.master, w.slave
        assert m is not None
        hooks = list(m._hooks)
        m._hooks.clear()
        parts.append(("physics + position loops, master (MuJoCo 2 substeps, gravity)", _best_us(m.step)))
        parts.append(("physics + position loops, slave (mop, desk)", _best_us(s.step)))
        op_hook = hooks[0]
        parts.append(("simulated operator, per period (updates every 5 ms)", _best_us(lambda: op_hook(m), 5000)))
        m._hooks.extend(hooks)
    finally:
        w.release()
    name = "parts-arm"
    arm = registry.create(name, SimConfig(tool="mop"))
    arm.step = lambda: None  # type: ignore[method-assign]
    drv = KinovaGen2(TransportConfig(channel=name))
    z = np.full(6, 0.01)
    with drv:
        drv.enable()
        drv.read()

        def command_read() -> None:
            drv.command(z)
            drv.read()

        parts.append(("driver command + read, transport only (6 x 0x14, 18 replies), x2 arms",
                      2 * _best_us(command_read)))
        parts.append(("  of which the host's gravity model, x2 arms", 2 * _best_us(lambda: drv.gravity(z))))
    registry.release(name)
    setup = ControlSetup(paper_gains(), paper_calibration(), default_loop(), default_arm())
    c = setup.controller()
    a = [np.random.default_rng(0).standard_normal(6) for _ in range(6)]
    c.reset(a[0], a[1], a[3], a[4])
    parts.append(("four-channel law + admittance, both arms", _best_us(lambda: c.step(*a))))
    return parts


def teleop(
    seconds: float, realtime: bool, on_world: Callable[[MoppingWorld], None] | None = None
) -> tuple[dict[str, float], str | None]:
    """The run's statistics, and None, or why and at which cycle the runner stopped it (then the statistics are
    those of the cycles before the stop). `on_world` sees the world before the run starts. The world's signal is
    the pad force alone, as `bcil teleop` asks for it: the force guard reads it every cycle."""
    setup = ControlSetup(paper_gains(), paper_calibration(), default_loop(), default_arm(),
                         host_gravity("slave", 0.50, "master"))
    w = build_world(0.50, OperatorConfig())
    if on_world is not None:
        on_world(w)
    runners: list[Runner] = []
    try:
        r = run_teleop(TransportConfig(channel="master"), TransportConfig(channel="slave"), setup, seconds,
                       realtime=realtime, extras=w.pad_force, on_runner=runners.append)
    except SafetyError as e:
        if not runners:
            raise
        done = runners[0].stats  # the runner closes its statistics (wall time, overruns) before it raises
        return done.summary(setup.loop.control_period), f"stopped after {done.n} cycles: {e}"
    finally:
        w.release()
    return r.stats, None


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seconds", type=float, default=20.0, help="simulated seconds of lock-step teleoperation")
    ap.add_argument("--realtime-seconds", type=float, default=20.0, help="wall seconds of real-time teleoperation")
    ap.add_argument("--repeat", type=int, default=3, help="lock-step runs (and replays), interleaved")
    a = ap.parse_args()
    rec = _world_calls(a.seconds)
    phys_runs: list[float] = []
    lock_runs: list[dict[str, float]] = []
    for _ in range(max(1, a.repeat)):
        phys, replayed = bare_physics(rec)
        if not replayed:
            raise SystemExit("the bare-physics replay did not reproduce the run's final state: it is not the run")
        lock, lock_stop = teleop(a.seconds, realtime=False)
        if lock_stop is not None:
            raise SystemExit(f"lock-step teleoperation {lock_stop}")
        phys_runs.append(phys)
        lock_runs.append(lock)
    factors = [r["realtime_factor"] for r in lock_runs]
    lock = lock_runs[int(np.argsort(factors)[len(factors) // 2])]  # the median run
    phys_best, phys_med = max(phys_runs), float(np.median(phys_runs))
    lock_best, lock_med = max(factors), float(np.median(factors))
    parts = cycle_parts()
    n = len(factors)
    print(f"{'measure (x real time: best / median of ' + str(n) + ')':<52} {'best':>8} {'median':>8}")
    print(f"{'bare physics: the run replayed, two arms':<52} {phys_best:8.1f} {phys_med:8.1f}")
    print(f"{'lock-step teleop, two arms through the transport':<52} {lock_best:8.1f} {lock_med:8.1f}")
    print(f"{'ratio bare physics / lock-step teleop':<52} {phys_best / lock_best:8.2f} {phys_med / lock_med:8.2f}")
    print(f"{'lock-step wall time per cycle, mean (us)':<52} {1e3 / lock_best:8.1f} {1e3 / lock_med:8.1f}")
    print(f"{'bare physics wall time per cycle (us)':<52} {1e3 / phys_best:8.1f} {1e3 / phys_med:8.1f}")
    print(f"{'lock-step cycle work median / p99 (us), median run':<52} {lock['work_median_us']:8.1f} "
          f"{lock['work_p99_us']:8.1f}")
    for name, us in parts:
        print(f"  {name:<62} {us:8.1f} us")
    total = sum(us for name, us in parts if not name.startswith("  "))
    print(f"  {'sum of the parts (the rest: runner, cache misses, tails)':<62} {total:8.1f} us", flush=True)
    rt, rt_stop = teleop(a.realtime_seconds, realtime=True)
    if rt_stop is not None:
        print(f"real-time 1 ms: {rt_stop}")
        print(f"{'real-time 1 ms: cycles before the stop':<52} {rt.get('cycles', 0.0):10.0f}")
    nan = float("nan")
    print(f"{'real-time 1 ms: period error median (us)':<52} {rt.get('period_error_median_us', nan):10.1f}")
    print(f"{'real-time 1 ms: period error p99 (us)':<52} {rt.get('period_error_p99_us', nan):10.1f}")
    print(f"{'real-time 1 ms: overruns per minute':<52} {rt.get('overruns_per_min', nan):10.1f}")
    print(f"{'real-time 1 ms: cycle work p99 (us)':<52} {rt.get('work_p99_us', nan):10.1f}")
    print("targets: lock-step >= 10x real time (20x wanted); real-time period error p99 < 100 us")


if __name__ == "__main__":
    main()
