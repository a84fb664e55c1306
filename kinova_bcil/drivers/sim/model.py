"""MuJoCo model of the Kinova Gen2 j2n6s300 (6 DOF, 60-degree non-spherical wrist), with an optional mop and desk.

Kinematics: Kinova's classic DH table (D1=0.2755, D2=0.41, D3=0.2073, D4=D5=0.0741, D6=0.160, e2=0.0098 m,
aa=30 deg). The MuJoCo joint angles *are* the Kinova joint angles: joint 2 at 180 deg holds the upper arm straight
up, joint 3 at 180 deg holds the forearm in line with the upper arm. The DH angle is theta_DH = s*q + offset with
s = (-1, 1, 1, 1, 1, 1) and offset = (0, -90, +90, 0, -180, -90) deg; the sign goes into the hinge axis and the
offset into the child body's placement, so qpos needs no conversion anywhere.

Bodies: link i turns with joint i and carries the tube that physically moves with that joint: the shoulder
(0.64 kg), the upper arm (1.17 kg), the forearm up to the first wrist actuator (0.67 kg), wrist 1 and wrist 2
(0.22 kg each) and the hand (0.7 kg). The joints' reflected rotor inertia (armature) is chosen so the diagonal of
the joint-space mass matrix at the home pose matches Table I; it dominates, as on the real arm.

Tool (slave): a mop held at the grasp point (the DH end-effector frame, whose z axis is the hand's approach axis).
A rigid handle runs along +z to the pad; the pad is a box on a slide joint along the handle with a spring and a
damper: that is the sponge, so its stiffness and damping are exactly N/m and N s/m, and the pad-desk contact
itself is left stiff. `mop_length` is grasp point to pad tip (the pad's far face). Only the pad and the desk collide.

Geometry of the mopping scene (defaults): the arm's base frame is the world frame, z up, the desk top at
z = -0.12 m (the arm stands on a 12 cm plinth), centred at x = 0.45 m. At the home pose (180, 195, 115, 315, 125,
220 deg; `ArmConfig.home`) the arm leans out along +x with the upper arm 15 deg past vertical and the forearm
folded down, the grasp point is at about (0.40, -0.04, 0.47) m and the hand points straight down (within about
1 deg), so the pad tip hangs 3.8 cm (L = 0.55 m) to 12.8 cm (L = 0.46 m) above the desk. All joints are far from
their limits. Joint 1 (the shoulder) extends the arm along +x and lowers the pad, joint 2 (the elbow) sets the
height, so strokes along x use joints 1 and 2; joint 0 swings the pad along y.
"""

from __future__ import annotations

import mujoco
import numpy as np
import numpy.typing as npt

from kinova_bcil.drivers.model import (
    DH_SIGN,
    JOINT_NAMES,
    LINK_MASS,
    LINK_RADIUS,
    forward_kinematics,
    link_placement,
    link_segments,
)
from kinova_bcil.drivers.sim.config import SimConfig

__all__ = ["JOINT_NAMES", "build_mjcf", "build_model", "forward_kinematics", "handle_inertial", "handle_span",
           "pad_centre"]

Mat = npt.NDArray[np.float64]


def _quat(R: Mat) -> tuple[float, float, float, float]:
    q = np.zeros(4)
    mujoco.mju_mat2Quat(q, np.ascontiguousarray(R).reshape(9))
    return (float(q[0]), float(q[1]), float(q[2]), float(q[3]))


def _f(v: npt.ArrayLike) -> str:
    return " ".join(f"{float(x):.17g}" for x in np.asarray(v, dtype=np.float64).reshape(-1))


def _capsule(name: str, a: Mat, b: Mat, radius: float, mass: float) -> str:
    if float(np.linalg.norm(b - a)) < 1e-6:
        return f'<geom name="{name}" type="sphere" size="{radius}" pos="{_f(a)}" mass="{mass}"/>'
    return f'<geom name="{name}" type="capsule" size="{radius}" fromto="{_f(a)} {_f(b)}" mass="{mass}"/>'


def handle_inertial(cfg: SimConfig, length: float) -> tuple[Mat, Mat]:
    """Centre of mass (3,) and principal inertia (3,) of the mop handle in the grasp frame for a mop length."""
    h = handle_span(cfg, length)
    m, r = cfg.mop_mass, cfg.handle_radius
    ixx = m * (3 * r * r + h * h) / 12.0
    return np.array([0.0, 0.0, h / 2]), np.array([ixx, ixx, m * r * r / 2])


def handle_span(cfg: SimConfig, length: float) -> float:
    """Length of the rigid handle from the grasp point to the pad's near face (m)."""
    return length - cfg.pad_size[2]


def pad_centre(cfg: SimConfig, length: float) -> float:
    """Distance from the grasp point to the pad's centre with the sponge relaxed (m)."""
    return length - cfg.pad_size[2] / 2


