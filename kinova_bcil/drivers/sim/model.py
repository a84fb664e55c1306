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

import math

import mujoco
import numpy as np
import numpy.typing as npt

from kinova_bcil.drivers.sim.config import SimConfig

D1, D2, D3, D4, D5, D6, E2 = 0.2755, 0.41, 0.2073, 0.0741, 0.0741, 0.160, 0.0098
AA = math.pi / 6
_K = math.sin(AA) / math.sin(2 * AA)
D4B = D3 + _K * D4
D5B = _K * (D4 + D5)
D6B = _K * D5 + D6

DH_ALPHA = (math.pi / 2, math.pi, math.pi / 2, 2 * AA, 2 * AA, math.pi)
DH_A = (0.0, D2, 0.0, 0.0, 0.0, 0.0)
DH_D = (D1, 0.0, -E2, -D4B, -D5B, -D6B)
DH_SIGN = (-1.0, 1.0, 1.0, 1.0, 1.0, 1.0)
DH_OFFSET = (0.0, -math.pi / 2, math.pi / 2, 0.0, -math.pi, -math.pi / 2)

LINK_MASS = (0.64, 1.17, 0.67, 0.22, 0.22, 0.70)
LINK_RADIUS = (0.045, 0.04, 0.035, 0.03, 0.03, 0.04)
JOINT_NAMES = tuple(f"joint_{i}" for i in range(6))

Mat = npt.NDArray[np.float64]


def _rz(t: float) -> Mat:
    c, s = math.cos(t), math.sin(t)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _rx(t: float) -> Mat:
    c, s = math.cos(t), math.sin(t)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def dh_transform(i: int, q: float) -> Mat:
    """Homogeneous transform of DH frame i+1 in frame i for the Kinova joint angle q (rad)."""
    T = np.eye(4)
    th = DH_SIGN[i] * q + DH_OFFSET[i]
    T[:3, :3] = _rz(th) @ _rx(DH_ALPHA[i])
    T[:3, 3] = _rz(th) @ np.array([DH_A[i], 0.0, DH_D[i]])
    return T


def forward_kinematics(theta: npt.ArrayLike) -> list[Mat]:
    """DH frames 0..6 in the base frame (seven 4x4 transforms), straight from the DH table, for tests."""
    q = np.asarray(theta, dtype=np.float64)
    frames = [np.eye(4)]
    for i in range(6):
        frames.append(frames[-1] @ dh_transform(i, float(q[i])))
    return frames


def _quat(R: Mat) -> tuple[float, float, float, float]:
    q = np.zeros(4)
    mujoco.mju_mat2Quat(q, np.ascontiguousarray(R).reshape(9))
    return (float(q[0]), float(q[1]), float(q[2]), float(q[3]))


def _f(v: npt.ArrayLike) -> str:
    return " ".join(f"{float(x):.9g}" for x in np.asarray(v, dtype=np.float64).reshape(-1))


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
    for i in range(6):
        # Body i is DH frame i turned by joint i; its child sits at the constant rest of the DH transform.
        c = np.eye(4)
        c[:3, :3] = _rz(DH_OFFSET[i]) @ _rx(DH_ALPHA[i])
        c[:3, 3] = _rz(DH_OFFSET[i]) @ np.array([DH_A[i], 0.0, DH_D[i]])
        if i == 0:
            parts.append('<body name="link_0" pos="0 0 0">')
        limited = lo[i] > -1e8
        rng = f'range="{lo[i]:.9g} {hi[i]:.9g}" limited="true"' if limited else 'limited="false"'
        parts.append(
            f'<joint name="{JOINT_NAMES[i]}" type="hinge" axis="0 0 {DH_SIGN[i]:g}" {rng} '
            f'armature="{arma[i]:.9g}" damping="{cfg.viscous[i]:.9g}"/>'
        )
        o = np.zeros(3)
        if i == 2:
            # The forearm tube turns with the elbow and runs on to the first wrist actuator, which lies on
            # joint 3's axis, so it belongs to this body though the DH table splits it at frame 3.
            nxt = dh_transform(3, 0.0)
            end = (c @ nxt)[:3, 3]
            parts.append(_capsule(f"geom_{i}", o, end, LINK_RADIUS[i], LINK_MASS[i]))
        elif i == 3:
            parts.append(_capsule(f"geom_{i}", o, c[:3, 3], LINK_RADIUS[i], LINK_MASS[i]))
        elif i == 4:
            # Wrist 2's actuator: the first stretch of the segment along joint 5's axis.
            axis = c[:3, :3] @ np.array([0.0, 0.0, -1.0])
            parts.append(_capsule(f"geom_{i}", o, o + 0.06 * axis, LINK_RADIUS[i], LINK_MASS[i]))
        elif i == 5:
            # The hand: from wrist 2 to the finger tips beyond the grasp point, on joint 6's axis.
            start = np.array([0.0, 0.0, -0.06])
            parts.append(_capsule(f"geom_{i}", start, c[:3, 3] * 1.1, LINK_RADIUS[i], LINK_MASS[i]))
        elif i == 1:
            parts.append(_capsule(f"geom_{i}", o, c[:3, 3], LINK_RADIUS[i], LINK_MASS[i]))
        else:
            parts.append(_capsule(f"geom_{i}", o, c[:3, 3], LINK_RADIUS[i], LINK_MASS[i]))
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
