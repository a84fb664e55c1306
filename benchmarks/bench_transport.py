"""One arm's full cycle through the transport, and the physics step alone, in the same run.

A cycle = state request, six JOINT_STATE replies decoded, the six velocity commands encoded and sent (one group
frame on CAN FD, six frames on classic CAN). "Excluding the physics step" is measured by running the same cycle
against a simulated arm whose step() is a no-op.

    python benchmarks/bench_transport.py [--cycles N]
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from kinova_bcil.config import TransportConfig
from kinova_bcil.drivers.kinova_gen2 import KinovaGen2
from kinova_bcil.drivers.sim import registry
from kinova_bcil.drivers.sim.config import SimConfig


def _stats(x: np.ndarray) -> tuple[float, float]:
    return float(np.median(x) * 1e6), float(np.percentile(x, 99) * 1e6)


def cycle_times(n: int, physics: bool, fd: bool = True) -> np.ndarray:
    name = f"bench-{physics}-{fd}"
    arm = registry.create(name, SimConfig(tool="mop"))
    if not physics:
        arm.step = lambda: None  # type: ignore[method-assign]
    drv = KinovaGen2(TransportConfig(channel=name, fd=fd))
    out = np.empty(n)
    cmd = np.zeros(6)
    with drv:
        drv.enable()
        for i in range(n + 200):
            t0 = time.perf_counter()
            s = drv.read()
            cmd[:] = 0.01 * np.sin(s.theta)
            drv.command(cmd)
            if i >= 200:
                out[i - 200] = time.perf_counter() - t0
    registry.release(name)
    return out


def physics_times(n: int) -> np.ndarray:
    arm = registry.create("bench-physics", SimConfig(tool="mop"))
    arm.set_mode("velocity")
    out = np.empty(n)
    for i in range(n):
        arm.set_velocity_commands(np.zeros(6))
        t0 = time.perf_counter()
        arm.step()
        out[i] = time.perf_counter() - t0
    registry.release("bench-physics")
    return out


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--cycles", type=int, default=20000)
    n = ap.parse_args().cycles
    rows = []
    transport_fd = cycle_times(n, physics=False, fd=True)
    transport_classic = cycle_times(n, physics=False, fd=False)
    phys = physics_times(n)
    full = cycle_times(n, physics=True, fd=True)
    for name, x in [
        ("transport cycle, CAN FD (no physics)", transport_fd),
        ("transport cycle, classic CAN (no physics)", transport_classic),
        ("physics step alone (2 substeps)", phys),
        ("full cycle, CAN FD, with physics", full),
    ]:
        med, p99 = _stats(x)
        rows.append((name, med, p99))
    w = max(len(r[0]) for r in rows)
    print(f"{'one arm, lock-step':<{w}}  median us    p99 us")
    for name, med, p99 in rows:
        print(f"{name:<{w}}  {med:9.1f}  {p99:8.1f}")
    print(f"ratio full cycle / physics step (median): {np.median(full) / np.median(phys):.2f}")
    print("target: transport cycle median <= 100 us")


if __name__ == "__main__":
    main()
