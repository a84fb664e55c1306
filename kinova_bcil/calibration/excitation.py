"""Per-joint excitation trajectories for identification, and the safety check that runs before the arm moves.

One joint moves at a time; the others are commanded zero velocity, so each joint's axis stays fixed in space and
its equation of motion is one scalar line (see `identify.py`). The trajectory of joint i is

    theta_i(t) = theta0_i + w(t) s(t),   s(t) = sum_k (v_k / omega_k) sin(omega_k t + phi_k)

a finite Fourier series s (harmonics of one base frequency, equal velocity amplitudes v_k, Schroeder phases to keep
the peak low) under a smooth window w (quintic smoothstep ramps: velocity and acceleration start and end at zero).
Because w is zero at both ends, the joint returns exactly to where it started: no position drift. Equal velocity
amplitudes spread the excitation: the low harmonics sweep the angle (gravity), the high ones give acceleration
(inertia); several frequencies keep acceleration and angle from being collinear, which a single sine would make
them (ddtheta = -omega^2 theta).

The plan is scaled so its peak speed is `speed_fraction` of the joint's limit, then checked (`check_plan`, a pure
function returning the violations): speed, joint range (with the arm's margin) and a torque estimate from the
nominal inertia (Table I), a friction guess and a gravity bound. `require_safe` turns any violation into one
SafetyError line naming the joint and the limit.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import numpy.typing as npt
from pydantic import Field, field_validator

from kinova_bcil.config import ArmConfig, Model, Six
from kinova_bcil.errors import SafetyError
from kinova_bcil.types import N_JOINTS

Array = npt.NDArray[np.float64]

# Table I of the paper (kg m^2), the nominal inertia the torque estimate uses.
TABLE_I_INERTIA = [0.939, 1.32, 1.32, 0.363, 0.196, 0.246]


class ExcitationSpec(Model):
    """How each joint is excited; recorded in the calibration file as the `excitation` dict."""

    duration: float = Field(default=20.0, gt=0, le=600, description="excitation time per joint, ramps included (s)")
    ramp: float = Field(default=1.0, gt=0, description="length of each smooth start and stop window (s)")
    base_frequency: float = Field(default=0.2, gt=0, le=5, description="base frequency of the Fourier series (Hz)")
    harmonics: list[int] = Field(default=[1, 2, 3, 5, 8, 13], description="harmonics of the base frequency used (1)")
    speed_fraction: float = Field(
        default=0.8, gt=0, description="peak planned speed as a fraction of the speed limit (1)"
    )
    feedback_gain: float = Field(
        2.0, ge=0, description="gain of the drift correction toward the planned angle, added to the command (1/s)"
    )
    feedback_fraction: float = Field(
        0.05, ge=0, le=0.5, description="largest drift correction as a fraction of the speed limit (1)"
    )
    nominal_inertia: Six = Field(
        default=TABLE_I_INERTIA, description="inertia for the torque estimate, Table I (kg m^2)"
    )
    viscous_guess: Six = Field(
        default=[0.5] * 3 + [0.2] * 3, description="viscous friction bound for the estimate (Nm s/rad)"
    )
    coulomb_guess: Six = Field(
        default=[1.0] * 3 + [0.5] * 3, description="Coulomb friction bound for the estimate (Nm)"
    )
    gravity_bound: Six = Field(
        [3.0, 30.0, 15.0, 4.0, 3.0, 1.5],
        description="largest gravity torque each joint can see in any pose, tool included (Nm)",
    )
    torque_fraction: float = Field(default=0.8, gt=0, le=1, description="usable fraction of the torque limit (1)")

    @field_validator("harmonics")
    @classmethod
    def _harm(cls, v: list[int]) -> list[int]:
        if not v or any(k < 1 for k in v) or len(set(v)) != len(v):
            raise ValueError("harmonics must be distinct positive integers")
        return sorted(v)


@dataclass(slots=True)
class ExcitationPlan:
    """The planned motion of one joint, sampled at the control period; the other joints hold theta0."""

    joint: int
    theta0: Array  # (6,) starting pose (rad)
    period: float  # sample period (s)
    theta: Array  # (n,) planned angle of the joint (rad)
    dtheta: Array  # (n,) planned velocity, the command (rad/s)
    ddtheta: Array  # (n,) planned acceleration (rad/s^2)
    spec: ExcitationSpec
    amplitudes: Array = field(default_factory=lambda: np.zeros(0))  # (K,) velocity amplitude per harmonic (rad/s)
    phases: Array = field(default_factory=lambda: np.zeros(0))  # (K,) phase per harmonic (rad)

    @property
    def n(self) -> int:
        return len(self.dtheta)

    def command(self, k: int) -> Array:
        """The (6,) velocity command of sample k: the plan on the joint, zero on every other."""
        out = np.zeros(N_JOINTS)
        if 0 <= k < self.n:
            out[self.joint] = self.dtheta[k]
        return out

    def describe(self) -> dict[str, Any]:
        return {
            "joint": self.joint,
            "theta0_rad": [float(x) for x in self.theta0],
            "amplitudes_rad_s": [float(x) for x in self.amplitudes],
            "phases_rad": [float(x) for x in self.phases],
            "peak_speed_rad_s": float(np.max(np.abs(self.dtheta))),
            "range_rad": [float(self.theta.min()), float(self.theta.max())],
            "peak_acceleration_rad_s2": float(np.max(np.abs(self.ddtheta))),
        }


def _window(t: Array, total: float, ramp: float) -> tuple[Array, Array, Array]:
    """Quintic smoothstep ramps at both ends: w, dw/dt, d2w/dt2 (w, w', w'' all zero at the ends)."""
    w = np.ones_like(t)
    dw = np.zeros_like(t)
    ddw = np.zeros_like(t)
    for x, sign in (((t / ramp), 1.0), (((total - t) / ramp), -1.0)):
        m = x < 1.0
        u = np.clip(x[m], 0.0, 1.0)
        w[m] *= 10 * u**3 - 15 * u**4 + 6 * u**5
        dw[m] = sign * (30 * u**2 - 60 * u**3 + 30 * u**4) / ramp
        ddw[m] = (60 * u - 180 * u**2 + 120 * u**3) / ramp**2
    return w, dw, ddw


def plan_joint(
    joint: int, theta0: npt.ArrayLike, arm: ArmConfig, spec: ExcitationSpec, period: float
) -> ExcitationPlan:
    """The excitation of `joint` from pose `theta0` (rad), sampled every `period` s, peak speed scaled to
    `spec.speed_fraction` of the joint's limit. Not yet checked: call `check_plan` / `require_safe`."""
    if not 0 <= joint < N_JOINTS:
        raise SafetyError(f"excitation refused: joint {joint} does not exist (0..5)")
    th0 = np.asarray(theta0, dtype=np.float64).copy()
    if 2 * spec.ramp >= spec.duration:
        raise SafetyError(f"excitation refused: duration {spec.duration} s must exceed both ramps (2 x {spec.ramp} s)")
    n = round(spec.duration / period) + 1
    t = np.arange(n, dtype=np.float64) * period
    K = len(spec.harmonics)
    omega = 2 * math.pi * spec.base_frequency * np.asarray(spec.harmonics, dtype=np.float64)
    k = np.arange(1, K + 1)
    phases = -math.pi * k * (k - 1) / K  # Schroeder: a flat spectrum with a low crest factor
    amps = np.ones(K)
    arg = np.outer(t, omega) + phases
    s = (np.sin(arg) * (amps / omega)).sum(axis=1)
    ds = (np.cos(arg) * amps).sum(axis=1)
    dds = (-np.sin(arg) * (amps * omega)).sum(axis=1)
    w, dw, ddw = _window(t, t[-1], spec.ramp)
    x = w * s
    dx = dw * s + w * ds
    ddx = ddw * s + 2 * dw * ds + w * dds
    peak = float(np.max(np.abs(dx)))
    scale = spec.speed_fraction * arm.velocity_limit[joint] / peak
    return ExcitationPlan(
        joint=joint,
        theta0=th0,
        period=period,
        theta=th0[joint] + scale * x,
        dtheta=scale * dx,
        ddtheta=scale * ddx,
        spec=spec,
        amplitudes=scale * amps,
        phases=phases.astype(np.float64),
    )


def estimated_torque(plan: ExcitationPlan) -> Array:
    """Upper estimate of |tau| along the plan (Nm): nominal J |ddtheta| + D |dtheta| + Fc + gravity bound."""
    i, s = plan.joint, plan.spec
    return (
        s.nominal_inertia[i] * np.abs(plan.ddtheta)
        + s.viscous_guess[i] * np.abs(plan.dtheta)
        + s.coulomb_guess[i]
        + s.gravity_bound[i]
    )


def check_plan(plan: ExcitationPlan, arm: ArmConfig) -> list[str]:
    """Every limit the plan would cross, one line each naming the joint and the limit; empty when safe."""
    out: list[str] = []
    i, s = plan.joint, plan.spec
    lower = arm.arr("joint_lower") + arm.joint_margin
    upper = arm.arr("joint_upper") - arm.joint_margin
    if not (np.all(np.isfinite(plan.theta)) and np.all(np.isfinite(plan.dtheta))):
        return [f"joint {i}: the plan is not finite"]
    for j in range(N_JOINTS):
        if not lower[j] <= plan.theta0[j] <= upper[j]:
            out.append(
                f"joint {j}: start angle {plan.theta0[j]:.3f} rad lies outside the range "
                f"[{lower[j]:.3f}, {upper[j]:.3f}] rad (limits less the margin)"
            )
    # The drift correction may add up to feedback_fraction of the limit to the planned speed.
    vmax = float(np.max(np.abs(plan.dtheta))) + s.feedback_fraction * arm.velocity_limit[i]
    if vmax > arm.velocity_limit[i]:
        out.append(
            f"joint {i}: speed {vmax:.3f} rad/s (plan + drift correction) exceeds the speed limit "
            f"{arm.velocity_limit[i]:.3f} rad/s"
        )
    lo, hi = float(plan.theta.min()), float(plan.theta.max())
    if lo < lower[i] or hi > upper[i]:
        out.append(
            f"joint {i}: angle range [{lo:.3f}, {hi:.3f}] rad crosses the joint limits "
            f"[{lower[i]:.3f}, {upper[i]:.3f}] rad (limits less the margin)"
        )
    tau = float(np.max(estimated_torque(plan)))
    tmax = s.torque_fraction * arm.torque_limit[i]
    if tau > tmax:
        out.append(
            f"joint {i}: estimated torque {tau:.1f} Nm exceeds {s.torque_fraction:.0%} of the torque limit "
            f"{arm.torque_limit[i]:.1f} Nm"
        )
    return out


def require_safe(plans: list[ExcitationPlan], arm: ArmConfig) -> None:
    """Raise SafetyError (one line: the first violation, and how many more) if any plan crosses a limit."""
    violations = [v for p in plans for v in check_plan(p, arm)]
    if violations:
        more = f" (and {len(violations) - 1} more)" if len(violations) > 1 else ""
        raise SafetyError(f"excitation refused before moving: {violations[0]}{more}")


def plan_all(
    joints: list[int], theta0: npt.ArrayLike, arm: ArmConfig, spec: ExcitationSpec, period: float
) -> list[ExcitationPlan]:
    """Plans for `joints`, all checked; raises SafetyError before anything moves when one is unsafe."""
    plans = [plan_joint(j, theta0, arm, spec, period) for j in joints]
    require_safe(plans, arm)
    return plans
