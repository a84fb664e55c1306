"""The Kinova Gen2 j2n6s300's geometry and nominal mass distribution: one description for the host and the simulator.

Kinematics: Kinova's classic DH table (D1=0.2755, D2=0.41, D3=0.2073, D4=D5=0.0741, D6=0.160, e2=0.0098 m,
aa=30 deg). The joint angles are Kinova's: the DH angle is theta_DH = s*q + offset with s = (-1, 1, 1, 1, 1, 1) and
offset = (0, -90, +90, 0, -180, -90) deg. Link i's frame (the body of the simulator's MuJoCo model) is DH frame i
turned by joint i about its z axis (axis direction s_i z), so joint i sits at the frame's origin.

Links: link i turns with joint i and carries the tube that moves with it: the shoulder (0.64 kg), the upper arm
(1.17 kg), the forearm up to the first wrist actuator (0.67 kg), wrist 1 and wrist 2 (0.22 kg each) and the hand
(0.7 kg), each a uniform capsule (`link_segments`), so its centre of mass is the capsule's midpoint.

Gravity is linear in each link's mass moments pi_i = (m_i, m_i c_ix, m_i c_iy, m_i c_iz), c_i the link's centre of
mass in its own frame: tau_g = Y_g(theta) pi (`gravity_regressor`). With joint j's axis a_j through o_j, link i's
frame origin p_i and rotation R_i, the torque that holds the arm against gravity g = (0, 0, -G) is

    tau_j = G sum_{i >= j} (a_jx r_iy - a_jy r_ix),   r_i = m_i (p_i - o_j) + R_i (m_i c_i)

(G e_z . (a_j x r_i): the rate at which turning joint j raises link i's potential energy).

Not every direction of pi reaches a torque (link 0 turns about the vertical axis; a moment along the axes that
could turn it gives nothing), so what identification can know is the base parameters pi_b = K pi
(`gravity_basis`): the columns of Y_g independent over all poses (greedy Gram-Schmidt over random poses, distal
links first), every other column their combination (Y_dep = Y_base beta, so pi_b = pi_base + beta pi_dep and
Y_g pi = Y_base pi_b at every pose, for every pi). The basis follows from the kinematics alone.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cache

import numpy as np
import numpy.typing as npt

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
GRAVITY = 9.81  # m/s^2, along -z of the base frame
ACTUATOR_PERIOD = 0.001  # s: each Gen2 actuator runs its own position loop at 1 kHz, whatever the host's rate
N_LINKS = 6
N_LINK_PARAMS = 4  # m, m c_x, m c_y, m c_z
N_PI = N_LINKS * N_LINK_PARAMS
PARAM_NAMES = tuple(f"{q}{i}" for i in range(N_LINKS) for q in ("m", "mcx", "mcy", "mcz"))
BASIS_POSES = 400  # random poses the basis is computed over: 2400 rows for 24 columns
BASIS_TOL = 1e-8  # relative residual norm below which a column is a combination of those kept

# The mop the slave holds (the simulator's defaults and the host's tool model): handle and pad masses (kg), pad
# thickness (m). The handle runs from the grasp point along the hand's approach axis to the pad's near face.
MOP_MASS = 0.10
PAD_MASS = 0.05
PAD_THICKNESS = 0.02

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
    """DH frames 0..6 in the base frame (seven 4x4 transforms), straight from the DH table."""
    q = np.asarray(theta, dtype=np.float64)
    frames = [np.eye(4)]
    for i in range(6):
        frames.append(frames[-1] @ dh_transform(i, float(q[i])))
    return frames


def link_placement(i: int) -> Mat:
    """The constant 4x4 transform of link i+1's frame (or, for i = 5, of the grasp point) in link i's frame: the
    rest of DH transform i once joint i's turn is taken out."""
    c = np.eye(4)
    c[:3, :3] = _rz(DH_OFFSET[i]) @ _rx(DH_ALPHA[i])
    c[:3, 3] = _rz(DH_OFFSET[i]) @ np.array([DH_A[i], 0.0, DH_D[i]])
    return c