def build_mjcf(cfg: SimConfig, armature: npt.ArrayLike | None = None) -> str:
    """The MJCF text of the arm (and, with tool="mop", the mop and the desk).

    armature: per-joint reflected rotor inertia (kg m^2); None uses a placeholder, see `build_model`.
    """
    arm = cfg.arm
    arma = np.full(6, cfg.min_armature) if armature is None else np.asarray(armature, dtype=np.float64)
    tl = arm.arr("torque_limit")
    lo, hi = arm.arr("joint_lower"), arm.arr("joint_upper")
    parts: list[str] = []
    closers: list[str] = []
    segments = link_segments()
    mass = np.asarray(LINK_MASS) * np.asarray(cfg.link_mass_scale)
    for i in range(6):
        # Body i is link i's frame (DH frame i turned by joint i); its child sits at the link's placement.
        c = link_placement(i)
        if i == 0:
            parts.append('<body name="link_0" pos="0 0 0">')
        limited = lo[i] > -1e8
        rng = f'range="{lo[i]:.9g} {hi[i]:.9g}" limited="true"' if limited else 'limited="false"'
        parts.append(
            f'<joint name="{JOINT_NAMES[i]}" type="hinge" axis="0 0 {DH_SIGN[i]:g}" {rng} '
            f'armature="{arma[i]:.9g}" damping="{cfg.viscous[i]:.9g}"/>'
        )
        a, b = segments[i]
        parts.append(_capsule(f"geom_{i}", a, b, LINK_RADIUS[i], float(mass[i])))
        if i < 5:
            parts.append(f'<body name="link_{i + 1}" pos="{_f(c[:3, 3])}" quat="{_f(_quat(c[:3, :3]))}">')
            closers.append("</body>")
        else:
            parts.append(f'<site name="ee" pos="{_f(c[:3, 3])}" quat="{_f(_quat(c[:3, :3]))}" size="0.01"/>')
            if cfg.tool == "mop":
                parts.append(_mop_xml(cfg, c))
    parts.extend(closers)
    parts.append("</body>")

    world = ""
    if cfg.tool == "mop":
        sx, sy = cfg.desk_size
        dz = cfg.desk_height - cfg.desk_thickness / 2
        world = (
            f'<geom name="desk" type="box" size="{sx / 2:.9g} {sy / 2:.9g} {cfg.desk_thickness / 2:.9g}" '
            f'pos="{cfg.desk_position[0]:.9g} {cfg.desk_position[1]:.9g} {dz:.9g}" contype="1" conaffinity="1" '
            f'friction="{min(cfg.pad_friction, 1e-3):.9g} 0.005 0.0001" rgba="0.6 0.5 0.4 1"/>'
        )
    actuators = "\n".join(
        f'<motor name="motor_{i}" joint="{JOINT_NAMES[i]}" gear="1" ctrllimited="true" '
        f'ctrlrange="{-tl[i]:.9g} {tl[i]:.9g}"/>'
        for i in range(6)
    )
    body = "\n".join(parts)
    return f"""<mujoco model="j2n6s300">
  <compiler angle="radian" inertiafromgeom="true"/>
  <option timestep="{cfg.dt:.9g}" gravity="0 0 -9.81" integrator="implicitfast" cone="elliptic"/>
  <default>
    <geom contype="0" conaffinity="0" rgba="0.2 0.2 0.25 1"/>
  </default>
  <worldbody>
    {world}
    {body}
  </worldbody>
  <actuator>
    {actuators}
  </actuator>
</mujoco>
"""


def _mop_xml(cfg: SimConfig, c: Mat) -> str:
    L = cfg.mop_length
    com, inertia = handle_inertial(cfg, L)
    h = handle_span(cfg, L)
    px, py, pz = (s / 2 for s in cfg.pad_size)
    # The pad's sponge: a slide along the handle; its spring is the pad's stiffness, zero at the relaxed pad.
    return f"""<body name="mop" pos="{_f(c[:3, 3])}" quat="{_f(_quat(c[:3, :3]))}">
  <inertial pos="{_f(com)}" mass="{cfg.mop_mass:.9g}" diaginertia="{_f(inertia)}"/>
  <geom name="handle" type="capsule" size="{cfg.handle_radius:.9g} {h / 2:.9g}" pos="0 0 {h / 2:.9g}"
        mass="0" rgba="0.8 0.8 0.8 1"/>
  <body name="pad" pos="0 0 {pad_centre(cfg, L):.9g}">
    <joint name="sponge" type="slide" axis="0 0 1" stiffness="{cfg.pad_stiffness:.9g}"
           damping="{cfg.pad_damping:.9g}" limited="true" range="{-cfg.pad_travel:.9g} {0.2 * cfg.pad_travel:.9g}"
           armature="0"/>
    <geom name="pad" type="box" size="{px:.9g} {py:.9g} {pz:.9g}" mass="{cfg.pad_mass:.9g}" contype="1"
          conaffinity="1" condim="3" friction="{cfg.pad_friction:.9g} 0.005 0.0001" solref="0.002 1"
          rgba="0.2 0.5 0.9 1"/>
    <site name="pad_tip" pos="0 0 {pz:.9g}" size="0.005"/>
  </body>
</body>"""


def build_model(cfg: SimConfig) -> tuple[mujoco.MjModel, npt.NDArray[np.float64]]:
    """Compile the model with the armature that brings the mass-matrix diagonal at home to Table I.

    The armature is an arm property: it is fitted on the arm without a tool at `cfg.arm.home`, so every tool and
    every starting pose shares the same motors. Returns (MjModel, armature (6,)).
    """
    bare = cfg.model_copy(update={"tool": "none"})
    m0 = mujoco.MjModel.from_xml_string(build_mjcf(bare, np.zeros(6)))
    d0 = mujoco.MjData(m0)
    d0.qpos[:6] = cfg.arm.home
    mujoco.mj_forward(m0, d0)
    M = np.zeros((m0.nv, m0.nv))
    mujoco.mj_fullM(m0, d0, M)
    link = np.diag(M)[:6].copy()
    armature = np.maximum(np.asarray(cfg.joint_inertia) - link, cfg.min_armature)
    model = mujoco.MjModel.from_xml_string(build_mjcf(cfg, armature))
    return model, armature
