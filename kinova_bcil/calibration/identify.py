"""Least-squares identification of one joint from an excitation run: arrays in, arrays out, no I/O.

With every other joint held, joint i rotates its distal subtree about an axis fixed in space, and its torque is

    tau_raw = J ddtheta + D dtheta + Fc sign(dtheta) + a cos(theta) + b sin(theta) + c

- J is the mass-matrix diagonal M_ii. It does not depend on theta_i (turning a body about an axis does not change
  its inertia about that axis), so it is constant along the run, and there is no Coriolis term
  (1/2 dM_ii/dtheta_i dtheta_i^2 = 0).
- The gravity torque of a body turning about a fixed axis is exactly a sinusoid of the angle:
  -d/dtheta (m g . R(theta) r) = a cos(theta) + b sin(theta), for any axis orientation (a vertical axis gives
  a = b = 0; a tilted one only shrinks the amplitude). No constant comes from gravity, so c absorbs what is
  constant: the torque sensor's offset, and any steady load.
- sign(dtheta) is the Coulomb model; a real joint (and the simulator, Fc tanh(dtheta / 0.01 rad/s)) rounds it
  near zero speed, which the fit sees as a small residual.

Signal path (offline, so zero-phase): acceleration is the pseudo-derivative of the reported velocity, i.e. the
backward difference low-passed; every regressor column and the torque go through the same first-order low-pass
forward and then backward, so gains and phases match (filtering both sides of a linear equation with one linear
filter keeps it true, and the nonlinear columns sign, cos, sin are formed before filtering). The backward
difference (dtheta[k] - dtheta[k-1]) / T is the mean acceleration over the period in which tau[k] acted, so the
two are aligned to the sample.

Uncertainty: the residual variance times (A^T A)^-1 assumes independent residuals; filtered samples are not
independent, so the covariance is inflated by the residual's integrated autocorrelation time (N / N_eff). That
is still an approximation (the regressors are coloured too) and it does not cover model error (bias).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt

from kinova_bcil.control.filters import LowPass, PseudoDerivative
from kinova_bcil.errors import BcilError

Array = npt.NDArray[np.float64]

PARAMS = ("J", "D", "Fc", "a", "b", "c")


class IdentificationError(BcilError):
    """An excitation run cannot be fitted (too short, not excited, not finite)."""


@dataclass(slots=True)
class JointFit:
    """One joint's estimates (SI units: kg m^2, Nm s/rad, Nm, Nm, Nm, Nm) with standard errors and fit quality."""

    joint: int
    J: float
    D: float
    Fc: float
    a: float  # gravity: cos(theta) coefficient (Nm)
    b: float  # gravity: sin(theta) coefficient (Nm)
    c: float  # constant: sensor offset and steady load (Nm)
    stderr: dict[str, float]
    r2: float
    residual_rms: float  # Nm
    n_samples: int
    n_eff: float  # effective number of independent samples behind the standard errors
    cond: float  # condition number of the scaled regressor matrix
    residual: Array = field(repr=False, default_factory=lambda: np.zeros(0))

    def values(self) -> dict[str, float]:
        return {p: float(getattr(self, p)) for p in PARAMS}


def _forward_backward(cols: Array, cutoff: float, period: float) -> Array:
    """The first-order low-pass run forward, then backward over time: zero phase, gain 1/(1 + (w/g)^2)."""
    lp = LowPass(cutoff, period, (cols.shape[1],))
    out = np.empty_like(cols)
    lp.reset(cols[0])
    for k in range(len(cols)):
        out[k] = lp.step(cols[k])
    lp.reset(out[-1])
    for k in range(len(cols) - 1, -1, -1):
        out[k] = lp.step(out[k])
    return out


def _acceleration(dtheta: Array, cutoff: float, period: float) -> Array:
    """The pseudo-derivative of the velocity, run forward then the same low-pass backward (zero phase)."""
    pd = PseudoDerivative(cutoff, period, (1,))
    pd.reset(dtheta[:1], 0.0)
    fwd = np.empty(len(dtheta))
    x = np.empty(1)
    for k in range(len(dtheta)):
        x[0] = dtheta[k]
        fwd[k] = pd.step(x)[0]
    lp = LowPass(cutoff, period, (1,))
    lp.reset(fwd[-1:])
    out = np.empty_like(fwd)
    for k in range(len(fwd) - 1, -1, -1):
        x[0] = fwd[k]
        out[k] = lp.step(x)[0]
    return out


def _integrated_autocorrelation(r: Array) -> float:
    """1 + 2 sum rho_k over lags until the autocorrelation first drops below 0.05 (N / N_eff)."""
    n = len(r)
    x = r - r.mean()
    f = np.fft.rfft(x, 2 * n)
    acf = np.fft.irfft(f * np.conj(f))[:n]
    if acf[0] <= 0:
        return 1.0
    rho = acf / acf[0]
    below = np.nonzero(rho < 0.05)[0]
    m = int(below[0]) if len(below) else n
    return float(max(1.0, 1.0 + 2.0 * rho[1:m].sum()))


