"""Step and ramp responses of the simulated Gen2 actuators, for docs/actuators.md.

    python scripts/actuator_response.py [--save FILE] [--against FILE]

Runs one bare arm (no tool) from the home pose: a velocity ramp of joints 1 and 4 (0.3 and 0.5 rad/s for 0.3 s, then
0) through the velocity servo and through the position loop fed with the host-integrated target (target += v T),
and position steps of joint 5 (0.8 mrad) and joint 1 (10 mrad). `--save` keeps the trajectories as JSON;
`--against` compares this code's with a file saved by another checkout (e.g. main's), in one table.
"""

from __future__ import annotations

import argparse
import json

import numpy as np

from kinova_bcil.drivers.sim.arm import SimArm
from kinova_bcil.drivers.sim.config import SimConfig


def ramp(mode: str) -> list[list[float]]:
    a = SimArm(SimConfig(tool="none"))
    a.set_mode(mode)
    q0 = a.qpos
    target = q0.copy()
    out = []
    for k in range(600):
        v = np.zeros(6)
        v[1], v[4] = (0.3, 0.5) if k < 300 else (0.0, 0.0)
        if mode == "velocity":
            a.set_velocity_commands(v)
        else:
            target = target + v * a.period
            for j in range(6):
                a.set_position_command(j, target[j])
        a.step()
        out.append((a.qpos - q0).tolist())
    return out


def step(j: int, size: float) -> dict[str, float]:
    a = SimArm(SimConfig(tool="none"))
    a.set_mode("position")
    q0 = a.qpos
    for i in range(6):
        a.set_position_command(i, q0[i] + (size if i == j else 0.0))
    y = []
    for _ in range(400):
        a.step()
        y.append(a.qpos[j] - q0[j])
    r = np.array(y) / size
    t90 = (int(np.argmax(r >= 0.9)) + 1) * a.period if (r >= 0.9).any() else float("nan")
    return {"overshoot_pct": float(100 * (r.max() - 1)), "t90_ms": 1e3 * t90, "at_400ms": float(r[-1])}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--save")
    ap.add_argument("--against")
    a = ap.parse_args()
    res = {"ramp_velocity": ramp("velocity"), "ramp_position": ramp("position"),
           "step_j5": step(5, 0.0008), "step_j1": step(1, 0.01)}
    if a.save:
        with open(a.save, "w") as f:
            json.dump(res, f)
    for k in ("step_j5", "step_j1"):
        s = res[k]
        print(f"{k}: overshoot {s['overshoot_pct']:.1f} %, t90 {s['t90_ms']:.0f} ms, at 400 ms {s['at_400ms']:.4f}")
    d = np.abs(np.array(res["ramp_velocity"]) - np.array(res["ramp_position"])).max()
    print(f"ramp: velocity servo vs position loop with the integrated target, max |d theta| {d:.2e} rad")
    if a.against:
        with open(a.against) as f:
            other = json.load(f)
        for k in ("step_j5", "step_j1"):
            s = other[k]
            print(f"other {k}: overshoot {s['overshoot_pct']:.1f} %, t90 {s['t90_ms']:.0f} ms, "
                  f"at 400 ms {s['at_400ms']:.4f}")
        d = np.abs(np.array(other["ramp_velocity"]) - np.array(res["ramp_position"])).max()
        print(f"ramp: other's velocity servo vs this position loop, max |d theta| {d:.2e} rad")


if __name__ == "__main__":
    main()
