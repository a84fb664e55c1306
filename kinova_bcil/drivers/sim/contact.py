"""What touches a simulated arm's tool: the mop's pad on the desk (its contacts, their force and Jacobian, the
handle's length) and an external wrench at the grasp point (the simulated operator's hand, world scripts)."""

from __future__ import annotations

from typing import Any

import mujoco
import numpy as np
import numpy.typing as npt

from kinova_bcil.drivers.sim.config import SimConfig
from kinova_bcil.drivers.sim.model import handle_inertial, handle_span, pad_centre
from kinova_bcil.drivers.sim.plant import Plant, Vec3
from kinova_bcil.types import N_JOINTS

MOP_LENGTH_MIN, MOP_LENGTH_MAX = 0.3, 0.7
NO_MOP = "this arm has no mop (tool='none')"


class ToolContact:
    """The pad's contact with the desk and the wrench held at the grasp point, on one arm's plant."""

    def __init__(self, cfg: SimConfig, plant: Plant) -> None:
        self._cfg = cfg
        self._plant = plant
        m = plant.model
        self.has_mop = cfg.tool == "mop"
        self.pad_body = m.body("pad").id if self.has_mop else -1
        self._pad_geom = m.geom("pad").id if self.has_mop else -1
        self._desk_geom = m.geom("desk").id if self.has_mop else -1
        self._handle_body = m.body("mop").id if self.has_mop else -1
        self._handle_geom = m.geom("handle").id if self.has_mop else -1
        self._tip_site = m.site("pad_tip").id if self.has_mop else -1
        self.mop_length = cfg.mop_length if self.has_mop else 0.0  # grasp point to pad tip (m); 0 without a mop
        self._f6 = np.zeros(6)  # mj_contactForce's output, written whole each call
        self._fext = np.zeros(3)
        # the wrench as floats, for apply_wrench each tick
        self._fext_l: list[float] = [0.0] * 3
        self._ftorque_l: list[float] = [0.0] * 3
        self.wrench_on = False  # a non-zero wrench is held: apply_wrench before each tick's physics

    # --- the external wrench -------------------------------------------------------------------------
    def set_wrench(self, f_world: npt.ArrayLike, torque_world: npt.ArrayLike) -> None:
        """A force (N) at the grasp point and a torque (Nm) on the hand, world frame, held until changed."""
        f = np.asarray(f_world, dtype=np.float64).reshape(3)
        tq = np.asarray(torque_world, dtype=np.float64).reshape(3)
        self._fext[:] = f
        self._fext_l, self._ftorque_l = f.tolist(), tq.tolist()
        self.wrench_on = any(self._fext_l) or any(self._ftorque_l)
        if not self.wrench_on:
            self._plant.hand_xfrc[:] = 0.0

    def apply_wrench(self) -> None:
        """The held wrench onto the hand for the coming tick, at the grasp point where the hand is now."""
        p = self._plant
        # xfrc_applied acts at the body's centre of mass: add the moment that moves it to the grasp point.
        rx, ry, rz = (p.ee_xpos - p.hand_xipos).tolist()
        fx, fy, fz = self._fext_l
        tx, ty, tz = self._ftorque_l
        p.hand_xfrc[:] = (
            fx, fy, fz, tx + ry * fz - rz * fy, ty + rz * fx - rx * fz, tz + rx * fy - ry * fx
        )

    @property
    def external_force(self) -> Vec3:
        return self._fext.copy()

    # --- the mop -------------------------------------------------------------------------------------
    def set_mop_length(self, length: float) -> None:
        """Change the handle length live: the pad moves along the approach axis, the handle's mass spreads."""
        if not self.has_mop:
            raise RuntimeError(NO_MOP)
        L = float(length)
        c = self._cfg
        if not MOP_LENGTH_MIN <= L <= MOP_LENGTH_MAX or 2 * c.pad_size[2] >= L:
            raise ValueError(f"mop length {L} m outside [{MOP_LENGTH_MIN}, {MOP_LENGTH_MAX}] m")
        m = self._plant.model
        com, inertia = handle_inertial(c, L)
        h = handle_span(c, L)
        m.body_ipos[self._handle_body] = com
        m.body_inertia[self._handle_body] = inertia
        m.geom_size[self._handle_geom, 1] = h / 2
        m.geom_pos[self._handle_geom] = (0.0, 0.0, h / 2)
        m.geom_rbound[self._handle_geom] = h / 2 + c.handle_radius
        m.body_pos[self.pad_body] = (0.0, 0.0, pad_centre(c, L))
        # Derived constants (subtree masses, reference inverse weights) follow the new mass layout; a scratch
        # MjData keeps the running state untouched.
        mujoco.mj_setConst(m, mujoco.MjData(m))
        self.mop_length = L
        self._plant.forward()

    def pad_position(self) -> Vec3:
        """Centre of the pad's working face, the tip (m, world)."""
        if not self.has_mop:
            raise RuntimeError(NO_MOP)
        return self._plant.data.site_xpos[self._tip_site].copy()

    def _pad_contacts(self) -> tuple[Any, list[int]]:
        """The contact list and the indices of the pad's contacts with the desk in it (touching or pressing)."""
        if not self.has_mop:
            return None, []
        d = self._plant.data
        n = d.ncon
        if not n:
            return None, []
        # each attribute of d.contact is a new array from the bindings: every one is taken once a call
        c = d.contact
        pad, desk = self._pad_geom, self._desk_geom
        g1, g2, dist = c.geom1[:n].tolist(), c.geom2[:n].tolist(), c.dist[:n].tolist()
        return c, [i for i in range(n)
                   if dist[i] <= 0.0 and ((g1[i] == pad and g2[i] == desk) or (g1[i] == desk and g2[i] == pad))]

    def _contact_sum(self, with_point: bool = True) -> tuple[Vec3, Vec3 | None]:
        """The desk's force on the pad (N, world) and, `with_point`, the contacts' force-weighted point (m)."""
        total = np.zeros(3)
        c, idx = self._pad_contacts()
        if not idx:
            return total, None
        d = self._plant.data
        frames, g1 = c.frame, c.geom1.tolist()
        pos = c.pos if with_point else None
        point = np.zeros(3)
        wsum = 0.0
        f6, f3, model, pad = self._f6, self._f6[:3], self._plant.model, self._pad_geom
        for i in idx:
            mujoco.mj_contactForce(model, d, i, f6)
            # The contact frame's normal points from geom1 to geom2 and the force is the one on geom2.
            fw = frames[i].reshape(3, 3).T @ f3
            if g1[i] == pad:
                total -= fw  # the same to the bit as adding -fw
            else:
                total += fw
            if pos is not None:
                w = abs(float(f6[0]))
                point += w * pos[i]
                wsum += w
        return total, (point / wsum if wsum > 0 else None)

    def contact_force(self) -> Vec3:
        """Force of the desk on the pad (N, world), summed over the contact points."""
        return self._contact_sum(with_point=False)[0]

    def in_contact(self) -> bool:
        return bool(self._pad_contacts()[1])

    def pad_jacobian(self) -> npt.NDArray[np.float64]:
        """Translational Jacobian (3,6) of the pad's contact point (force-weighted, else the tip) wrt theta."""
        if not self.has_mop:
            raise RuntimeError(NO_MOP)
        _, point = self._contact_sum()
        m, d = self._plant.model, self._plant.data
        p = d.site_xpos[self._tip_site].copy() if point is None else point
        jacp = np.zeros((3, m.nv))
        mujoco.mj_jac(m, d, jacp, None, p, self.pad_body)
        return jacp[:, :N_JOINTS].copy()
