"""What the SDK layer costs a cycle: one arm read and commanded through KinovaGen2 on kinova-sim, through
KinovaGen2 on kinova-usb (the fake SDK: ctypes, batching, RS-485 structs, the bridge back into the same simulated
bus), and through the high-level API face (the fake's getters and trajectory points), in the same run.

The fake's bridge is Python, so the figures bound the binding's own cost from above; a real arm adds its USB time.

With --timing, a second table: each SDK path under the fake's Gen2 timing model (fake/timing.py: the USB calls'
latency, the base's 10 ms tick, RS-485's reply delay) against the same path without latency in the same run: the
cycle's median, p99 and max, the ratio of the medians, the shortest period the p99 fits (a multiple of the base's
10 ms tick for the API: its points must come at 100 Hz or a divisor of it; 1 ms steps for RS-485), and whether the
project's loop config holds it (the cycle's p99 within its period, and a paced run of it without a missed deadline).

    python benchmarks/bench_sdk.py [--cycles N] [--repeat N] [--timing [--timed-cycles N]]
"""

from __future__ import annotations

import argparse
import math
import tempfile
import time

import numpy as np

from kinova_bcil.config import LoopConfig, TransportConfig, default_arm, default_loop, default_path, load_yaml
from kinova_bcil.drivers.arms import make_arm
from kinova_bcil.drivers.kinova_sdk.api_arm import default_calls_per_cycle
from kinova_bcil.drivers.kinova_sdk.fake import FakeKinova, build, fake_sdk
from kinova_bcil.drivers.kinova_sdk.fake.timing import gen2
from kinova_bcil.drivers.sim import registry
from kinova_bcil.drivers.sim.config import SimConfig
from kinova_bcil.errors import BcilError, ReplyTimeout

MISSED: dict[str, int] = {}  # replies that did not come within the loop's reply_timeout, by interface


def cycle_times(t: TransportConfig, n: int, loop: LoopConfig | None = None, sim: SimConfig | None = None,
                fk: FakeKinova | None = None) -> np.ndarray:
    """s each of `n` cycles (read, command) took; with `fk`, a second row: the USB time the timing model drew."""
    registry.create("bench", sim or SimConfig(tool="none"))
    a = make_arm(t, default_arm(), loop or default_loop())
    a.connect()
    a.enable("velocity")
    out = np.empty((2, n))
    cmd = np.full(6, 0.01)
    try:
        for k in range(n):
            b0 = fk.blocked if fk is not None else 0.0
            t0 = time.perf_counter()
            try:
                a.read()
            except ReplyTimeout:
                MISSED[t.interface] = MISSED.get(t.interface, 0) + 1  # the runner would hold this cycle
            a.command(cmd)
            out[0, k] = time.perf_counter() - t0
            out[1, k] = (fk.blocked if fk is not None else 0.0) - b0
    finally:
        a.close()
    return out if fk is not None else out[0]


def paced_run(t: TransportConfig, loop: LoopConfig, sim: SimConfig, duration: float) -> str:
    """A paced (real-time) Runner of `duration` s jogging a joint slowly: its overruns and rate, or why it
    stopped."""
    from kinova_bcil.runtime.loop import Runner
    from kinova_bcil.tasks.hw import JogCycle

    registry.create("bench", sim)
    a = make_arm(t, default_arm(), loop)
    a.connect()
    a.enable("velocity")
    try:
        t0 = time.perf_counter()
        r = Runner([a], JogCycle(5, math.radians(0.5), 0.05), loop, realtime=True).run(duration=duration)
        wall = time.perf_counter() - t0
        if not r.completed:
            return r.reason
        return f"{r.stats.get('overruns', 0):.0f} of {r.cycles} late, {r.cycles / wall:.0f} Hz"
    except BcilError as e:
        return str(e).split(";")[0][:60]
    finally:
        a.close()


def _fits(p99: float, step: float) -> float:
    return math.ceil(p99 / step - 1e-9) * step


