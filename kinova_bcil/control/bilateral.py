"""The four-channel bilateral law of eq. (2)-(3), and its autonomous form eq. (8).

For one side ("self", the arm being commanded; "other", its partner):

    tau_ref_self = J (Kp (theta_other - theta_self) + Kd (dtheta_other - dtheta_self)) - Kf (tau_self + tau_other)

The s of J (Kp + Kd s) acts on the angle difference through the velocity responses, which the paper obtains by
pseudo-differentiating the encoder angles (g = 20 rad/s in Table II).

Sign conventions: theta, dtheta, tau are the arm's responses in the Kinova joint convention; tau is the
gravity-free joint torque, the torque the joint exerts on the outside world. An operator pushing the master along
+theta therefore makes tau_m negative, and tau_ref_m = -Kf (tau_m + tau_s) is positive: the master moves with the
push, and the slave (same force term) moves the same way. When the slave presses on the environment along +theta
the environment pushes back, tau_s is positive, and both references fall: the operator feels the contact. Force
balance tau_m + tau_s -> 0 is the law's force goal (action and reaction); theta_m - theta_s -> 0 its position goal.

Eq. (8): in autonomous operation the master's responses are the network's prediction theta_m_hat, dtheta_m_hat,
tau_m_hat; the slave's law is unchanged. The prediction carries its own dtheta, so it is not pseudo-differentiated.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal, NamedTuple

import numpy as np
import numpy.typing as npt

from kinova_bcil.config import CalibrationConfig, GainsConfig
from kinova_bcil.control.filters import Array, PseudoDerivative
from kinova_bcil.control.modes import Mode, OutputStage, make_output
from kinova_bcil.types import N_JOINTS

VelocitySource = Literal["pseudo", "arm"]


def four_channel(
    J: Array,
    kp: Array,
    kd: Array,
    kf: Array,
    theta_self: Array,
    dtheta_self: Array,
    tau_self: Array,
    theta_other: Array,
    dtheta_other: Array,
    tau_other: Array,
) -> Array:
    """Eq. (2)-(3) for one side: the torque reference (Nm) of the arm `self`. All arguments are (6,) arrays."""
    return J * (kp * (theta_other - theta_self) + kd * (dtheta_other - dtheta_self)) - kf * (tau_self + tau_other)


@dataclass(slots=True)
class Responses:
    """The responses one side of the law used: theta (rad), dtheta (rad/s), tau (Nm)."""

    theta: Array
    dtheta: Array
    tau: Array


@dataclass(slots=True)
class BilateralOutput:
    """One cycle of the bilateral controller; every array is fresh and may be kept."""

    tau_ref_m: Array  # Nm
    tau_ref_s: Array  # Nm
    cmd_m: Array  # rad/s (velocity), Nm (torque) or rad (position)
    cmd_s: Array
    res_m: Responses
    res_s: Responses


class SlaveOutput(NamedTuple):
    """One cycle of eq. (8): the slave's torque reference (Nm), its command, and the slave responses used."""

    tau_ref_s: Array
    cmd_s: Array
    res_s: Responses


