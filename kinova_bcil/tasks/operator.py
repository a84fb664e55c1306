"""A simulated operator: a human hand holding the master arm, drawing the paper's mopping strokes.

The hand is an impedance: it pulls the master's grasp point toward a moving target with a stiffness and a damping,
and holds the hand's orientation with a rotational stiffness, as a wrist would. The target follows the paper's
demonstration: reach the mopping posture (about 20 s in the paper), press down, then back-and-forth strokes along
the desk. Vertically the operator regulates what it feels: it moves its target down while the force it has to
apply downward is below the pressing force it wants, and up while above. Through the bilateral coupling that force
is the desk's reaction on the slave's pad, so a shorter mop is pushed further down.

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
        (0.0, 0.0, -0.06), description="hand target at the posture, relative to the hand's start position (m)"
    )
    stroke_length: float = Field(0.12, gt=0, le=0.4, description="stroke length along the desk (m)")
    stroke_period: float = Field(10.0, gt=0, description="duration of one forward-and-back stroke (s)")
    n_strokes: int = Field(4, ge=0, description="number of strokes (1)")
    stroke_axis: tuple[float, float] = Field((1.0, 0.0), description="stroke direction on the desk, x and y (1)")
    press_force: float = Field(12.0, ge=0, description="downward force the operator wants to feel (N)")
    press_gain: float = Field(0.004, gt=0, description="speed of the vertical target per N of force error (m/s/N)")
    stiffness: tuple[float, float, float] = Field((600.0, 600.0, 600.0), description="hand stiffness x, y, z (N/m)")
    damping: tuple[float, float, float] = Field((60.0, 60.0, 60.0), description="hand damping x, y, z (N s/m)")
    rot_stiffness: float = Field(8.0, ge=0, description="wrist rotational stiffness (Nm/rad)")
    rot_damping: float = Field(0.8, ge=0, description="wrist rotational damping (Nm s/rad)")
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


def _min_jerk(s: float) -> float:
    s = min(max(s, 0.0), 1.0)
    return s * s * s * (10.0 - 15.0 * s + 6.0 * s * s)


def rotation_error(R: Arr, R_ref: Arr) -> Arr:
    """Axis-angle vector (world frame) rotating R onto R_ref, for small to moderate errors."""
    E = R_ref @ R.T
    v = 0.5 * np.array([E[2, 1] - E[1, 2], E[0, 2] - E[2, 0], E[1, 0] - E[0, 1]])
    s = float(np.linalg.norm(v))
    c = 0.5 * (float(np.trace(E)) - 1.0)
    if s < 1e-12:
        return np.zeros(3)
    return v * (math.atan2(s, c) / s)


@dataclass(slots=True)
class Phase:
    name: str  # approach, settle, stroke, hold
    stroke: int  # index of the current stroke, -1 outside the strokes


class SimulatedOperator:
    """The hand's wrench on the master, cycle by cycle."""

    def __init__(self, cfg: OperatorConfig, start_pos: Arr, start_rot: Arr, period: float) -> None:
        self.cfg = cfg
        self.period = period
        self.start = np.array(start_pos, dtype=np.float64)
        self.R_ref = np.array(start_rot, dtype=np.float64)
        self.posture = self.start + np.asarray(cfg.posture_offset)
        ax = np.array([cfg.stroke_axis[0], cfg.stroke_axis[1], 0.0])
        self.axis = ax / max(float(np.linalg.norm(ax)), 1e-12)
        self.K = np.asarray(cfg.stiffness, dtype=np.float64)
        self.B = np.asarray(cfg.damping, dtype=np.float64)
        self.z_target = float(self.start[2])
        self._rng = np.random.default_rng(cfg.seed)
        self._wobble = np.zeros(3)
        self.last_force = np.zeros(3)
        self.target = self.start.copy()

    def phase(self, t: float) -> Phase:
        c = self.cfg
        if t < c.approach_time:
            return Phase("approach", -1)
        if t < c.strokes_start:
            return Phase("settle", -1)
        i = int((t - c.strokes_start) // c.stroke_period)
        if i < c.n_strokes:
            return Phase("stroke", i)
        return Phase("hold", -1)

    def _horizontal_target(self, t: float) -> Arr:
        c = self.cfg
        if t < c.approach_time:
            return self.start + _min_jerk(t / c.approach_time) * (self.posture - self.start)
        tau = t - c.strokes_start
        if tau <= 0 or tau >= c.n_strokes * c.stroke_period:
            return self.posture.copy()
        # forward and back once a period, starting and ending at the posture with zero speed
        s = 0.5 * (1.0 - math.cos(2.0 * math.pi * tau / c.stroke_period))
        return self.posture + c.stroke_length * s * self.axis

    def wrench(self, t: float, pos: Arr, vel: Arr, rot: Arr, omega: Arr) -> tuple[Arr, Arr]:
        """Force (N) and torque (Nm), world frame, that the hand applies at the grasp point at time t."""
        c = self.cfg
        target = self._horizontal_target(t)
        if c.tremor > 0:
            # a slow random walk pulled back to zero: a hand's wobble, not white noise
            self._wobble += self.period * (-0.5 * self._wobble) + math.sqrt(self.period) * c.tremor * (
                self._rng.standard_normal(3) * 0.7
            )
            target = target + self._wobble
        if t < c.approach_time:
            self.z_target = float(target[2])
        else:
            # regulate the felt downward force: the hand applies -F_z upward-positive, wants press_force downward
            pushed_down = -float(self.last_force[2])
            self.z_target -= c.press_gain * (c.press_force - pushed_down) * self.period
            self.z_target = min(max(self.z_target, float(self.posture[2]) - c.max_dip), float(self.posture[2]) + 0.05)
        target[2] = self.z_target
        self.target = target
        f = self.K * (target - pos) - self.B * vel
        n = float(np.linalg.norm(f))
        if n > c.max_force:
            f *= c.max_force / n
        torque = c.rot_stiffness * rotation_error(rot, self.R_ref) - c.rot_damping * omega
        self.last_force = f
        return f, torque