def timing_table(fk: FakeKinova, d: str, n: int) -> None:
    api_loop = load_yaml(default_path("loop_api_10ms.yaml"), LoopConfig)
    rs_loop = load_yaml(default_path("loop_rs485_4ms.yaml"), LoopConfig)
    api_sim = SimConfig(tool="none", control_period=0.01, substeps=20)
    rs_sim = SimConfig(tool="none", control_period=0.004, substeps=8)
    rows: list[list[str]] = []
    paths: list[tuple[str, TransportConfig, LoopConfig, SimConfig, float]] = []
    for calls in (2, 3, 4):
        tag = " (default)" if calls == default_calls_per_cycle(api_loop.control_period) else ""
        paths.append((f"kinova-api, {calls} getters{tag}", TransportConfig(
            interface="kinova-api", channel="BENCH", kwargs={"sdk_dir": d, "calls_per_cycle": calls}),
            api_loop, api_sim, 0.01))
    paths.append(("kinova-usb (RS-485)", TransportConfig(interface="kinova-usb", channel="BENCH",
                                                         kwargs={"sdk_dir": d, "confirm_rs485": True}),
                  rs_loop, rs_sim, 0.001))
    for name, t, loop, sim, step in paths:
        fk.reset()
        fk.add_device("BENCH", "bench")
        base = cycle_times(t, n, loop, sim) * 1e3
        fk.reset()
        fk.set_timing(gen2())
        fk.add_device("BENCH", "bench")
        MISSED.clear()
        x, usb = cycle_times(t, n, loop, sim, fk) * 1e3
        missed = sum(MISSED.values())
        fk.reset()
        fk.set_timing(gen2())
        fk.add_device("BENCH", "bench")
        paced = paced_run(t, loop, sim, 2.0)
        p99 = float(np.percentile(x, 99))
        rows.append([name, f"{np.median(base):.3f}", f"{np.median(x):.2f}", f"{p99:.2f}", f"{x.max():.2f}",
                     f"{np.median(x) / np.median(base):.0f}", f"{usb.mean():.2f} / {np.percentile(usb, 99):.2f}",
                     str(missed), f"{_fits(p99, step * 1e3):g}", f"{loop.control_period * 1e3:g}", paced])
    print()
    print(f"under the Gen2 timing model (fake/timing.py defaults), {n} cycles a path; ms")
    hdr = ["path", "no-latency median", "timed median", "timed p99", "timed max", "x no-latency",
           "USB a cycle (model): mean / p99", "replies late", "p99 fits", "config period",
           "paced 2 s at the config's period"]
    print("| " + " | ".join(hdr) + " |")
    print("|" + " --- |" * len(hdr))
    for r in rows:
        print("| " + " | ".join(r) + " |")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--cycles", type=int, default=3000)
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--timing", action="store_true", help="also the table under the Gen2 timing model")
    ap.add_argument("--timed-cycles", type=int, default=300)
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as d:
        fk = fake_sdk(build(d))
        fk.add_device("BENCH", "bench")
        paths = {
            "kinova-sim": TransportConfig(channel="bench"),
            "kinova-usb (fake SDK)": TransportConfig(interface="kinova-usb", channel="BENCH",
                                                     kwargs={"sdk_dir": d, "confirm_rs485": True}),
            "kinova-api (fake SDK)": TransportConfig(interface="kinova-api", channel="BENCH", kwargs={"sdk_dir": d}),
        }
        best: dict[str, float] = {}
        for _ in range(args.repeat):  # interleaved, best of N: other tenants only ever slow a run
            for name, t in paths.items():
                med = float(np.median(cycle_times(t, args.cycles))) * 1e6
                fk.power_cycle(0)  # RS-485 mode holds until a power cycle, and the API needs the base back
                best[name] = min(best.get(name, med), med)
        fk.reset()
        base = best["kinova-sim"]
        print(f"{'path':<24}{'median us/cycle (best of ' + str(args.repeat) + ')':>34}{'x kinova-sim':>14}")
        for name, v in best.items():
            print(f"{name:<24}{v:>34.1f}{v / base:>14.2f}")
        if args.timing:
            timing_table(fk, d, args.timed_cycles)
        fk.reset()


if __name__ == "__main__":
    main()
