"""Output stages: what turns one arm's torque reference tau_ref into the command its joints take.

All three sit behind one face, `OutputStage`:
- `VelocityOutput`: the admittance filter of eq. (6)-(7); cmd in rad/s. This paper, velocity-controlled arms.
- `TorqueOutput`: tau_cmd = tau_ref + tau_dis_hat (DOB); cmd in Nm. The original method, torque-controlled arms.
- `PositionOutput`: the admittance filter, then theta_cmd = theta_cmd_prev + dtheta_cmd T; cmd in rad.
  The extension to position-controlled arms the paper's conclusion mentions.

Every `step` returns a fresh array the caller may keep (it is what gets sent and recorded). A stage may serve
several arms at once (`make_output(..., arms=2)`: state and arrays (2, 6), one numpy call for both); `row(i)` is
then arm i's own stage, its state a view of that row.
"""

from __future__ import annotations

from typing import Literal, Protocol, runtime_checkable

import numpy as np
import numpy.typing as npt

from kinova_bcil.config import CalibrationConfig, GainsConfig
from kinova_bcil.control.admittance import Admittance
from kinova_bcil.control.dob import DisturbanceObserver
from kinova_bcil.control.filters import Array

Mode = Literal["velocity", "torque", "position"]


@runtime_checkable
class OutputStage(Protocol):
    """tau_ref (Nm) in, the arm's command out; theta (rad) and dtheta (rad/s) are the arm's responses now."""

    mode: Mode

    def reset(self, theta: Array, dtheta: Array) -> None: ...

    def step(self, tau_ref: Array, theta: Array, dtheta: Array) -> Array: ...

    def row(self, i: int) -> OutputStage:
        """Arm i's stage of a stage serving several arms; its state is a view of row i."""
        ...


class VelocityOutput:
    """dtheta_cmd = tau_ref / (M (s + omega)); the arm's own velocity servo rejects its disturbances."""

    mode: Mode = "velocity"

    def __init__(self, M: npt.ArrayLike, omega: float, period: float) -> None:
        self.admittance = Admittance(M, omega, period)

    def reset(self, theta: Array, dtheta: Array) -> None:
        # Start the virtual mass at the measured velocity so the first command does not jump.
        self.admittance.reset(dtheta)

    def step(self, tau_ref: Array, theta: Array, dtheta: Array) -> Array:
        return self.admittance.step(tau_ref).copy()

    def row(self, i: int) -> VelocityOutput:
        adm = self.admittance
        r = VelocityOutput(adm.M[i], adm.omega, adm.period)
        r.admittance = adm.row(i)
        return r


class TorqueOutput:
    """tau_cmd = tau_ref + tau_dis_hat: acceleration control by a DOB, so the joint acts as J ddtheta = tau_ref.

    tau_ref here is whatever the bilateral law gives; gravity, friction and the environment's reaction are all
    part of tau_dis and are compensated below g_DOB. The DOB sees the command of the previous cycle.
    """

    mode: Mode = "torque"

    def __init__(self, J: npt.ArrayLike, g_dob: float, period: float) -> None:
        self.dob = DisturbanceObserver(J, g_dob, period)
        self.tau_cmd_prev: Array = np.zeros(self.dob.J.shape)

    def reset(self, theta: Array, dtheta: Array) -> None:
        self.dob.reset(dtheta)
        self.tau_cmd_prev[...] = 0.0

    def step(self, tau_ref: Array, theta: Array, dtheta: Array) -> Array:
        tau_dis_hat = self.dob.step(self.tau_cmd_prev, dtheta)
        tau_cmd = tau_ref + tau_dis_hat
        self.tau_cmd_prev[...] = tau_cmd
        return tau_cmd

    def row(self, i: int) -> TorqueOutput:
        r = TorqueOutput(self.dob.J[i], self.dob.g, self.dob.lpf.period)
        r.dob = self.dob.row(i)
        r.tau_cmd_prev = self.tau_cmd_prev[i]
        return r

    @property
    def tau_dis_hat(self) -> Array:
        """The last disturbance estimate (Nm)."""
        return self.dob.tau_dis_hat


class PositionOutput:
    """theta_cmd[k] = theta_cmd[k-1] + dtheta_cmd[k] T, dtheta_cmd from the admittance filter.

    Drift: theta_cmd is integrated from the measured pose at `reset` and is never re-anchored while running, since
    re-anchoring would put a step into the command. It does not drift away from the arm in normal use: the bilateral
    law closes its position loop on the measured theta, so an error of the arm's position servo shows up in tau_ref
    and is corrected there. What could still grow is the lead of the command over a blocked or saturated arm (its
    servo cannot follow, the integral keeps running, and the arm would lurch when released), so the command is kept
    within `max_lead` (rad) of the measured theta: the integrator's anti-windup.
    """

    mode: Mode = "position"

    def __init__(self, M: npt.ArrayLike, omega: float, period: float, max_lead: float | None = 0.1) -> None:
        self.admittance = Admittance(M, omega, period)
        self.period = float(period)
        if max_lead is not None and not max_lead > 0:
            raise ValueError(f"max_lead must be positive or None, got {max_lead}")
        self.max_lead = max_lead
        self.theta_cmd: Array = np.zeros(self.admittance.M.shape)

    def reset(self, theta: Array, dtheta: Array) -> None:
        self.admittance.reset(dtheta)
        self.theta_cmd[...] = theta

    def step(self, tau_ref: Array, theta: Array, dtheta: Array) -> Array:
        dtheta_cmd = self.admittance.step(tau_ref)
        self.theta_cmd += dtheta_cmd * self.period
        if self.max_lead is not None:
            np.clip(self.theta_cmd, theta - self.max_lead, theta + self.max_lead, out=self.theta_cmd)
        return self.theta_cmd.copy()

    def row(self, i: int) -> PositionOutput:
        adm = self.admittance
        r = PositionOutput(adm.M[i], adm.omega, self.period, self.max_lead)
        r.admittance = adm.row(i)
        r.theta_cmd = self.theta_cmd[i]
        return r

    @property
    def dtheta_cmd(self) -> Array:
        """The admittance filter's last velocity command (rad/s)."""
        return self.admittance.y


def make_output(
    mode: Mode, gains: GainsConfig, calibration: CalibrationConfig, period: float, arms: int = 1
) -> OutputStage:
    """The output stage for `mode` with Table II gains (M, omega, g_DOB) and the calibration's J; with arms > 1,
    one stage for that many arms with the same gains, its arrays (arms, 6)."""
    def per_arm(x: Array) -> Array:
        return x if arms == 1 else np.tile(x, (arms, 1))

    if mode == "velocity":
        return VelocityOutput(per_arm(gains.arr("M")), gains.omega, period)
    if mode == "torque":
        return TorqueOutput(per_arm(calibration.arr("inertia")), gains.g_dob, period)
    if mode == "position":
        return PositionOutput(per_arm(gains.arr("M")), gains.omega, period)
    raise ValueError(f"unknown output mode {mode!r}: expected velocity, torque or position")
