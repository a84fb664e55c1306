"""Least-squares identification of the links' mass moments pi from an excitation run: arrays in, arrays out.

Gravity is linear in pi (`drivers/model.py`): tau_g = Y_g(theta) pi, pi = (m_i, m_i c_i) per link. While joint i
is excited, every joint's torque sensor sees gravity over a one-dimensional family of poses (joint i's sweep),
so six runs give six families and every row of all six joints in all six runs enters one fit:

    tau_raw_j - fitted_j = Y_g,j(theta) pi [+ o_j] + [j held: k_ji ddtheta_i + q_ji dtheta_i^2 + f_ji dtheta_j]

- fitted_j: the inertial and friction terms the joint fits (`identify.py`) found: on the moving joint
  J ddtheta + D dtheta + Fc sign(dtheta) plus its coupling columns; on a held joint J_j ddtheta_j.
- o_j (with `offsets`): each torque sensor's constant offset, shared by all runs. Off by default: over six short
  sweeps an offset is nearly collinear with gravity's columns (in the simulator, fitting one put 0.44 Nm on
  joint 2's offset and doubled the gravity error at poses between the sweeps), so the sensors are zeroed first
  (`bcil hw zero-torque` on a real arm) and the fit takes them as zero.
- Held joints: the moving joint's acceleration reaches them through M_ji and its speed through the Coriolis term
  (both about constant over a run's short arc: k_ji, q_ji), and they creep a little inside their position loop,
  where friction is near its stiction region (f_ji, a local slope): nuisance columns, one set per run and joint.
- Joint 0's axis is vertical, so its row of Y_g is zero and link 0's parameters never appear: such directions,
  and any the six families do not excite, stay at the nominal values.

Regularisation: ridge on the deviation from the nominal pi (a Gaussian prior of `prior_mass` times each link's
nominal mass on m_i and that times `prior_length` on each component of m_i c_i, weighed against the residual's
variance per effective sample): where the data determine a direction the prior is negligible, where they do not
the estimate stays nominal. The same filter, delay and sample selection as the joint fits; one row per filter time
constant (closer ones are nearly copies and only cost memory).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Protocol

import numpy as np
import numpy.typing as npt

from kinova_bcil.calibration.identify import (
    IdentificationError,
    JointFit,
    _acceleration,
    _delay,
    _forward_backward,
    _integrated_autocorrelation,
    keep_mask,
)
from kinova_bcil.drivers.model import N_LINK_PARAMS, N_LINKS, gravity_regressor
from kinova_bcil.types import N_JOINTS

Array = npt.NDArray[np.float64]
N_PI = N_LINKS * N_LINK_PARAMS
N_HELD_COLS = 3  # k_ji ddtheta_i, q_ji dtheta_i^2, f_ji dtheta_j


@dataclass(slots=True)
class GravityFit:
    """The identified pi (6, 4) (kg, kg m) with its standard errors, the sensor offsets (Nm) and fit quality."""

    params: Array
    stderr: Array
    sensor_offset: Array | None  # (6,) Nm, when fitted
    residual_rms: float  # Nm, over all rows
    n_rows: int
    n_eff: float
    method: str


class GravityRun(Protocol):
    """What one joint's excitation recorded: the fields of `session.Recording` the fit reads."""

    joint: int
    period: float
    theta: Array  # (n, 6) rad
    dtheta: Array  # (n, 6) rad/s
    tau_raw: Array  # (n, 6) Nm


def _run_rows(run: GravityRun, fit: JointFit, inertia: Sequence[float], cutoff: float, sensor_delay: float,
              min_speed: float) -> tuple[Array, Array, Array]:
    """Filtered, selected rows of one run: y (m, 6), Y_g (m, 6, 24), nuisance (m, 8) = [ddtheta_i, dtheta_i^2,
    dtheta_0..5]."""
    i, T = run.joint, run.period
    th, v, tau = (np.asarray(a, dtype=np.float64) for a in (run.theta, run.dtheta, run.tau_raw))
    n = len(th)
    th_d, v_d = _delay(th, sensor_delay), _delay(v, sensor_delay)
    acc = _delay(_acceleration(v, cutoff, T), sensor_delay - 0.5)
    v_f = _forward_backward(v_d[:, [i]], cutoff, T)[:, 0]
    fitted = acc * np.asarray(inertia, dtype=np.float64)[None, :]
    fitted[:, i] = fit.J * acc[:, i] + fit.D * v_d[:, i] + fit.Fc * np.sign(v_f)
    for c, k in fit.coupling.items():
        fitted[:, i] += k * acc[:, c]
    Y = gravity_regressor(th_d).reshape(n, -1)
    raw = np.column_stack([tau - fitted, Y, acc[:, i], v_d[:, i] ** 2, v_d])
    filt = _forward_backward(raw, cutoff, T)
    keep = keep_mask(v[:, i], round(5.0 / cutoff / T), cutoff, T, min_speed)
    rows = np.nonzero(keep)[0][:: max(1, round(1.0 / (cutoff * T)))]
    f = filt[rows]
    return f[:, :N_JOINTS], f[:, N_JOINTS : N_JOINTS + N_JOINTS * N_PI].reshape(-1, N_JOINTS, N_PI), f[:, -8:]


