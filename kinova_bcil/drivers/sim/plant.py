"""The MuJoCo plant of one simulated arm: its model and data, advanced one actuator tick at a time, and the model's
gravity torque at the present angles beside them."""

from __future__ import annotations

import mujoco
import numpy as np
import numpy.typing as npt

from kinova_bcil.drivers.sim.config import SimConfig
from kinova_bcil.drivers.sim.model import JOINT_NAMES, build_model
from kinova_bcil.types import N_JOINTS, Vec6

Vec3 = npt.NDArray[np.float64]


class Plant:
    """One arm's MuJoCo model and data, with views of the buffers the simulator reads and writes every tick.

    The views (MuJoCo never reallocates its buffers) pay the bindings' attribute look-up and row indexing once.
    """

    def __init__(self, cfg: SimConfig) -> None:
        self.model, arma = build_model(cfg)
        self.armature: Vec6 = np.asarray(arma, dtype=np.float64)  # reflected rotor inertia (kg m^2)
        self.data = mujoco.MjData(self.model)
        # Scratch data for the gravity model: always at zero velocity, so RNE there gives gravity alone.
        self._gdata = mujoco.MjData(self.model)
        self.substeps = cfg.tick_substeps  # physics steps an actuator tick
        m, d = self.model, self.data
        qadr = [m.jnt_qposadr[m.joint(n).id] for n in JOINT_NAMES]
        dadr = [m.jnt_dofadr[m.joint(n).id] for n in JOINT_NAMES]
        # The arm's joints come first in the tree, so their addresses are 0..5 and plain slices work.
        assert qadr == list(range(N_JOINTS)) and dadr == list(range(N_JOINTS))
        self.qpos: Vec6 = d.qpos[:N_JOINTS]  # joint angles (rad)
        self.qvel: Vec6 = d.qvel[:N_JOINTS]  # joint speeds (rad/s)
        self.ctrl: Vec6 = d.ctrl  # the drive torques held over a tick (Nm)
        self.friction: Vec6 = d.qfrc_applied[:N_JOINTS]  # the joints' friction held over a tick (Nm)
        self._all_qpos = d.qpos
        self._gqpos = self._gdata.qpos
        self._bias = np.zeros(m.nv)
        self.gravity: Vec6 = self._bias[:N_JOINTS]  # the model's gravity torque at the present angles (Nm)
        self.ee_site = m.site("ee").id
        self.hand_body = m.body("link_5").id
        self.ee_xpos: Vec3 = d.site_xpos[self.ee_site]
        self.ee_xmat = d.site_xmat[self.ee_site].reshape(3, 3)
        self.hand_xipos: Vec3 = d.xipos[self.hand_body]
        self.hand_xfrc = d.xfrc_applied[self.hand_body]

    def reset(self, theta: Vec6, time: float) -> None:
        """At rest at `theta` (rad) at `time` (s), everything derived from it up to date."""
        mujoco.mj_resetData(self.model, self.data)
        self.qpos[:] = theta
        self.data.time = time
        self.forward()

    def forward(self) -> None:
        """The derived quantities (kinematics, contacts, gravity torque) of the present state, time kept."""
        mujoco.mj_forward(self.model, self.data)
        self.update_gravity()

    def step(self) -> None:
        """One actuator tick of physics, with the drive torques, friction and applied forces in place."""
        mujoco.mj_step(self.model, self.data, self.substeps)
        self.update_gravity()

    def update_gravity(self) -> None:
        g = self._gdata
        self._gqpos[:] = self._all_qpos
        mujoco.mj_kinematics(self.model, g)
        mujoco.mj_comPos(self.model, g)
        mujoco.mj_rne(self.model, g, 0, self._bias)

    def ee_twist(self) -> tuple[Vec3, Vec3]:
        """(linear m/s, angular rad/s) velocity of the end-effector frame, world, from one evaluation."""
        res = np.zeros(6)
        mujoco.mj_objectVelocity(self.model, self.data, mujoco.mjtObj.mjOBJ_SITE, self.ee_site, res, 0)
        return res[3:], res[:3]

    def mass_matrix(self) -> npt.NDArray[np.float64]:
        """Joint-space mass matrix of the arm's joints at the present pose (6,6), armature included."""
        g = self._gdata
        g.qpos[:] = self.data.qpos
        mujoco.mj_forward(self.model, g)
        M = np.zeros((self.model.nv, self.model.nv))
        mujoco.mj_fullM(self.model, g, M)
        return M[:N_JOINTS, :N_JOINTS].copy()