class BilateralController:
    """Four-channel bilateral control of a master and a slave arm, with a selectable output stage.

    gains: Table II (Kp, Kd, Kf, M, omega, g, g_DOB, mode); calibration: J = calibration.inertia;
    period: control period T (s); velocity_source: "pseudo" (pseudo-derivative of theta with cut-off g, as the
    paper) or "arm" (the arm's reported dtheta); mode: overrides gains.mode for both arms.
    """

    def __init__(
        self,
        gains: GainsConfig,
        calibration: CalibrationConfig,
        period: float,
        velocity_source: VelocitySource = "pseudo",
        mode: Mode | None = None,
    ) -> None:
        if velocity_source not in ("pseudo", "arm"):
            raise ValueError(f"velocity_source must be 'pseudo' or 'arm', got {velocity_source!r}")
        self.period = float(period)
        self.velocity_source: VelocitySource = velocity_source
        self.mode: Mode = gains.mode if mode is None else mode
        self.J: Array = calibration.arr("inertia")
        self.kp: Array = gains.arr("kp")
        self.kd: Array = gains.arr("kd")
        self.kf: Array = gains.arr("kf")
        # J Kp and J Kd premultiplied: two fewer multiplications per side per cycle.
        self._jkp: Array = self.J * self.kp
        self._jkd: Array = self.J * self.kd
        # Both arms' filter and output stage as one (2, 6) block, row 0 the master's and row 1 the slave's: in
        # teleoperation each numpy call serves both arms. pd_m, pd_s, out_m, out_s are the rows' own faces (views
        # of the same state), which reset() and the slave-only law of eq. (8) use.
        self._pd = PseudoDerivative(gains.g, period, (2, N_JOINTS))
        self._out: OutputStage = make_output(self.mode, gains, calibration, period, arms=2)
        self.pd_m, self.pd_s = self._pd.row(0), self._pd.row(1)
        self.out_m: OutputStage = self._out.row(0)
        self.out_s: OutputStage = self._out.row(1)

    def reset(
        self,
        theta_m: npt.ArrayLike,
        dtheta_m: npt.ArrayLike,
        theta_s: npt.ArrayLike,
        dtheta_s: npt.ArrayLike,
    ) -> None:
        """Start from the arms' measured state (call before the first step and after any pause)."""
        th_m = np.asarray(theta_m, dtype=np.float64)
        th_s = np.asarray(theta_s, dtype=np.float64)
        dth_m = np.asarray(dtheta_m, dtype=np.float64)
        dth_s = np.asarray(dtheta_s, dtype=np.float64)
        self.pd_m.reset(th_m, dth_m)
        self.pd_s.reset(th_s, dth_s)
        self.out_m.reset(th_m, dth_m)
        self.out_s.reset(th_s, dth_s)

    def _velocity(self, pd: PseudoDerivative, theta: Array, dtheta: Array) -> Array:
        # The pseudo-derivative runs even when the arm's velocity is used, so switching source is bumpless.
        v = pd.step(theta)
        return v.copy() if self.velocity_source == "pseudo" else np.array(dtheta, dtype=np.float64)

    def _law(self, th_self: Array, dth_self: Array, th_other: Array, dth_other: Array, tau_sum: Array) -> Array:
        # four_channel() with J Kp, J Kd premultiplied; tau_sum = tau_m + tau_s is shared by both sides.
        return self._jkp * (th_other - th_self) + self._jkd * (dth_other - dth_self) - self.kf * tau_sum

    def _both(self, theta_m: Array, dtheta_m: Array, tau_m: Array, theta_s: Array, dtheta_s: Array, tau_s: Array
              ) -> tuple[Array, Array, Array]:
        """Both arms' theta, tau and dtheta as (2, 6) blocks, row 0 the master's, the pseudo-derivative stepped.

        The blocks are fresh each cycle, so the rows handed out may be kept; the pseudo-derivative runs even when
        the arm's velocity is used, so switching source is bumpless."""
        th = np.array((theta_m, theta_s), dtype=np.float64)
        t = np.array((tau_m, tau_s), dtype=np.float64)
        v = self._pd.step(th)
        dth = v.copy() if self.velocity_source == "pseudo" else np.array((dtheta_m, dtheta_s), dtype=np.float64)
        return th, t, dth

    def step(
        self,
        theta_m: Array,
        dtheta_m: Array,
        tau_m: Array,
        theta_s: Array,
        dtheta_s: Array,
        tau_s: Array,
    ) -> BilateralOutput:
        """One control period of teleoperation (eq. (2)-(3) and the output stages), from both arms' responses."""
        th, t, dth = self._both(theta_m, dtheta_m, tau_m, theta_s, dtheta_s, tau_s)
        th_m, th_s, dth_m, dth_s, t_m, t_s = th[0], th[1], dth[0], dth[1], t[0], t[1]
        # the slave's position and velocity terms are the master's negated, exactly (IEEE negation and rounding
        # are symmetric), so eq. (2)-(3) cost one evaluation of them instead of two
        pd_m = self._jkp * (th_s - th_m) + self._jkd * (dth_s - dth_m)
        f = self.kf * (t_m + t_s)
        tau_ref = np.empty((2, N_JOINTS))
        tau_ref_m, tau_ref_s = tau_ref[0], tau_ref[1]
        np.subtract(pd_m, f, out=tau_ref_m)
        np.negative(pd_m, out=tau_ref_s)
        np.subtract(tau_ref_s, f, out=tau_ref_s)
        cmd = self._out.step(tau_ref, th, dth)
        return BilateralOutput(
            tau_ref_m, tau_ref_s, cmd[0], cmd[1], Responses(th_m, dth_m, t_m), Responses(th_s, dth_s, t_s)
        )

    def step_shared(
        self,
        theta_m: Array,
        dtheta_m: Array,
        tau_m: Array,
        theta_s: Array,
        dtheta_s: Array,
        tau_s: Array,
        hat: tuple[Array, Array, Array],
        share: float,
    ) -> BilateralOutput:
        """One period of teleoperation in which the slave's law sees a mix of the master and a prediction of it.

        The master's law is eq. (2) as in `step`; the slave's, eq. (3) with the master's responses replaced by
        (1 - share) * master + share * hat: share = 0 is `step` exactly, share = 1 the slave's law of play (eq. (8))
        while the operator, on the master, still feels the slave. Recording such runs is DAgger's mixed policy
        (Ross et al. 2011): the slave visits the states a policy leads it to, and the master records the operator's
        answer to them.

        :param hat: the predicted master response (theta rad, dtheta rad/s, tau Nm), each (6,).
        :param share: the prediction's share in the slave's reference, 0 to 1.
        :returns: as `step`; res_m is the real master's response (the label), res_s the slave's.
        """
        th, t, dth = self._both(theta_m, dtheta_m, tau_m, theta_s, dtheta_s, tau_s)
        th_m, th_s, dth_m, dth_s, t_m, t_s = th[0], th[1], dth[0], dth[1], t[0], t[1]
        tau_ref = np.empty((2, N_JOINTS))
        tau_ref[0] = self._law(th_m, dth_m, th_s, dth_s, t_m + t_s)
        th_r = th_m + share * (hat[0] - th_m)
        dth_r = dth_m + share * (hat[1] - dth_m)
        t_r = t_m + share * (hat[2] - t_m)
        tau_ref[1] = self._law(th_s, dth_s, th_r, dth_r, t_r + t_s)
        cmd = self._out.step(tau_ref, th, dth)
        return BilateralOutput(
            tau_ref[0], tau_ref[1], cmd[0], cmd[1], Responses(th_m, dth_m, t_m), Responses(th_s, dth_s, t_s)
        )

    def step_slave(
        self,
        theta_m_hat: Array,
        dtheta_m_hat: Array,
        tau_m_hat: Array,
        theta_s: Array,
        dtheta_s: Array,
        tau_s: Array,
    ) -> SlaveOutput:
        """One control period of eq. (8): the slave's law with the network's predicted master responses."""
        th_s = np.array(theta_s, dtype=np.float64)
        t_s = np.array(tau_s, dtype=np.float64)
        dth_s = self._velocity(self.pd_s, th_s, dtheta_s)
        tau_sum = tau_m_hat + t_s
        tau_ref_s = self._law(th_s, dth_s, theta_m_hat, dtheta_m_hat, tau_sum)
        cmd_s = self.out_s.step(tau_ref_s, th_s, dth_s)
        return SlaveOutput(tau_ref_s, cmd_s, Responses(th_s, dth_s, t_s))
