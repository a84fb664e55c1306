"""The host's gravity model of a Gen2 j2n6s300: the torque gravity puts on each joint at a pose, tool included.

Over RS-485 the actuators report the torque sensors' reading with gravity in it, and the base that computes a
gravity-free torque is off, so the host subtracts its own model. This one is the arm's nominal rigid-body
description (Kinova's DH geometry and link masses, `drivers/sim/model.py`, one description for the simulator and
the host) with the tool the user mounts; the torque sensors' identified offsets and any error in the masses
remain in the gravity-free torque, as they would with the base's own model.
"""

from __future__ import annotations

from typing import Literal

import mujoco
import numpy as np

from kinova_bcil.drivers.sim.config import SimConfig
from kinova_bcil.drivers.sim.model import build_model
from kinova_bcil.types import N_JOINTS, Vec6


class ArmGravity:
    """Gravity torque (Nm, shape (6,)) of the arm at `theta` (rad) with its tool.

    :param tool: "none" (the bare hand) or "mop" (the slave's mop, of `mop_length`)
    :param mop_length: grasp point to pad tip (m)
    """

    def __init__(self, tool: Literal["none", "mop"] = "none", mop_length: float = 0.48) -> None:
        self.tool = tool
        self.mop_length = mop_length
        self._model, _ = build_model(SimConfig(tool=tool, mop_length=mop_length))
        self._data = mujoco.MjData(self._model)
        self._qpos = self._data.qpos
        self._bias = np.zeros(self._model.nv)

    def __reduce__(self) -> tuple[type[ArmGravity], tuple[str, float]]:
        # rebuilt from its settings in another process (an SDK arm's own): pickled, _qpos would be a copy, not a view
        return ArmGravity, (self.tool, self.mop_length)

    def __call__(self, theta: Vec6) -> Vec6:
        self._qpos[:N_JOINTS] = theta
        m, d = self._model, self._data
        # kinematics, centres of mass and RNE at zero velocity: gravity alone, a few us (docs/performance.md)
        mujoco.mj_kinematics(m, d)
        mujoco.mj_comPos(m, d)
        mujoco.mj_rne(m, d, 0, self._bias)
        return self._bias[:N_JOINTS].copy()