def link_segments() -> list[tuple[Mat, Mat]]:
    """Each link's tube as a segment (start, end) (m) in its own frame; the simulator makes capsules of them."""
    o = np.zeros(3)
    out: list[tuple[Mat, Mat]] = []
    for i in range(N_LINKS):
        c = link_placement(i)
        if i == 2:
            # The forearm tube turns with the elbow and runs on to the first wrist actuator, which lies on
            # joint 3's axis, so it belongs to this link though the DH table splits it at frame 3.
            out.append((o, (c @ dh_transform(3, 0.0))[:3, 3]))
        elif i == 4:
            # Wrist 2's actuator: the first stretch of the segment along joint 5's axis.
            out.append((o, 0.06 * (c[:3, :3] @ np.array([0.0, 0.0, -1.0]))))
        elif i == 5:
            # The hand: from wrist 2 to the finger tips beyond the grasp point, on joint 6's axis.
            out.append((np.array([0.0, 0.0, -0.06]), c[:3, 3] * 1.1))
        else:
            out.append((o, c[:3, 3].copy()))
    return out


def nominal_mass_params(mass_scale: npt.ArrayLike | None = None) -> Mat:
    """pi (6, 4): each link's (m, m c_x, m c_y, m c_z) (kg, kg m) from the nominal masses (times `mass_scale`)
    and the uniform capsules' midpoints."""
    scale = np.ones(N_LINKS) if mass_scale is None else np.asarray(mass_scale, dtype=np.float64)
    out = np.zeros((N_LINKS, N_LINK_PARAMS))
    for i, (a, b) in enumerate(link_segments()):
        m = LINK_MASS[i] * float(scale[i])
        out[i, 0] = m
        out[i, 1:] = m * (a + b) / 2
    return out


def mop_load(length: float, mop_mass: float = MOP_MASS, pad_mass: float = PAD_MASS,
             pad_thickness: float = PAD_THICKNESS) -> tuple[float, float]:
    """The mop's mass (kg) and its first mass moment along the approach axis (kg m) from the grasp point, with
    the pad relaxed: the handle's centre lies halfway to the pad's near face, the pad's centre half its thickness
    short of the tip. `length`: grasp point to pad tip (m)."""
    handle = length - pad_thickness
    return mop_mass + pad_mass, mop_mass * handle / 2 + pad_mass * (length - pad_thickness / 2)


def with_tool(pi: npt.ArrayLike, tool_mass: float, tool_moment_z: float) -> Mat:
    """pi (6, 4) with a tool on the hand: a mass (kg) whose first moment (kg m) lies along the grasp frame's z
    axis (the approach axis), expressed in link 5's frame."""
    out = np.array(pi, dtype=np.float64).reshape(N_LINKS, N_LINK_PARAMS)
    c = link_placement(5)
    out[5, 0] += tool_mass
    out[5, 1:] += tool_mass * c[:3, 3] + c[:3, 2] * tool_moment_z
    return out


def link_frames(theta: npt.ArrayLike) -> tuple[Mat, Mat]:
    """Every link's frame at each pose of `theta` (n, 6) (rad): origins (n, 6, 3) (m) and rotations (n, 6, 3, 3)."""
    q = np.atleast_2d(np.asarray(theta, dtype=np.float64))
    n = q.shape[0]
    R = np.empty((n, N_LINKS, 3, 3))
    p = np.empty((n, N_LINKS, 3))
    Rc, pc = np.eye(3)[None].repeat(n, 0), np.zeros((n, 3))
    for i in range(N_LINKS):
        if i > 0:
            c = link_placement(i - 1)
            pc = pc + Rc @ c[:3, 3]
            Rc = Rc @ c[:3, :3]
        t = DH_SIGN[i] * q[:, i]
        ct, st = np.cos(t), np.sin(t)
        rz = np.zeros((n, 3, 3))
        rz[:, 0, 0], rz[:, 0, 1], rz[:, 1, 0], rz[:, 1, 1], rz[:, 2, 2] = ct, -st, st, ct, 1.0
        Rc = Rc @ rz
        R[:, i], p[:, i] = Rc, pc
    return p, R


