"""A simulated operator: a human hand holding the master arm, drawing the paper's mopping strokes.

The hand is an impedance: it pulls the master's grasp point toward a moving target with a stiffness and a damping,
and holds the hand's orientation with a rotational stiffness, as a wrist would. The target follows the paper's
demonstration: reach the mopping posture (about 20 s in the paper), press down, then back-and-forth strokes along
the desk. Vertically the operator regulates what it feels: it moves its target down while the force it has to
apply downward is below the pressing force it wants, and up while above. Through the bilateral coupling that force
is the desk's reaction on the slave's pad, so a shorter mop is pushed further down.

What a human does and this operator copies, because the coupling of Table II is slow (Kf/(M w) = 3.3 mrad/s per Nm
on the shoulder and elbow, 20 times more on the wrist) and every unbalanced wrench keeps both arms creeping:
- it sees the desk and the mop: the posture puts the pad a small clearance above the desk (`posture_clearance`,
  from the desk top and the mop length `tasks.mopping` passes in), so contact comes right after the approach;
- it holds the mop upright and firmly (`upright`, `rot_stiffness`, `rot_integral`): a wrist of 8 Nm/rad let the
  vertical push tilt the hand by 10 degrees through the fast wrist joints (the approach line misses the wrist axes),
  and the tilted pad then stood on one corner, a hinge about which the arms kept turning; a slow integral
  correction (a human straightening a hand that keeps tilting) removes the lasting tilt;
- the force it feels is mostly the sluggish master's own admittance while the arms move, not the desk, so it
  presses only once it has reached the posture, and when it sees the pad off the desk (`watches_pad`) it pushes
  down harder (at most `lifted_push` times press_force) instead of trusting what it feels;
- while it presses without stroking (settle, hold) it gives up any sideways push and any twist about the vertical
  (`relax_time`): those can only be held by the pad's friction, and MuJoCo's soft friction creeps under them, so
  the arms would never come to rest. Pushing straight down through an upright mop needs no friction at all.

Everything here is pure maths on the hand's pose (arrays in, arrays out); `tasks.mopping` connects it to a world.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt
from pydantic import BaseModel, ConfigDict, Field

Arr = npt.NDArray[np.float64]


class OperatorConfig(BaseModel):
    """How one simulated demonstrator moves; each demonstration may vary these and the seed."""

    model_config = ConfigDict(extra="forbid")

    approach_time: float = Field(12.0, gt=0, description="time to reach the mopping posture (s)")
    settle_time: float = Field(4.0, ge=0, description="time pressing at the posture before the strokes (s)")
    posture_offset: tuple[float, float, float] = Field(
        (0.0, 0.0, -0.06),
        description="hand target at the posture, relative to the hand's start position (m); its z is used only "
        "when the desk is not known or posture_clearance is None",
    )
    posture_clearance: float | None = Field(
        0.005,
        ge=0,
        le=0.1,
        description="pad tip above the desk top at the posture (m): the hand's target height is desk top + mop "
        "length + this, when the world tells the operator where the desk is; None keeps posture_offset's z",
    )
    upright: bool = Field(
        True, description="hold the mop upright: the orientation target turns the approach axis exactly vertical"
    )
    stroke_length: float = Field(0.12, gt=0, le=0.4, description="stroke length along the desk (m)")
    stroke_period: float = Field(10.0, gt=0, description="duration of one forward-and-back stroke (s)")
    n_strokes: int = Field(4, ge=0, description="number of strokes (1)")
    stroke_axis: tuple[float, float] = Field((1.0, 0.0), description="stroke direction on the desk, x and y (1)")
    press_force: float = Field(12.0, ge=0, description="downward force the operator wants to feel (N)")
    press_gain: float = Field(0.004, gt=0, description="speed of the vertical target per N of force error (m/s/N)")
    stiffness: tuple[float, float, float] = Field((1500.0, 1500.0, 1500.0), description="hand stiffness x, y, z (N/m)")
    damping: tuple[float, float, float] = Field((120.0, 120.0, 120.0), description="hand damping x, y, z (N s/m)")
    rot_stiffness: float = Field(30.0, ge=0, description="wrist rotational stiffness (Nm/rad)")
    rot_damping: float = Field(3.0, ge=0, description="wrist rotational damping (Nm s/rad)")
    rot_integral: float = Field(
        2.0,
        ge=0,
        description="corner of the wrist's slow correction of a lasting tilt, integral gain / stiffness (1/s): a "
        "human notices the hand tilting and straightens it, so the master's push on its fast wrist joints is held",
    )
    watches_pad: bool = Field(
        True, description="the operator looks at the slave: seeing the pad off the desk it pushes down harder (on/off)"
    )
    lifted_push: float = Field(
        3.0, gt=0, description="seeing the pad off the desk, the hand pushes down by at most this many press_force (1)"
    )
    max_torque: float = Field(6.0, gt=0, description="the wrist's strength: largest torque it applies (Nm)")
    update_period: float = Field(
        0.005, gt=0, le=0.05,
        description="how often the hand's force is updated (s); a human's force changes far slower than 200 Hz",
    )
    relax_time: float | None = Field(
        1.0,
        gt=0,
        description="while pressing without stroking (settle, hold), the hand gives up a sideways push and a twist "
        "about the vertical with this time constant (s); None holds the targets stiffly",
    )
    max_force: float = Field(70.0, gt=0, description="the hand's strength: largest force it applies (N)")
    max_dip: float = Field(0.15, gt=0, description="deepest the vertical target goes below the posture (m)")
    tremor: float = Field(0.0, ge=0, description="standard deviation of a slow random wobble of the target (m)")
    seed: int = Field(0, description="seed of the tremor (1)")

    @property
    def strokes_start(self) -> float:
        return self.approach_time + self.settle_time

    @property
    def duration(self) -> float:
        """Time the demonstration needs: approach, settle, strokes, and 2 s of holding still."""
        return self.strokes_start + self.n_strokes * self.stroke_period + 2.0


def _norm3(v: Arr) -> float:
    # the length of a 3-vector: np.linalg.norm's dispatch costs more than the sum, four times per update
    x, y, z = v.tolist()
    return math.sqrt(x * x + y * y + z * z)


def _min_jerk(s: float) -> float:
    s = min(max(s, 0.0), 1.0)
    return s * s * s * (10.0 - 15.0 * s + 6.0 * s * s)


def _xyz(v: npt.ArrayLike) -> list[float]:
    return v.tolist() if type(v) is np.ndarray else np.asarray(v, dtype=np.float64).tolist()


def _rotation_error(R: Arr, R_ref: Arr) -> tuple[float, float, float]:
    # the matrix product stays numpy's: BLAS rounds it differently from a sum of products written out
    e00, e01, e02, e10, e11, e12, e20, e21, e22 = (R_ref @ R.T).ravel().tolist()
    x, y, z = 0.5 * (e21 - e12), 0.5 * (e02 - e20), 0.5 * (e10 - e01)
    s = math.sqrt(x * x + y * y + z * z)
    c = 0.5 * (e00 + e11 + e22 - 1.0)
    if s < 1e-12:
        return 0.0, 0.0, 0.0
    k = math.atan2(s, c) / s
    return x * k, y * k, z * k


def rotation_error(R: Arr, R_ref: Arr) -> Arr:
    """Axis-angle vector (world frame) rotating R onto R_ref, for small to moderate errors."""
    return np.array(_rotation_error(R, R_ref))


def upright_rotation(R: Arr) -> Arr:
    """R turned by the smallest rotation that makes its approach axis (column 2) point straight down."""
    a = R[:, 2] / max(float(np.linalg.norm(R[:, 2])), 1e-12)
    down = np.array([0.0, 0.0, -1.0])
    v = np.cross(a, down)
    s = float(np.linalg.norm(v))
    c = float(a @ down)
    if s < 1e-12:
        return R.copy() if c > 0 else R @ np.diag([1.0, -1.0, -1.0])
    k = v / s
    Kx = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
    ang = math.atan2(s, c)
    Rot = np.eye(3) + math.sin(ang) * Kx + (1.0 - math.cos(ang)) * (Kx @ Kx)
    return Rot @ R


def _rz(a: float) -> Arr:
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


@dataclass(slots=True)
class Phase:
    name: str  # approach, settle, stroke, hold
    stroke: int  # index of the current stroke, -1 outside the strokes


def script_phase(c: OperatorConfig, t: float) -> Phase:
    """Where the operator's script is at loop time t (s); a play run, which has no operator, is timed the same."""
    if t < c.approach_time:
        return Phase("approach", -1)
    if t < c.strokes_start:
        return Phase("settle", -1)
    i = int((t - c.strokes_start) // c.stroke_period)
    if i < c.n_strokes:
        return Phase("stroke", i)
    return Phase("hold", -1)


class SimulatedOperator:
    """The hand's wrench on the master, cycle by cycle."""

    def __init__(
        self,
        cfg: OperatorConfig,
        start_pos: Arr,
        start_rot: Arr,
        period: float,
        desk_top: float | None = None,
        mop_length: float | None = None,
    ) -> None:
        """desk_top (m, z of the desk in the world) and mop_length (m, grasp point to pad tip): what the operator
        sees of the slave's scene; with both and cfg.posture_clearance set, the posture's height comes from them."""
        self.cfg = cfg
        self.period = period
        self.start = np.array(start_pos, dtype=np.float64)
        R0 = np.array(start_rot, dtype=np.float64)
        self.R_ref = upright_rotation(R0) if cfg.upright else R0
        self.posture = self.start + np.asarray(cfg.posture_offset)
        if cfg.posture_clearance is not None and desk_top is not None and mop_length is not None:
            self.posture[2] = desk_top + mop_length + cfg.posture_clearance
        ax = np.array([cfg.stroke_axis[0], cfg.stroke_axis[1], 0.0])
        self.axis = ax / max(float(np.linalg.norm(ax)), 1e-12)
        self.K = np.asarray(cfg.stiffness, dtype=np.float64)
        self.B = np.asarray(cfg.damping, dtype=np.float64)
        self.z_target = float(self.start[2])
        self._rng = np.random.default_rng(cfg.seed)
        self._wobble = np.zeros(3)
        self.last_force = np.zeros(3)
        # the state wrench() works on, as Python floats (see there)
        self._last_f: list[float] = [0.0, 0.0, 0.0]
        self._target: list[float] = self.start.tolist()
        self._rot_int: list[float] = [0.0, 0.0, 0.0]  # integral of the orientation error (rad s)
        self._shift: list[float] = [0.0, 0.0, 0.0]
        self._start_l: list[float] = self.start.tolist()
        self._posture_l: list[float] = self.posture.tolist()
        self._axis_l: list[float] = self.axis.tolist()
        self._K: list[float] = self.K.tolist()
        self._B: list[float] = self.B.tolist()

    def phase(self, t: float) -> Phase:
        return script_phase(self.cfg, t)

    def _pressing_still(self, t: float) -> bool:
        """phase(t) is settle or hold."""
        return self.phase(t).name in ("settle", "hold")

    def _horizontal_target(self, t: float) -> list[float]:
        c = self.cfg
        if t < c.approach_time:
            s = _min_jerk(t / c.approach_time)
            return [a + s * (b - a) for a, b in zip(self._start_l, self._posture_l, strict=True)]
        base = [p + d for p, d in zip(self._posture_l, self._shift, strict=True)]
        tau = t - c.strokes_start
        if tau <= 0 or tau >= c.n_strokes * c.stroke_period:
            return base
        # forward and back once a period, starting and ending at the posture with zero speed
        s = 0.5 * (1.0 - math.cos(2.0 * math.pi * tau / c.stroke_period))
        k = c.stroke_length * s
        return [b + k * a for b, a in zip(base, self._axis_l, strict=True)]

    @property
    def shift(self) -> Arr:
        """How far the hand has let its posture drift sideways while pressing (m)."""
        return np.array(self._shift)

    @property
    def target(self) -> Arr:
        """The hand's target position of the last update (m, world)."""
        return np.array(self._target)

    def wrench(
        self, t: float, pos: Arr, vel: Arr, rot: Arr, omega: Arr, pad_contact: bool | None = None
    ) -> tuple[Arr, Arr]:
        """Force (N) and torque (Nm), world frame, that the hand applies at the grasp point at time t.

        pad_contact: whether the operator sees the slave's pad on the desk (None: it does not look). Through the
        slow coupling much of the force the hand feels is the master's own admittance, not the desk; a human who
        sees the pad lifted off knows it is not pressing, and pushes down more.
        """
        # Written on Python floats, component by component, in the order numpy evaluated the same expressions on
        # 3-vectors (so the results are the same to the bit): a numpy call on three numbers costs more than the
        # arithmetic, and this runs every update_period.
        c = self.cfg
        target = self._horizontal_target(t)
        if c.tremor > 0:
            # a slow random walk pulled back to zero: a hand's wobble, not white noise
            self._wobble += self.period * (-0.5 * self._wobble) + math.sqrt(self.period) * c.tremor * (
                self._rng.standard_normal(3) * 0.7
            )
            target = [a + w for a, w in zip(target, self._wobble.tolist(), strict=True)]
        px, py, pz = _xyz(pos)
        if t < c.approach_time:
            self.z_target = target[2]
        else:
            # regulate the felt downward force: the hand applies -F_z upward-positive, wants press_force downward
            pushed_down = -self._last_f[2]
            if not c.watches_pad:
                pad_contact = None
            if pad_contact is False:
                pushed_down = min(pushed_down, 0.0)
            self.z_target -= c.press_gain * (c.press_force - pushed_down) * self.period
            # never above the posture: while the master still lags behind the posture the hand pushes harder than
            # press_force, and that is the approach, not the desk; pressing starts once the posture is reached
            top = self._posture_l[2]
            self.z_target = min(max(self.z_target, top - c.max_dip), top)
            if pad_contact is False:
                # seeing the pad off the desk, the hand pushes down harder, but by at most lifted_push press_force
                lim = c.lifted_push * c.press_force / max(self._K[2], 1e-9)
                self.z_target = max(self.z_target, pz - lim)
        tx, ty = target[0], target[1]
        tz = self.z_target
        ex, ey, ez = _rotation_error(rot, self.R_ref)
        if c.relax_time is not None and self._pressing_still(t):
            # pressing without stroking: give up the sideways push and the twist about the vertical, which only
            # the pad's friction could hold
            a = self.period / c.relax_time
            dx, dy = a * (px - tx), a * (py - ty)
            sh = self._shift
            sh[0] += dx
            sh[1] += dy
            tx += dx
            ty += dy
            twist = a * ez
            self.R_ref = _rz(-twist) @ self.R_ref
            ez -= twist
        self._target = [tx, ty, tz]
        (kx, ky, kz), (bx, by, bz) = self._K, self._B
        vx, vy, vz = _xyz(vel)
        fx, fy, fz = kx * (tx - px) - bx * vx, ky * (ty - py) - by * vy, kz * (tz - pz) - bz * vz
        n = math.sqrt(fx * fx + fy * fy + fz * fz)
        if n > c.max_force:
            k = c.max_force / n
            fx, fy, fz = fx * k, fy * k, fz * k
        ks, kd = c.rot_stiffness, c.rot_damping
        ox, oy, oz = _xyz(omega)
        qx, qy, qz = ks * ex - kd * ox, ks * ey - kd * oy, ks * ez - kd * oz
        if c.rot_integral > 0 and c.rot_stiffness > 0:
            ri = self._rot_int
            T = self.period
            ix, iy, iz = ri[0] + ex * T, ri[1] + ey * T, ri[2] + ez * T
            kh = c.rot_stiffness * c.rot_integral
            hx, hy, hz = kh * ix, kh * iy, kh * iz
            hn = math.sqrt(hx * hx + hy * hy + hz * hz)
            if hn > c.max_torque:  # anti-windup: the wrist's strength bounds what the slow correction holds
                k = c.max_torque / hn
                ix, iy, iz = ix * k, iy * k, iz * k
                hx, hy, hz = hx * k, hy * k, hz * k
            self._rot_int = [ix, iy, iz]
            qx, qy, qz = qx + hx, qy + hy, qz + hz
        tn = math.sqrt(qx * qx + qy * qy + qz * qz)
        if tn > c.max_torque:
            k = c.max_torque / tn
            qx, qy, qz = qx * k, qy * k, qz * k
        self._last_f = [fx, fy, fz]
        f = np.array(self._last_f)
        self.last_force = f
        return f, np.array([qx, qy, qz])
