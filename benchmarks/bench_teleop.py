"""Teleoperation throughput and real-time pacing, with the bare physics in the same run as the baseline.

    python benchmarks/bench_teleop.py [--seconds S] [--realtime-seconds R]

1. Lock-step: two simulated arms through the CAN transport with the operator and the mopping world, as a multiple
   of real time, beside the bare physics stepping rate of the same two arms (no transport, no control).
2. Real-time mode at 1 ms: period error (start lateness) median and p99, overruns per minute.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from kinova_bcil.config import TransportConfig, default_arm, default_loop, paper_calibration, paper_gains
from kinova_bcil.drivers.sim import registry
from kinova_bcil.drivers.sim.config import SimConfig
from kinova_bcil.tasks.mopping import build_world
from kinova_bcil.tasks.operator import OperatorConfig
from kinova_bcil.tasks.session import ControlSetup, run_teleop


def bare_physics(seconds: float) -> float:
    """Control periods per wall second of two arms stepped directly."""
    a = registry.create("bare-m", SimConfig(tool="none"))
    b = registry.create("bare-s", SimConfig(tool="mop"))
    for arm in (a, b):
        arm.set_mode("velocity")
    n = round(seconds / a.period)
    z = np.zeros(6)
    t0 = time.perf_counter()
    for _ in range(n):
        a.set_velocity_commands(z)
        b.set_velocity_commands(z)
        a.step()
        b.step()
    wall = time.perf_counter() - t0
    registry.clear()
    return n / wall


def teleop(seconds: float, realtime: bool) -> dict[str, float]:
    setup = ControlSetup(paper_gains(), paper_calibration(), default_loop(), default_arm())
    w = build_world(0.50, OperatorConfig())
    try:
        r = run_teleop(TransportConfig(channel="master"), TransportConfig(channel="slave"), setup, seconds,
                       realtime=realtime, extras=w.extras)
    finally:
        w.release()
    return r.stats


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seconds", type=float, default=20.0, help="simulated seconds of lock-step teleoperation")
    ap.add_argument("--realtime-seconds", type=float, default=20.0, help="wall seconds of real-time teleoperation")
    a = ap.parse_args()
    phys = bare_physics(a.seconds)
    lock = teleop(a.seconds, realtime=False)
    rt = teleop(a.realtime_seconds, realtime=True)
    print(f"{'measure':<52} {'value':>10}")
    print(f"{'bare physics, two arms (control periods per s)':<52} {phys:10.0f}")
    print(f"{'bare physics as a multiple of real time':<52} {phys / 1000:10.1f}")
    print(f"{'lock-step teleop, two arms (x real time)':<52} {lock['realtime_factor']:10.1f}")
    print(f"{'lock-step cycle work median (us)':<52} {lock['work_median_us']:10.1f}")
    print(f"{'lock-step cycle work p99 (us)':<52} {lock['work_p99_us']:10.1f}")
    print(f"{'ratio bare physics / lock-step teleop':<52} {phys / 1000 / lock['realtime_factor']:10.2f}")
    print(f"{'real-time 1 ms: period error median (us)':<52} {rt['period_error_median_us']:10.1f}")
    print(f"{'real-time 1 ms: period error p99 (us)':<52} {rt['period_error_p99_us']:10.1f}")
    print(f"{'real-time 1 ms: overruns per minute':<52} {rt['overruns_per_min']:10.1f}")
    print(f"{'real-time 1 ms: cycle work p99 (us)':<52} {rt['work_p99_us']:10.1f}")
    print("targets: lock-step >= 10x real time (20x wanted); real-time period error p99 < 100 us")


if __name__ == "__main__":
    main()
