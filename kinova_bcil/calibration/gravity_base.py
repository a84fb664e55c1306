"""Least-squares fit of the gravity base parameters over static poses: arrays in, arrays out.

Gravity is linear in the links' mass moments pi (`drivers/model.py`), and only the base parameters
pi_b = K pi reach a torque (`drivers.model.gravity_basis`): tau_g = Y_base(theta) pi_b. At rest a joint's
torque sensor reads its gravity torque plus its offset, so over static poses tau_j = Y_base,j(theta) pi_b + o_j,
and pi_b and the six offsets o are one ordinary least-squares fit.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt

from kinova_bcil.drivers.model import GravityBasis, gravity_basis
from kinova_bcil.errors import BcilError
from kinova_bcil.types import N_JOINTS

Array = npt.NDArray[np.float64]
COND_LIMIT = 1e4  # a pose set whose scaled regressor is worse conditioned than this does not determine pi_b


class GravityFitError(BcilError):
    """The static poses cannot determine the base parameters (too few, too alike, not finite)."""


@dataclass(slots=True)
class StaticGravityFit:
    """Base parameters pi_b with standard errors, the sensors' offsets (Nm) and the fit's quality."""

    basis: GravityBasis
    values: Array  # (n_b,) pi_b (kg, kg m combinations)
    stderr: Array  # (n_b,)
    sensor_offset: Array  # (6,) Nm
    offset_stderr: Array  # (6,) Nm: large where a joint's gravity over the poses looks nearly constant
    residual_rms: float  # Nm, over every joint and pose
    n_poses: int
    cond: float  # condition number of the column-scaled regressor

    def torque(self, theta: npt.ArrayLike) -> Array:
        """The fitted gravity torque (n, 6) (Nm) at each pose of `theta` (n, 6) (rad), offsets left out."""
        return self.basis.regressor(theta) @ self.values


def fit_static(theta: npt.ArrayLike, tau: npt.ArrayLike, basis: GravityBasis | None = None) -> StaticGravityFit:
    """Fit pi_b and the six sensor offsets to the torques `tau` (n, 6) (Nm) read at rest at poses `theta` (n, 6).

    :raises GravityFitError: shapes differ, values not finite, fewer rows than unknowns, or the poses do not
        determine every base parameter (condition number above COND_LIMIT)
    """
    b = basis or gravity_basis()
    th = np.atleast_2d(np.asarray(theta, dtype=np.float64))
    y = np.atleast_2d(np.asarray(tau, dtype=np.float64))
    if th.shape != y.shape or th.shape[1:] != (N_JOINTS,):
        raise GravityFitError(f"gravity: poses {th.shape} and torques {y.shape} need the same shape (n, 6)")
    if not (np.all(np.isfinite(th)) and np.all(np.isfinite(y))):
        raise GravityFitError("gravity: the static poses hold non-finite angles or torques")
    n, nb = len(th), len(b.base)
    Yb = b.regressor(th)  # (n, 6, nb)
    A = np.zeros((n * N_JOINTS, nb + N_JOINTS))
    A[:, :nb] = Yb.reshape(-1, nb)
    A[:, nb:] = np.tile(np.eye(N_JOINTS), (n, 1))
    if A.shape[0] < 2 * A.shape[1]:
        raise GravityFitError(f"gravity: {n} poses give {A.shape[0]} rows for {A.shape[1]} unknowns; "
                              f"take at least {-(-2 * A.shape[1] // N_JOINTS)} poses")
    scale = np.sqrt((A**2).mean(axis=0))
    As = A / np.where(scale > 0, scale, 1.0)
    cond = float(np.linalg.cond(As))
    if not cond < COND_LIMIT:
        raise GravityFitError(f"gravity: the {n} poses do not determine the base parameters (condition number "
                              f"{cond:.3g}); spread the poses wider (--reach) or take more (--poses)")
    xs, *_ = np.linalg.lstsq(As, y.reshape(-1), rcond=None)
    res = y.reshape(-1) - As @ xs
    dof = max(A.shape[0] - A.shape[1], 1)
    sigma2 = float(res @ res) / dof
    se = np.sqrt(np.maximum(np.diag(np.linalg.inv(As.T @ As)), 0.0) * sigma2) / scale
    x = xs / scale
    return StaticGravityFit(b, x[:nb], se[:nb], x[nb:], se[nb:], float(np.sqrt(res @ res / len(res))), n, cond)
