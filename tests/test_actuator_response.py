"""The simulated Gen2 actuators' responses that docs/actuators.md gives (once scripts/actuator_response.py's figures):
the position loop fed the host-integrated target moves a joint as the velocity servo does, and position steps settle
on their target without a steady error."""

from __future__ import annotations

import numpy as np

from kinova_bcil.drivers.sim.arm import SimArm
from kinova_bcil.drivers.sim.config import SimConfig

RAMP = (0.3, 0.5)  # rad/s of joints 1 and 4 for 0.3 s, then 0


def ramp(mode: str) -> np.ndarray:
    """Joint angles from the start (rad), 0.6 s of a velocity ramp given to the servo or as an integrated target."""
    a = SimArm(SimConfig(tool="none"))
    a.set_mode(mode)
    q0 = a.qpos
    target = q0.copy()
    out = []
    for k in range(600):
        v = np.zeros(6)
        v[1], v[4] = RAMP if k < 300 else (0.0, 0.0)
        if mode == "velocity":
            a.set_velocity_commands(v)
        else:
            target = target + v * a.period  # target += v T, what the host integrates
            for j in range(6):
                a.set_position_command(j, target[j])
        a.step()
        out.append(a.qpos - q0)
    return np.array(out)


def step(j: int, size: float) -> np.ndarray:
    """Joint j's response to a position step of `size` rad, as a fraction of it, 0.4 s at the 1 ms period."""
    a = SimArm(SimConfig(tool="none"))
    a.set_mode("position")
    q0 = a.qpos
    for i in range(6):
        a.set_position_command(i, q0[i] + (size if i == j else 0.0))
    y = []
    for _ in range(400):
        a.step()
        y.append(a.qpos[j] - q0[j])
    return np.array(y) / size


def test_the_position_loop_on_the_integrated_target_moves_as_the_velocity_servo() -> None:
    servo, loop = ramp("velocity"), ramp("position")
    moved = RAMP[0] * 0.3  # rad joint 1 travels: 90 mrad
    assert abs(loop[-1, 1] - moved) < 0.01 * moved and abs(loop[-1, 4] - RAMP[1] * 0.3) < 0.01 * RAMP[1] * 0.3
    assert np.abs(servo - loop).max() < 2.5e-4  # rad; 0.12 mrad measured


def test_position_steps_settle_on_their_target() -> None:
    small, kick = step(5, 0.0008), step(1, 0.01)  # 0.8 mrad; 10 mrad, where the derivative's kick saturates
    for r in (small, kick):
        assert abs(r[-1] - 1.0) < 1e-3  # no steady error at 400 ms (integral action)
    assert small.max() - 1.0 < 0.10 and int(np.argmax(small >= 0.9)) < 40  # 7.4 % overshoot, t90 21 ms measured
    assert kick.max() - 1.0 < 0.01 and int(np.argmax(kick >= 0.9)) < 150  # no overshoot, t90 97 ms measured