def fit_gravity(
    runs: Sequence[GravityRun],
    fits: Sequence[JointFit],
    nominal: npt.ArrayLike,
    inertia: Sequence[float],
    cutoff: float = 50.0,
    sensor_delay: float = 0.5,
    min_speed: float = 0.05,
    prior_mass: float = 0.3,
    prior_length: float = 0.1,
    offsets: bool = False,
) -> GravityFit:
    """Fit pi (6, 4) to every joint's torque in every run (see the module's docstring).

    :param runs: one per excited joint, with `fits` its joint fit (matched by joint)
    :param nominal: the nominal pi (6, 4), the prior's centre and the value of every undetermined direction
    :param inertia: J_j (kg m^2) for the held joints' own acceleration: the fitted ones, else nominal
    :param cutoff: rad/s, the joint fits' filter; sensor_delay: periods, as `identify_joint`; min_speed: rad/s
    :param prior_mass: prior standard deviation of each m_i as a fraction of its nominal (1)
    :param prior_length: prior standard deviation of m_i c_i over that of m_i (m)
    :param offsets: fit each torque sensor's constant offset beside pi (see the module's docstring)
    :raises IdentificationError: no run, a run without its joint fit, or an identified mass that is not positive
    """
    pi0 = np.asarray(nominal, dtype=np.float64).reshape(N_LINKS, N_LINK_PARAMS)
    by_joint = {f.joint: f for f in fits}
    if not runs:
        raise IdentificationError("gravity: no excitation run to fit")
    blocks: list[tuple[int, int, Array, Array, Array]] = []  # run index, joint, y, Y_j, nuisance
    for r, run in enumerate(runs):
        if run.joint not in by_joint:
            raise IdentificationError(f"gravity: joint {run.joint}'s run has no joint fit")
        y, Y, nu = _run_rows(run, by_joint[run.joint], inertia, cutoff, sensor_delay, min_speed)
        for j in range(N_JOINTS):
            if not np.any(Y[:, j]):
                continue  # a vertical axis (joint 0): gravity never reaches it
            held = [nu[:, 0], nu[:, 1], nu[:, 2 + j]] if j != run.joint else []
            blocks.append((r, j, y[:, j], Y[:, j], np.column_stack(held) if held else np.zeros((len(y), 0))))
    m = sum(len(b[2]) for b in blocks)
    n_nuis = sum(b[4].shape[1] for b in blocks)
    A = np.zeros((m, N_PI + N_JOINTS + n_nuis))
    b = np.zeros(m)
    row, col = 0, N_PI + N_JOINTS
    for _, j, y, Yj, nu in blocks:
        k = len(y)
        A[row : row + k, :N_PI] = Yj
        A[row : row + k, N_PI + j] = 1.0 if offsets else 0.0
        A[row : row + k, col : col + nu.shape[1]] = nu
        b[row : row + k] = y - Yj @ pi0.reshape(-1)
        row += k
        col += nu.shape[1]
    used = np.any(A != 0.0, axis=0)  # the offset of a joint with no rows, a held joint that never crept
    scale = np.where(used, np.sqrt((A**2).mean(axis=0)), 1.0)
    As = A / scale
    x0, *_ = np.linalg.lstsq(As[:, used], b, rcond=None)
    res0 = b - As[:, used] @ x0
    tau_int = _integrated_autocorrelation(res0)
    sigma2 = float(res0 @ res0) / max(m - int(used.sum()), 1) * tau_int
    prior = np.concatenate([prior_mass * pi0[:, :1], np.repeat(prior_mass * pi0[:, :1] * prior_length, 3, axis=1)],
                           axis=1).reshape(-1)
    # ridge on the deviation, in scaled coordinates: lambda_k = sigma^2 / prior_k^2 on the pi entries only
    lam = np.zeros(A.shape[1])
    lam[:N_PI] = sigma2 / (prior * scale[:N_PI]) ** 2
    lam[~used] = 1.0  # columns without data: pinned at zero
    H = As.T @ As + np.diag(lam)
    xs = np.linalg.solve(H, As.T @ b)
    res = b - As @ xs
    cov = np.linalg.inv(H) * sigma2
    x = xs / scale
    pi = pi0 + x[:N_PI].reshape(N_LINKS, N_LINK_PARAMS)
    se = (np.sqrt(np.maximum(np.diag(cov), 0.0)) / scale)[:N_PI].reshape(N_LINKS, N_LINK_PARAMS)
    bad = [i for i in range(N_LINKS) if not pi[i, 0] > 0]
    if bad:
        raise IdentificationError(f"gravity: link {bad[0]}'s identified mass {pi[bad[0], 0]:.3g} kg is not positive")
    method = (f"ridge toward the nominal pi (prior sd {prior_mass:g} x nominal mass, x {prior_length:g} m on m c), "
              f"{len(runs)} runs, all joints' torques")
    offset = x[N_PI : N_PI + N_JOINTS] if offsets else None
    return GravityFit(pi, se, offset, float(np.sqrt(res @ res / m)), m, m / tau_int, method)
