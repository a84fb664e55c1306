"""Discrete first-order filters: the low-pass g/(s+g) and the pseudo-derivative g s/(s+g).

Discretisation (the same for every first-order block in `control/`): the pole is mapped exactly,
z = exp(-g T), and the zero of the step-invariant (zero-order-hold) form is moved to the origin, so the
output of cycle k already responds to the input of cycle k:

    low-pass:          y[k] = a y[k-1] + (1 - a) x[k],                  a = exp(-g T)
    pseudo-derivative: y[k] = a y[k-1] + (1 - a) (x[k] - x[k-1]) / T

Why this one:
- The pole is exact, so the time constant 1/g is exact whatever g T is. Backward Euler's pole 1/(1 + g T) is a
  cut-off of ln(1 + g T)/T: 1 % low at g = 20 rad/s, T = 1 ms, 2-4 % low at the 250-500 Hz a real Gen2
  reaches; Tustin keeps the cut-off only where it is prewarped and adds a zero at Nyquist.
- The DC gain is exactly 1 (low-pass) and the low-frequency gain exactly s (pseudo-derivative).
- For an input held constant over each period, y[k] is the exact continuous response at the end of that
  period: the step response is exact, which is what the admittance filter needs (see `admittance.py`).
- It adds no extra sample of delay, and the pseudo-derivative is the low-pass applied to the backward
  difference, the form motion-control code (Ohnishi's school among it) has long used. Against the continuous
  filters, at T = 1 ms and omega <= 100 rad/s: the pseudo-derivative's gain error is below 1e-8 and its phase
  error about -g omega T^2 / 12 (2e-4 rad at 100 rad/s): the low-pass's half-sample lead (the zero at the
  origin) cancels the backward difference's half-sample lag. The low-pass alone leads by about omega T / 2
  (0.01 rad at omega = g = 20 rad/s) with a gain error below 1e-4 up to 50 rad/s.

The state has the shape given to the constructor ((6,) for one arm, (2, 6) for two arms filtered by the same numpy
calls; `reset` with an array of another shape changes it); `step` writes into a preallocated buffer and returns it,
so callers that keep the value across cycles must copy it. `row(i)` of a stacked filter is the filter of row i
alone: its state is a view of that row, so stepping either one advances the same numbers.
"""

from __future__ import annotations

import math

import numpy as np
import numpy.typing as npt

Array = npt.NDArray[np.float64]


def pole(cutoff: float, period: float) -> float:
    """The exactly mapped discrete pole exp(-cutoff * period) of a first-order lag with that cut-off (rad/s)."""
    if not cutoff > 0 or not math.isfinite(cutoff):
        raise ValueError(f"cut-off must be positive and finite, got {cutoff}")
    if not period > 0 or not math.isfinite(period):
        raise ValueError(f"period must be positive and finite, got {period}")
    return math.exp(-cutoff * period)


class LowPass:
    """g/(s+g), discretised with the exact pole: y[k] = a y[k-1] + (1 - a) x[k].

    cutoff: g (rad/s); period: T (s); shape: the state's shape, (6,) for one arm.
    """

    def __init__(self, cutoff: float, period: float, shape: tuple[int, ...] = (6,)) -> None:
        self.cutoff = float(cutoff)
        self.period = float(period)
        self.a = pole(cutoff, period)
        self.b = 1.0 - self.a
        self.y: Array = np.zeros(shape)
        self._tmp: Array = np.zeros(shape)

    def reset(self, x0: npt.ArrayLike = 0.0) -> None:
        """Start at rest at x0: the output is x0 and stays there while the input is x0."""
        x = np.asarray(x0, dtype=np.float64)
        if x.ndim and x.shape != self.y.shape:
            self.y = np.zeros(x.shape)
            self._tmp = np.zeros(x.shape)
        self.y[...] = x

    def row(self, i: int) -> LowPass:
        """The filter of row i of a stacked state (see the module's docstring)."""
        # built through __init__ and its state arrays then swapped for views (copy.copy would work too, but reading
        # an instance's __dict__ makes CPython drop its fast attribute access, for the original as well)
        r = LowPass(self.cutoff, self.period, self.y.shape[1:])
        r.y = self.y[i]
        return r

    def step(self, x: Array) -> Array:
        """One period: feed x, return y (the internal buffer; copy it to keep it)."""
        # y = a y + b x, in place: no allocation at 1 kHz.
        np.multiply(self.y, self.a, out=self.y)
        np.multiply(x, self.b, out=self._tmp)
        np.add(self.y, self._tmp, out=self.y)
        return self.y


class PseudoDerivative:
    """g s/(s+g): the low-pass above applied to the backward difference (x[k] - x[k-1]) / T.

    This is how the paper obtains angular-velocity responses from encoder angles (g = 20 rad/s in Table II).
    cutoff: g (rad/s); period: T (s); shape: the state's shape, (6,) for one arm.
    """

    def __init__(self, cutoff: float, period: float, shape: tuple[int, ...] = (6,)) -> None:
        self.cutoff = float(cutoff)
        self.period = float(period)
        self.a = pole(cutoff, period)
        # (1 - a)/T rather than g: the low-frequency gain is then exactly 1 (rad/s per rad/s), where g would
        # overstate every velocity by gT/(1 - exp(-gT)) - 1 (1 % at g = 20 rad/s, T = 1 ms).
        self.b = (1.0 - self.a) / self.period
        self.y: Array = np.zeros(shape)
        self.x_prev: Array = np.zeros(shape)
        self._tmp: Array = np.zeros(shape)

    def reset(self, x0: npt.ArrayLike = 0.0, dx0: npt.ArrayLike = 0.0) -> None:
        """Start at x0 moving at dx0 (rad/s); dx0 = 0 for a joint at rest."""
        x = np.asarray(x0, dtype=np.float64)
        if x.ndim and x.shape != self.y.shape:
            self.y = np.zeros(x.shape)
            self.x_prev = np.zeros(x.shape)
            self._tmp = np.zeros(x.shape)
        self.x_prev[...] = x
        self.y[...] = np.asarray(dx0, dtype=np.float64)

    def row(self, i: int) -> PseudoDerivative:
        """The filter of row i of a stacked state (see the module's docstring)."""
        r = PseudoDerivative(self.cutoff, self.period, self.y.shape[1:])  # see LowPass.row
        r.y, r.x_prev = self.y[i], self.x_prev[i]
        return r

    def step(self, x: Array) -> Array:
        """One period: feed x (e.g. theta, rad), return its filtered derivative (the internal buffer)."""
        np.subtract(x, self.x_prev, out=self._tmp)
        self.x_prev[...] = x
        np.multiply(self._tmp, self.b, out=self._tmp)
        np.multiply(self.y, self.a, out=self.y)
        np.add(self.y, self._tmp, out=self.y)
        return self.y