def gravity_regressor(theta: npt.ArrayLike) -> Mat:
    """Y_g (n, 6, 24) at each pose of `theta` (n, 6) (rad): tau_g (Nm) = Y_g @ pi.ravel(), pi (6, 4) as in
    `nominal_mass_params` (link-major). From the kinematics alone; see the module's docstring for the formula."""
    p, R = link_frames(theta)
    n = p.shape[0]
    sign = np.asarray(DH_SIGN)
    a = R[:, :, :, 2] * sign[None, :, None]  # (n, 6, 3) joint axes
    Y = np.zeros((n, N_LINKS, N_LINKS, N_LINK_PARAMS))
    for j in range(N_LINKS):
        ax, ay = a[:, j, 0, None], a[:, j, 1, None]  # (n, 1)
        d = p[:, j:] - p[:, j, None]  # (n, 6-j, 3) link origins from joint j's anchor
        Y[:, j, j:, 0] = GRAVITY * (ax * d[:, :, 1] - ay * d[:, :, 0])
        Y[:, j, j:, 1:] = GRAVITY * (ax[:, :, None] * R[:, j:, 1, :] - ay[:, :, None] * R[:, j:, 0, :])
    return Y.reshape(n, N_LINKS, N_LINKS * N_LINK_PARAMS)


@dataclass(frozen=True, slots=True)
class GravityBasis:
    """pi_b = K pi: `base` the independent columns of Y (indices into the 24), K (n_b, 24)."""

    base: tuple[int, ...]
    K: Mat

    @property
    def names(self) -> list[str]:
        """Each base parameter as its combination of link parameters, e.g. 'm5 - 2.43902 mcy1 + m2 + m3 + m4'."""
        out = []
        for r, c in enumerate(self.base):
            terms = [PARAM_NAMES[c]]
            for k in range(N_PI):
                if k != c and abs(self.K[r, k]) > 1e-12:
                    v = float(self.K[r, k])
                    size = "" if abs(abs(v) - 1.0) < 1e-12 else f"{abs(v):.6g} "
                    terms.append(f"{'-' if v < 0 else '+'} {size}{PARAM_NAMES[k]}")
            out.append(" ".join(terms))
        return out

    def regressor(self, theta: npt.ArrayLike) -> Mat:
        """Y_base (n, 6, n_b) at each pose of `theta` (n, 6) (rad): tau_g = Y_base @ pi_b."""
        return gravity_regressor(theta)[:, :, list(self.base)]

    def project(self, pi: npt.ArrayLike) -> Mat:
        """pi_b (n_b,) of full link parameters pi (6, 4)."""
        return self.K @ np.asarray(pi, dtype=np.float64).reshape(-1)

    def full(self, pi_b: npt.ArrayLike, reference: npt.ArrayLike) -> Mat:
        """Link parameters pi (6, 4) with base parameters `pi_b`, closest to `reference` (6, 4): the same torques
        in every pose, in the form the host's MuJoCo evaluation takes (K pi = pi_b, minimum |pi - reference|)."""
        ref = np.asarray(reference, dtype=np.float64).reshape(-1)
        d = np.asarray(pi_b, dtype=np.float64) - self.K @ ref
        return (ref + np.linalg.pinv(self.K) @ d).reshape(N_LINKS, N_LINK_PARAMS)


@cache
def gravity_basis() -> GravityBasis:
    """The j2n6s300's gravity base parameters (cached: a few ms, the same for every call)."""
    theta = np.random.default_rng(20240917).uniform(-np.pi, np.pi, (BASIS_POSES, N_LINKS))
    Y = gravity_regressor(theta).reshape(-1, N_PI)
    # distal links first: their mass moments are the ones a payload changes, so they stay named as themselves
    order = [4 * i + q for i in reversed(range(N_LINKS)) for q in (1, 2, 3, 0)]
    kept: list[int] = []
    Q = np.zeros((Y.shape[0], 0))
    floor = BASIS_TOL * float(np.linalg.norm(Y, axis=0).max())
    for c in order:
        col = Y[:, c]
        norm = float(np.linalg.norm(col))
        if norm <= floor:
            continue  # zero but for rounding: a moment along the axes that could turn it (mcz2 on joints 1, 2)
        rest = col - Q @ (Q.T @ col)
        if float(np.linalg.norm(rest)) > BASIS_TOL * norm:
            kept.append(c)
            Q = np.column_stack([Q, rest / np.linalg.norm(rest)])
    base = tuple(sorted(kept))
    beta: Mat = np.linalg.lstsq(Y[:, list(base)], Y, rcond=None)[0].astype(np.float64)  # Y = Y_base beta
    beta[np.abs(beta) < 1e-10] = 0.0
    for r, c in enumerate(base):
        beta[:, c] = 0.0
        beta[r, c] = 1.0
    return GravityBasis(base, beta)
