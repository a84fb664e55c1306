"""What the live view (and the video) cost the control loop: the cycle's work p99 with and without, in one run.

    python benchmarks/bench_view.py [--seconds S] [--realtime-seconds R] [--repeat N]

Teleoperation of the mopping world at 1 ms, (1) lock-step, where the loop runs flat out and any work the view's
thread does competes with it for the GIL and the two cores, and (2) paced to the wall clock, the mode real arms
run in, where what matters is the period error and the overruns. The listener's own call is timed on the loop's
thread in the lock-step runs (GIL waits on the view's thread included): the cost the view adds to a cycle, which a
loaded machine's preemptions do not blur the way they blur a whole cycle's p99. Each condition runs N times,
interleaved with the baseline; the table gives medians and the ratio to the baseline of the same run. The live
view saves to an .rrd file in a temporary folder (a spawned viewer costs the loop the same: the view's thread
sends the stream either way).
"""

from __future__ import annotations

import argparse
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from kinova_bcil.config import TransportConfig, default_arm, default_loop, paper_calibration, paper_gains
from kinova_bcil.errors import SafetyError
from kinova_bcil.runtime.loop import Runner
from kinova_bcil.tasks.liveview import LiveView
from kinova_bcil.tasks.mopping import MoppingWorld, build_world
from kinova_bcil.tasks.operator import OperatorConfig
from kinova_bcil.tasks.session import ControlSetup, run_teleop
from kinova_bcil.tasks.video import VideoRecorder, gl_available

Make = Callable[[MoppingWorld, Path], Any]


def _run(seconds: float, realtime: bool, make: Make | None, folder: Path) -> tuple[dict[str, float], str]:
    setup = ControlSetup(paper_gains(), paper_calibration(), default_loop(), default_arm())
    w = build_world(0.50, OperatorConfig())
    extra = make(w, folder) if make else None
    note = ""
    runners: list[Runner] = []
    calls: list[float] = []

    def timed(sample: Any) -> None:  # the listener's own cost on the loop's thread, GIL waits included
        t0 = time.perf_counter()
        extra(sample)
        calls.append(time.perf_counter() - t0)

    try:
        stats = run_teleop(TransportConfig(channel="master"), TransportConfig(channel="slave"), setup, seconds,
                           realtime=realtime, listeners=[timed] if extra else [], extras=w.extras,
                           on_runner=runners.append).stats
    except SafetyError as e:
        if not runners:
            raise
        # a VM stall past the deadline rule stops the run: report the cycles before it, and say so
        stats = runners[0].stats.summary(setup.loop.control_period)
        note = f"stopped after {runners[0].stats.n} cycles ({e})"
    finally:
        w.release()
        if extra is not None:
            out = extra.close()
            note += f" dropped {out['dropped']}" if isinstance(out, dict) and out["dropped"] else ""
    if calls:
        stats = {**stats, "call_median_us": float(np.median(calls)) * 1e6,
                 "call_p99_us": float(np.percentile(calls, 99)) * 1e6}
    return stats, note


def _view(rate: float) -> Make:
    return lambda w, folder: LiveView(1e-3, rate=rate, save=folder / f"v{rate:g}.rrd")


def _video(w: MoppingWorld, folder: Path) -> VideoRecorder:
    return VideoRecorder(w.slave, folder / "v.mp4")


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seconds", type=float, default=10.0, help="simulated seconds of each lock-step run")
    ap.add_argument("--realtime-seconds", type=float, default=10.0, help="wall seconds of each real-time run")
    ap.add_argument("--repeat", type=int, default=3, help="runs of each condition, interleaved")
    a = ap.parse_args()
    conditions: list[tuple[str, Make | None, bool]] = [
        ("no view (baseline)", None, True),
        ("live view, 100 snapshots/s (default)", _view(100.0), True),
        ("live view, every cycle (1000/s)", _view(1000.0), True),
    ]
    if gl_available():
        conditions.append(("video, 30 fps 640x480 (lock-step only)", _video, False))
    rows: dict[str, dict[str, list[float]]] = {}
    notes: dict[str, str] = {}
    with tempfile.TemporaryDirectory() as tmp:
        for _ in range(max(1, a.repeat)):
            for name, make, rt in conditions:
                lock, note = _run(a.seconds, False, make, Path(tmp))
                if note:
                    notes[name] = f"lock-step: {note}"
                d = rows.setdefault(name, {})
                d.setdefault("lock_p99", []).append(lock["work_p99_us"])
                d.setdefault("lock_median", []).append(lock["work_median_us"])
                d.setdefault("lock_rtf", []).append(lock["realtime_factor"])
                d.setdefault("call_p50", []).append(lock.get("call_median_us", 0.0))
                d.setdefault("call_p99", []).append(lock.get("call_p99_us", 0.0))
                if rt:
                    real, note = _run(a.realtime_seconds, True, make, Path(tmp))
                    if note:
                        notes[name] = f"real time: {note}"
                    d.setdefault("rt_p99", []).append(real["work_p99_us"])
                    d.setdefault("rt_err_p99", []).append(real["period_error_p99_us"])
                    d.setdefault("rt_overruns", []).append(real["overruns_per_min"])

    def med(name: str, key: str) -> float:
        v = rows[name].get(key)
        return float(np.median(v)) if v else float("nan")

    base = conditions[0][0]
    n = max(1, a.repeat)
    print(f"teleoperation at 1 ms, medians of {n} interleaved runs; ratio = condition / baseline")
    head = (f"{'condition':<42} {'its call p50/p99 us':>19} {'lock work p50 us':>16} {'lock work p99 us':>16} "
            f"{'ratio':>6} {'x realtime':>10} "
            f"{'rt work p99 us':>14} {'ratio':>6} {'rt period err p99 us':>20} {'overruns/min':>12}")
    print(head)
    print("-" * len(head))
    for name, _, _ in conditions:
        r1 = med(name, "lock_p99") / med(base, "lock_p99")
        r2 = med(name, "rt_p99") / med(base, "rt_p99")
        calls = f"{med(name, 'call_p50'):.1f} / {med(name, 'call_p99'):.1f}"
        print(f"{name:<42} {calls:>19} {med(name, 'lock_median'):16.1f} {med(name, 'lock_p99'):16.1f} {r1:6.2f} "
              f"{med(name, 'lock_rtf'):10.2f} {med(name, 'rt_p99'):14.1f} {r2:6.2f} "
              f"{med(name, 'rt_err_p99'):20.1f} {med(name, 'rt_overruns'):12.1f}  {notes.get(name, '')}")
    if not gl_available():
        print("video: not measured, no offscreen OpenGL (EGL or OSMesa) on this machine")


if __name__ == "__main__":
    main()