def identify_joint(
    theta: npt.ArrayLike,
    dtheta: npt.ArrayLike,
    tau_raw: npt.ArrayLike,
    period: float,
    cutoff: float = 50.0,
    joint: int = 0,
    trim: float | None = None,
    min_speed: float = 0.05,
) -> JointFit:
    """Fit one joint's model to its recorded angle (rad), velocity (rad/s) and raw torque (Nm), sampled every
    `period` s. `cutoff` (rad/s) is the low-pass of the zero-phase filter and of the pseudo-derivative; `trim`
    (s, default 5 time constants) is dropped at both ends, where the filters start."""
    th = np.asarray(theta, dtype=np.float64).ravel()
    v = np.asarray(dtheta, dtype=np.float64).ravel()
    tau = np.asarray(tau_raw, dtype=np.float64).ravel()
    if not th.shape == v.shape == tau.shape:
        raise IdentificationError(f"joint {joint}: theta, dtheta and tau_raw differ in length")
    if not (np.all(np.isfinite(th)) and np.all(np.isfinite(v)) and np.all(np.isfinite(tau))):
        raise IdentificationError(f"joint {joint}: the recording holds non-finite samples")
    n_trim = round((5.0 / cutoff if trim is None else trim) / period)
    n = len(th)
    if n - 2 * n_trim < 10 * len(PARAMS):
        raise IdentificationError(f"joint {joint}: {n} samples are too few to fit {len(PARAMS)} parameters")
    if float(np.ptp(v)) <= 0.0:
        raise IdentificationError(f"joint {joint}: the joint did not move; nothing to identify")
    acc = _acceleration(v, cutoff, period)
    v_f = _forward_backward(v[:, None], cutoff, period)[:, 0]
    th0 = float(th[0])
    # cos/sin about the start angle span the same functions as cos/sin(theta) but stay well conditioned
    # over the short arc the joint sweeps; converted back below.
    raw = np.column_stack([v, np.sign(v_f), np.cos(th - th0), np.sin(th - th0), np.ones(n), tau])
    filt = _forward_backward(raw, cutoff, period)
    keep = np.zeros(n, dtype=bool)
    keep[n_trim : n - n_trim] = True
    if min_speed > 0:
        # Near zero speed no Coulomb model is right (a real joint sticks and breaks away; the simulator's
        # friction is smooth and one period late), and the filter spreads that error over its own support:
        # drop samples within that support of a slow one.
        slow = (np.abs(v) < min_speed).astype(np.float64)
        w = max(1, round(1.0 / (cutoff * period)))
        near = np.convolve(slow, np.ones(2 * w + 1), mode="same") > 0
        keep &= ~near
    if keep.sum() < 10 * len(PARAMS):
        raise IdentificationError(
            f"joint {joint}: only {int(keep.sum())} samples above {min_speed} rad/s; the run was not exciting"
        )
    A = np.column_stack([acc, filt[:, :5]])[keep]
    y = filt[keep, 5]
    scale = np.sqrt((A**2).mean(axis=0))
    if np.any(scale == 0):
        raise IdentificationError(f"joint {joint}: a regressor is identically zero; the run was not exciting")
    As = A / scale
    xs, *_ = np.linalg.lstsq(As, y, rcond=None)
    x = xs / scale
    res = y - A @ x
    m, p = A.shape
    rss = float(res @ res)
    sigma2 = rss / max(m - p, 1)
    tau_int = _integrated_autocorrelation(res)
    cov_s = np.linalg.pinv(As.T @ As) * sigma2 * tau_int
    se = np.sqrt(np.maximum(np.diag(cov_s), 0.0)) / scale
    sst = float(((y - y.mean()) ** 2).sum())
    r2 = 1.0 - rss / sst if sst > 0 else 0.0
    J, D, Fc, a0, b0, c = (float(z) for z in x)
    # a0 cos(th - th0) + b0 sin(th - th0) = a cos th + b sin th
    ct, st = np.cos(th0), np.sin(th0)
    a = a0 * ct - b0 * st
    b = a0 * st + b0 * ct
    se_a = float(np.hypot(se[3] * ct, se[4] * st))
    se_b = float(np.hypot(se[3] * st, se[4] * ct))
    return JointFit(
        joint=joint,
        J=J,
        D=D,
        Fc=Fc,
        a=float(a),
        b=float(b),
        c=c,
        stderr={"J": float(se[0]), "D": float(se[1]), "Fc": float(se[2]), "a": se_a, "b": se_b, "c": float(se[5])},
        r2=float(r2),
        residual_rms=float(np.sqrt(rss / m)),
        n_samples=m,
        n_eff=float(m / tau_int),
        cond=float(np.linalg.cond(As)),
        residual=res,
    )
