"""Shared value types that cross layers: one arm's state, one control cycle's sample.

Every per-arm vector is a float64 numpy array of shape (6,), in SI units (rad, rad/s, Nm, s).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt

Vec6 = npt.NDArray[np.float64]
N_JOINTS = 6


def vec6(values: object = 0.0) -> Vec6:
    """A fresh float64 (6,) array; scalars broadcast, anything else must have 6 entries."""
    arr = np.array(values, dtype=np.float64)
    if arr.ndim == 0:
        arr = np.full(N_JOINTS, float(arr))
    if arr.shape != (N_JOINTS,):
        raise ValueError(f"expected 6 values, got shape {arr.shape}")
    return arr


@dataclass(slots=True)
class ArmState:
    """What one arm reports in one cycle.

    theta: joint angles (rad); dtheta: joint velocities (rad/s);
    tau_raw: the torque sensors' reading, gravity included (Nm);
    tau: the gravity-free torque (Nm), the torque the joint exerts on the outside world,
        so a push on the link along +theta reads negative;
    stamp: the arm's own time stamp of the reading (s).
    """

    theta: Vec6
    dtheta: Vec6
    tau: Vec6
    tau_raw: Vec6
    stamp: float = 0.0

    @staticmethod
    def zeros() -> ArmState:
        return ArmState(vec6(), vec6(), vec6(), vec6(), 0.0)

    def copy(self) -> ArmState:
        return ArmState(self.theta.copy(), self.dtheta.copy(), self.tau.copy(), self.tau_raw.copy(), self.stamp)


@dataclass(slots=True)
class ArmSample:
    """One arm's side of a control cycle: its state, what was commanded, and the torque reference."""

    state: ArmState
    cmd: Vec6  # the command sent this cycle (rad/s in velocity mode, rad in position mode, Nm in torque mode)
    tau_ref: Vec6  # torque reference from the bilateral law (Nm)


@dataclass(slots=True)
class CycleSample:
    """Everything the loop saw and did in one control cycle; what listeners (the recorder) receive."""

    k: int  # cycle index from the start of the run
    t: float  # loop time of the cycle (s), k * control_period in lock-step mode
    master: ArmSample
    slave: ArmSample
    extras: dict[str, float] = field(default_factory=dict)  # scalar task signals, e.g. contact force (N)
