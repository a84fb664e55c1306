"""Least-squares identification of one joint from an excitation run: arrays in, arrays out, no I/O.

With every other joint held, joint i rotates its distal subtree about an axis fixed in space, and its torque is

    tau_raw - g(theta) = J ddtheta + D dtheta + Fc sign(dtheta) + c + sum_j M_ij ddtheta_j

with g the joint's gravity torque from the model identified over static poses (`gravity_base.py`), valid in
every pose, so the fit carries no gravity terms of its own.

- J is the mass-matrix diagonal M_ii. It does not depend on theta_i (turning a body about an axis does not change
  its inertia about that axis), so it is constant along the run, and there is no Coriolis term
  (1/2 dM_ii/dtheta_i dtheta_i^2 = 0).
- c absorbs what is constant: the torque sensor's offset, and any steady load.
- The held joints j are held by their velocity servos, not locked: joint i's motion makes them deflect a little,
  and their acceleration reaches joint i through the off-diagonal inertia M_ij. The servo's response lags joint
  i's acceleration, so part of it is in phase with dtheta_i: left out of the model, it reads as viscous friction
  (+1..+7 % on D in the simulator, ~0 on J). `held_dtheta` adds one column per held joint, ddtheta_j, with a
  constant coefficient (the held joints barely move; M_ij changes little over the short arc). The held joints
  all answer the same excitation, so these columns are nearly collinear: their sum removes the bias, but each
  coefficient is not a usable estimate of M_ij (in the simulator they come out 10x or more the true M_ij).
  Columns that cannot matter are left out (`held_inertia`, `coupling_threshold`), as they only add variance.
- sign(dtheta) is the Coulomb model; a real joint (and the simulator, Fc tanh(dtheta / 0.01 rad/s)) rounds it
  near zero speed, which the fit sees as a small residual.

Timing model (which instant each recorded column of row k represents). theta[k] and dtheta[k] are the state at
the end of period k, t_k. tau_raw[k] is the drive torque: computed from the state at t_{k-1}, held (zero-order
hold) over [t_{k-1}, t_k], and reported with the state at t_k. It balances the motion averaged over that period,
so it belongs to the middle of the period, `sensor_delay` = 0.5 periods before t_k. Every state column is moved
to that instant by linear interpolation between samples (theta[k] - 0.5 (theta[k] - theta[k-1]) for the default);
the backward difference (dtheta[k] - dtheta[k-1]) / T is already centred there, so the acceleration moves by
sensor_delay - 0.5. Left at t_k, the angle makes the gravity column half a period early: gravity's slope dg/dtheta
times T/2 then reads as viscous friction (-2..+2 % on D in the simulator, joint 1 the most). A backend whose
sensor is sampled at another instant (a torque sensor read with the state, a bus delay of whole periods) sets
`sensor_delay` accordingly.

Signal path (offline, so zero-phase): acceleration is the pseudo-derivative of the reported velocity, i.e. the
backward difference low-passed; every regressor column and the torque go through the same first-order low-pass
forward and then backward, so gains and phases match (filtering both sides of a linear equation with one linear
filter keeps it true, and the nonlinear column sign is formed before filtering).

Uncertainty: the residual variance times (A^T A)^-1 assumes independent residuals; filtered samples are not
independent, so the covariance is inflated by the residual's integrated autocorrelation time (N / N_eff). That
is still an approximation (the regressors are coloured too) and it does not cover model error (bias).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
import numpy.typing as npt

from kinova_bcil.control.filters import LowPass, PseudoDerivative
from kinova_bcil.errors import BcilError

Array = npt.NDArray[np.float64]

PARAMS = ("J", "D", "Fc", "c")


class IdentificationError(BcilError):
    """An excitation run cannot be fitted (too short, not excited, not finite)."""


@dataclass(slots=True)
class JointFit:
    """One joint's estimates (SI units: kg m^2, Nm s/rad, Nm, Nm) with standard errors and fit quality."""

    joint: int
    J: float
    D: float
    Fc: float
    c: float  # constant: sensor offset and steady load (Nm)
    stderr: dict[str, float]
    r2: float
    residual_rms: float  # Nm
    n_samples: int
    n_eff: float  # effective number of independent samples behind the standard errors
    cond: float  # condition number of the scaled regressor matrix
    residual: Array = field(repr=False, default_factory=lambda: np.zeros(0))
    # Coefficient (kg m^2) of each held joint j's acceleration that entered the fit, and its standard error.
    # Nearly collinear columns: together they absorb the held joints' coupling, one alone is not M_ij.
    coupling: dict[int, float] = field(default_factory=dict)
    coupling_stderr: dict[int, float] = field(default_factory=dict)
    # Friction parameters the free fit put below zero (no physical friction is negative), held at 0 with the rest
    # refitted: parameter -> the free fit's value. Their standard errors stay the free fit's.
    held_at_zero: dict[str, float] = field(default_factory=dict)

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
    """The pseudo-derivative of each velocity column (n, m), run forward then the same low-pass backward (zero
    phase). All columns go through one pass: the loop is over samples, so columns come almost free."""
    n, m = dtheta.shape
    pd = PseudoDerivative(cutoff, period, (m,))
    pd.reset(dtheta[0], np.zeros(m))
    fwd = np.empty_like(dtheta)
    for k in range(n):
        fwd[k] = pd.step(dtheta[k])
    lp = LowPass(cutoff, period, (m,))
    lp.reset(fwd[-1])
    out = np.empty_like(fwd)
    for k in range(n - 1, -1, -1):
        out[k] = lp.step(fwd[k])
    return out


