"""The admittance filter of eq. (6)-(7): dtheta_cmd = tau_ref / (M s + D) = tau_ref / (M (s + omega)), D = omega M.

It turns the four-channel law's torque reference into the velocity command a velocity-controlled arm takes.

Discretisation: the first-order lag 1/(M (s + omega)) with its pole mapped exactly, a = exp(-omega T):

    dtheta_cmd[k] = a dtheta_cmd[k-1] + (1 - a) / (M omega) tau_ref[k]

For a torque reference held constant over a period (which is what a sampled controller produces), this is the
exact solution of M ddtheta_cmd + D dtheta_cmd = tau_ref at the end of the period: the unit step response is
(1/(M omega)) (1 - exp(-omega (k + 1) T)) at cycle k with no discretisation error. The command issued at cycle k
is the virtual mass's velocity at the end of the period it is held for; a strict zero-order-hold form would
issue the value at the start instead and add one period of delay to a loop that already has the arm's own.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

from kinova_bcil.control.filters import Array, pole


class Admittance:
    """Per-joint virtual mass M (kg m^2) and damping D = omega M behind a torque reference.

    M: (6,) virtual masses (Table II), or (n, 6) for n arms at once; omega: cut-off (rad/s, 30 in Table II);
    period: T (s).
    """

    def __init__(self, M: npt.ArrayLike, omega: float, period: float) -> None:
        self.M: Array = np.array(M, dtype=np.float64)
        if np.any(self.M <= 0) or not np.all(np.isfinite(self.M)):
            raise ValueError("virtual mass M must be positive and finite on every joint")
        self.omega = float(omega)
        self.period = float(period)
        self.a = pole(omega, period)
        # Per-joint input gain (1 - a)/(M omega): the DC gain is 1/D exactly.
        self.b: Array = (1.0 - self.a) / (self.M * self.omega)
        self.D: Array = self.omega * self.M
        self.y: Array = np.zeros(self.M.shape)
        self._tmp: Array = np.zeros(self.M.shape)

    def reset(self, dtheta0: npt.ArrayLike = 0.0) -> None:
        """Start the virtual mass moving at dtheta0 (rad/s); the measured velocity gives a bumpless start."""
        self.y[...] = np.asarray(dtheta0, dtype=np.float64)

    def row(self, i: int) -> Admittance:
        """The filter of row i of a stacked (n, 6) one, its state a view of that row (see `filters`)."""
        r = Admittance(self.M[i], self.omega, self.period)  # see LowPass.row
        r.y = self.y[i]
        return r

    def step(self, tau_ref: Array) -> Array:
        """One period: tau_ref (Nm) in, dtheta_cmd (rad/s) out (the internal buffer; copy it to keep it)."""
        np.multiply(self.y, self.a, out=self.y)
        np.multiply(tau_ref, self.b, out=self._tmp)
        np.add(self.y, self._tmp, out=self.y)
        return self.y
