"""What the SDK layer costs a cycle: one arm read and commanded through KinovaGen2 on kinova-sim, through
KinovaGen2 on kinova-usb (the fake SDK: ctypes, batching, RS-485 structs, the bridge back into the same simulated
bus), and through the high-level API face (the fake's getters and trajectory points), in the same run.

The fake's bridge is Python, so the figures bound the binding's own cost from above; a real arm adds its USB time.

    python benchmarks/bench_sdk.py [--cycles N] [--repeat N]
"""

from __future__ import annotations

import argparse
import tempfile
import time

import numpy as np

from kinova_bcil.config import TransportConfig, default_arm, default_loop
from kinova_bcil.drivers.arms import make_arm
from kinova_bcil.drivers.kinova_sdk.fake import build, fake_sdk
from kinova_bcil.drivers.sim import registry
from kinova_bcil.drivers.sim.config import SimConfig


def cycle_times(t: TransportConfig, n: int) -> np.ndarray:
    registry.create("bench", SimConfig(tool="none"))
    a = make_arm(t, default_arm(), default_loop())
    a.connect()
    a.enable("velocity")
    out = np.empty(n)
    cmd = np.full(6, 0.01)
    try:
        for k in range(n):
            t0 = time.perf_counter()
            a.read()
            a.command(cmd)
            out[k] = time.perf_counter() - t0
    finally:
        a.close()
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--cycles", type=int, default=3000)
    ap.add_argument("--repeat", type=int, default=3)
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


if __name__ == "__main__":
    main()
