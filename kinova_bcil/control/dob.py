"""The disturbance observer (DOB) of Ohnishi, Shibata and Murakami 1996, per joint, vectorised.

Sign convention (Ohnishi's): the joint obeys

    J ddtheta = tau_cmd - tau_dis

so tau_dis is everything that opposes the motor torque: load, gravity, friction, the reaction torque of the
environment, and the error of the nominal inertia J. The observer low-passes tau_dis = tau_cmd - J ddtheta with
cut-off g_DOB; written without any derivative of the velocity (g s/(s+g) = g - g^2/(s+g)) it reads

    tau_dis_hat = g/(s+g) [tau_cmd + J g dtheta] - J g dtheta,        g = g_DOB

and the compensated command tau_cmd = tau_ref + tau_dis_hat makes the joint behave as J ddtheta = tau_ref below
g_DOB. This is the acceleration control of the original (torque-controlled) bilateral method; `modes.TorqueOutput`
uses it. A body written as J ddtheta = tau_cmd + tau_ext has tau_dis = -tau_ext.

Discretisation: the low-pass of `filters.LowPass` (exact pole a = exp(-g T), zero at the origin). With that
low-pass, the velocity path -J g (1 - g/(s+g)) becomes -J g a (1 - z^-1)/(1 - a z^-1): the pseudo-derivative's
shape, but with a low-frequency gain g T a/(1 - a) ~ 1 - g T/2 instead of 1, which biases the estimate by
-0.5 % of J ddtheta at g = 10 rad/s, T = 1 ms (a body accelerating under tau_ref would be under-compensated).
So the velocity is weighted by k = (1 - a)/(a T) (= g (exp(g T) - 1)/(g T) ~ g (1 + g T/2)) instead of g:

    tau_dis_hat[k] = LowPass[tau_cmd + J k dtheta] - J k dtheta

which is exactly LowPass[tau_cmd - J (dtheta[k] - dtheta[k-1])/T], the low-passed torque balance, with the
derivative-free structure kept. For a rigid body integrated over the period with the command held, a constant
disturbance is then estimated as tau_dis (1 - exp(-g t)) without discretisation error.

The tau_cmd fed in at cycle k is the command that was applied over the previous period, the one that produced
the velocity measured now; feeding the command being computed would be an algebraic loop.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

from kinova_bcil.control.filters import Array, LowPass


class DisturbanceObserver:
    """tau_dis_hat from the torque command and the velocity.

    J: (6,) nominal inertia (kg m^2, Table I), or (n, 6) for n arms at once; g_dob: cut-off (rad/s); period: T (s).
    """

    def __init__(self, J: npt.ArrayLike, g_dob: float, period: float) -> None:
        self.J: Array = np.array(J, dtype=np.float64)
        if np.any(self.J <= 0) or not np.all(np.isfinite(self.J)):
            raise ValueError("nominal inertia J must be positive and finite on every joint")
        self.g = float(g_dob)
        self.lpf = LowPass(g_dob, period, self.J.shape)
        # The velocity weight k = (1 - a)/(a T), not g: unit gain on J ddtheta after discretisation (see above).
        self.k = (1.0 - self.lpf.a) / (self.lpf.a * float(period))
        self.Jg: Array = self.J * self.k
        self.tau_dis_hat: Array = np.zeros(self.J.shape)
        self._u: Array = np.zeros(self.J.shape)
        self._jgv: Array = np.zeros(self.J.shape)

    def reset(self, dtheta0: npt.ArrayLike = 0.0, tau_dis0: npt.ArrayLike = 0.0) -> None:
        """Start with the estimate tau_dis0 (Nm) at velocity dtheta0 (rad/s)."""
        jgv = self.Jg * np.asarray(dtheta0, dtype=np.float64)
        # The filter state is LowPass[...] = tau_dis_hat + J k dtheta.
        self.lpf.reset(np.asarray(tau_dis0, dtype=np.float64) + jgv)
        self.tau_dis_hat[...] = tau_dis0

    def row(self, i: int) -> DisturbanceObserver:
        """The observer of row i of a stacked (n, 6) one, its state a view of that row (see `filters`)."""
        r = DisturbanceObserver(self.J[i], self.g, self.lpf.period)  # see LowPass.row
        r.lpf, r.tau_dis_hat = self.lpf.row(i), self.tau_dis_hat[i]
        return r

    def step(self, tau_cmd_prev: Array, dtheta: Array) -> Array:
        """tau_cmd_prev: command applied over the last period (Nm); dtheta: velocity now (rad/s).

        Returns tau_dis_hat (Nm), the internal buffer.
        """
        np.multiply(self.Jg, dtheta, out=self._jgv)
        np.add(tau_cmd_prev, self._jgv, out=self._u)
        y = self.lpf.step(self._u)
        np.subtract(y, self._jgv, out=self.tau_dis_hat)
        return self.tau_dis_hat