def _delay(x: Array, samples: float) -> Array:
    """x moved `samples` periods later in time (x(t_k - samples T)) by linear interpolation between samples;
    negative values move it earlier. The first/last sample is held where the neighbour is missing."""
    if samples == 0.0:
        return x
    whole = int(np.floor(samples))
    frac = samples - whole
    n = len(x)
    idx = np.clip(np.arange(n) - whole, 0, n - 1)
    prev = np.clip(idx - 1, 0, n - 1)
    return (1.0 - frac) * x[idx] + frac * x[prev]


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


def keep_mask(v: Array, n_trim: int, cutoff: float, period: float, min_speed: float) -> npt.NDArray[np.bool_]:
    """The samples a fit uses: `n_trim` dropped at both ends (where the filters start), and every sample within
    the filter's support of one where the moving joint's speed |v| (rad/s) is below `min_speed`."""
    n = len(v)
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
    return keep


def identify_joint(
    theta: npt.ArrayLike,
    dtheta: npt.ArrayLike,
    tau_raw: npt.ArrayLike,
    period: float,
    cutoff: float = 50.0,
    *,
    gravity: npt.ArrayLike,
    joint: int = 0,
    trim: float | None = None,
    min_speed: float = 0.05,
    held_dtheta: npt.ArrayLike | None = None,
    held_joints: Sequence[int] | None = None,
    sensor_delay: float = 0.5,
    held_inertia: Sequence[float] | None = None,
    coupling_threshold: float = 0.05,
) -> JointFit:
    """Fit one joint's model to its recorded angle (rad), velocity (rad/s) and raw torque (Nm), sampled every
    `period` s, with `gravity` (Nm) the joint's gravity torque at each sample's pose. `cutoff` (rad/s) is the
    low-pass of the zero-phase filter and of the pseudo-derivative; `trim` (s, default 5 time constants) is dropped
    at both ends, where the filters start.

    held_dtheta: (n, m) velocities of the held joints (rad/s), named by `held_joints` (default 0..m-1), for the
    coupling columns M_ij ddtheta_j; a held joint that did not move at all is left out. sensor_delay: periods
    between the instant the torque sample represents and the state of the same row (0.5: zero-order-hold drive
    torque over the period ending at the state; 0: torque sampled with the state). held_inertia: nominal M_jj
    of the held joints (kg m^2); with it, a held joint's column enters only if its largest possible torque,
    sqrt(M_ii M_jj) rms(ddtheta_j) (|M_ij| <= sqrt(M_ii M_jj) for a positive definite M), reaches
    `coupling_threshold` times the viscous torque rms(D dtheta) of a first fit without coupling columns."""
    th = np.asarray(theta, dtype=np.float64).ravel()
    v = np.asarray(dtheta, dtype=np.float64).ravel()
    tau = np.asarray(tau_raw, dtype=np.float64).ravel()
    g = np.asarray(gravity, dtype=np.float64).ravel()
    if not th.shape == v.shape == tau.shape == g.shape:
        raise IdentificationError(f"joint {joint}: theta, dtheta, tau_raw and gravity differ in length")
    if not (np.all(np.isfinite(th)) and np.all(np.isfinite(v)) and np.all(np.isfinite(tau))
            and np.all(np.isfinite(g))):
        raise IdentificationError(f"joint {joint}: the recording holds non-finite samples")
    if not -1.0 <= sensor_delay <= 5.0:
        raise IdentificationError(f"joint {joint}: sensor_delay {sensor_delay} periods is outside [-1, 5]")
    hv = np.zeros((len(th), 0)) if held_dtheta is None else np.asarray(held_dtheta, dtype=np.float64)
    if hv.ndim == 1:
        hv = hv[:, None]
    if hv.ndim != 2 or hv.shape[0] != len(th):
        raise IdentificationError(f"joint {joint}: held_dtheta needs shape ({len(th)}, m), got {hv.shape}")
    if not np.all(np.isfinite(hv)):
        raise IdentificationError(f"joint {joint}: the held joints' velocities hold non-finite samples")
    held = list(range(hv.shape[1])) if held_joints is None else [int(j) for j in held_joints]
    if len(held) != hv.shape[1]:
        raise IdentificationError(f"joint {joint}: {len(held)} held joint names for {hv.shape[1]} columns")
    # A joint standing exactly still (a locked or braked one) gives an all-zero column: nothing to estimate.
    moved = [c for c in range(hv.shape[1]) if float(np.ptp(hv[:, c])) > 0.0]
    n_trim = round((5.0 / cutoff if trim is None else trim) / period)
    n = len(th)
    if n - 2 * n_trim < 10 * len(PARAMS):
        raise IdentificationError(f"joint {joint}: {n} samples are too few to fit {len(PARAMS)} parameters")
    if float(np.ptp(v)) <= 0.0:
        raise IdentificationError(f"joint {joint}: the joint did not move; nothing to identify")
    # Every state column at the torque's instant (see the timing model above); the backward difference inside
    # the acceleration is already half a period early.
    accs = _delay(_acceleration(np.column_stack([v, hv[:, moved]]), cutoff, period), sensor_delay - 0.5)
    acc = accs[:, 0]
    acc_held = [accs[:, 1 + q] for q in range(len(moved))]
    v_d = _delay(v, sensor_delay)
    v_f = _forward_backward(v_d[:, None], cutoff, period)[:, 0]
    # the gravity torque moved to the torque's instant with the state (linear in the angle over half a period)
    raw = np.column_stack([v_d, np.sign(v_f), np.ones(n), tau - _delay(g, sensor_delay)])
    filt = _forward_backward(raw, cutoff, period)
    keep = keep_mask(v, n_trim, cutoff, period, min_speed)
    if keep.sum() < 10 * len(PARAMS):
        raise IdentificationError(
            f"joint {joint}: only {int(keep.sum())} samples above {min_speed} rad/s; the run was not exciting"
        )
    y = filt[keep, 3]

    def solve(cols: list[Array], fixed: Sequence[int] = ()) -> tuple[Array, Array, Array, Array]:
        """Least squares over the columns; those in `fixed` are held at 0."""
        A = np.column_stack([acc, filt[:, :3], *cols])[keep]
        scale = np.sqrt((A**2).mean(axis=0))
        if np.any(scale == 0):
            raise IdentificationError(f"joint {joint}: a regressor is identically zero; the run was not exciting")
        As = A / scale
        free = [k for k in range(A.shape[1]) if k not in fixed]
        xs = np.zeros(A.shape[1])
        xs[free], *_ = np.linalg.lstsq(As[:, free], y, rcond=None)
        return A, As, scale, xs / scale

    if held_inertia is not None and moved:
        if len(held_inertia) != hv.shape[1]:
            raise IdentificationError(f"joint {joint}: {len(held_inertia)} held inertias for {hv.shape[1]} columns")
        # A held joint that barely moves cannot reach joint i's torque at the level that matters, and its
        # coefficient is then not identifiable (the held joints all answer the same excitation, so their
        # columns are nearly collinear): keeping it only adds variance. The bound uses a fit without coupling.
        _, _, _, x0 = solve([])
        floor = coupling_threshold * abs(float(x0[1])) * float(np.sqrt((v[keep] ** 2).mean()))
        J0 = abs(float(x0[0]))
        sel = [
            q for q, c in enumerate(moved)
            if np.sqrt(J0 * held_inertia[c]) * float(np.sqrt((acc_held[q][keep] ** 2).mean())) >= floor
        ]
        moved = [moved[q] for q in sel]
        acc_held = [acc_held[q] for q in sel]
    A, As, scale, x = solve(acc_held)
    # D and Fc (columns 1, 2) are not negative for any joint; a free fit puts one there when the run pins it down
    # poorly (a short excitation at a 10 ms period: D = 0.04 +- 0.04 on joint 5), and the physical fit is then the
    # constrained one: the parameter at 0, the others refitted without it.
    negative: dict[str, float] = {}
    while new := {PARAMS[k]: float(x[k]) for k in (1, 2) if x[k] < 0 and PARAMS[k] not in negative}:
        negative.update(new)  # at most twice: holding one can push the other below zero (sign(v) ~ v)
        A, As, scale, x = solve(acc_held, fixed=[PARAMS.index(p) for p in negative])
    res = y - A @ x
    m, p = A.shape
    rss = float(res @ res)
    sigma2 = rss / max(m - p, 1)
    tau_int = _integrated_autocorrelation(res)
    cov_s = np.linalg.pinv(As.T @ As) * sigma2 * tau_int
    se = np.sqrt(np.maximum(np.diag(cov_s), 0.0)) / scale
    sst = float(((y - y.mean()) ** 2).sum())
    r2 = 1.0 - rss / sst if sst > 0 else 0.0
    J, D, Fc, c = (float(z) for z in x[: len(PARAMS)])
    return JointFit(
        joint=joint,
        J=J,
        D=D,
        Fc=Fc,
        c=c,
        stderr={"J": float(se[0]), "D": float(se[1]), "Fc": float(se[2]), "c": float(se[3])},
        r2=float(r2),
        residual_rms=float(np.sqrt(rss / m)),
        n_samples=m,
        n_eff=float(m / tau_int),
        cond=float(np.linalg.cond(As)),
        residual=res,
        coupling={held[c]: float(x[len(PARAMS) + q]) for q, c in enumerate(moved)},
        coupling_stderr={held[c]: float(se[len(PARAMS) + q]) for q, c in enumerate(moved)},
        held_at_zero=negative,
    )
