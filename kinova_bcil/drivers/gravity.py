"""The host's gravity model of a Gen2 j2n6s300: the torque gravity puts on each joint at a pose, tool included.

Over RS-485 the actuators report the torque sensors' reading with gravity in it, and the base that computes a
gravity-free torque is off, so the host subtracts its own model: tau_g = Y_g(theta) pi (`drivers/model.py`), with
pi the links' mass moments that `bcil identify` fitted (the calibration file's `gravity`), or the nominal ones
when the file has none, plus the tool the user mounts. The torque sensors' offsets remain in the gravity-free
torque, as they would with the base's own model.

Y_g(theta) pi is evaluated by MuJoCo's recursive Newton-Euler at zero velocity on a model of the arm's frames
whose links carry exactly pi (mass m_i at m_i c_i / m_i): the same linear function for positive masses, in about
2 us a call where the numpy regressor takes some 200 us for one pose (docs/performance.md). `regressor_torque` is the
reference evaluation.
"""

from __future__ import annotations

from typing import Literal

import mujoco
import numpy as np
import numpy.typing as npt

from kinova_bcil.config import MOP_LENGTH, CalibrationConfig
from kinova_bcil.drivers.model import (
    DH_SIGN,
    GRAVITY,
    N_LINK_PARAMS,
    N_LINKS,
    PARAM_NAMES,
    gravity_basis,
    gravity_regressor,
    link_placement,
    mop_load,
    nominal_mass_params,
    with_tool,
)
from kinova_bcil.errors import ConfigError
from kinova_bcil.types import Vec6

Mat = npt.NDArray[np.float64]
# Rotational inertia plays no part in gravity; MuJoCo only needs a positive one on every moving body.
_TINY_INERTIA = 1e-6


def _f(v: npt.ArrayLike) -> str:
    return " ".join(f"{float(x):.17g}" for x in np.asarray(v, dtype=np.float64).reshape(-1))


def _mjcf(pi: Mat) -> str:
    parts: list[str] = []
    for i in range(N_LINKS):
        if i == 0:
            parts.append('<body name="link_0">')
        else:
            c = link_placement(i - 1)
            q = np.zeros(4)
            mujoco.mju_mat2Quat(q, np.ascontiguousarray(c[:3, :3]).reshape(9))
            parts.append(f'<body name="link_{i}" pos="{_f(c[:3, 3])}" quat="{_f(q)}">')
        m = float(pi[i, 0])
        parts.append(f'<joint type="hinge" axis="0 0 {DH_SIGN[i]:g}"/>')
        parts.append(f'<inertial pos="{_f(pi[i, 1:] / m)}" mass="{m:.17g}" diaginertia="{_f([_TINY_INERTIA] * 3)}"/>')
    parts.append("</body>" * N_LINKS)
    body = "\n".join(parts)
    return f"""<mujoco model="j2n6s300-host">
  <option gravity="0 0 {-GRAVITY:.17g}"/>
  <worldbody>
{body}
  </worldbody>
</mujoco>"""


def calibration_mass_params(calibration: CalibrationConfig | None) -> tuple[Mat, str]:
    """The bare arm's pi (6, 4) from the calibration's `gravity` (the tool it was identified with taken out by its
    nominal model), and where it comes from; the nominal one for a file without.

    :raises ConfigError: base parameters that are not this package's basis, or that the file's own link
        parameters do not reproduce (a file edited by hand, or from other kinematics): re-run bcil identify
    """
    g = None if calibration is None else calibration.gravity
    if g is None:
        if calibration is not None and calibration.excitation and "joint_gravity" in calibration.excitation:
            return nominal_mass_params(), ("nominal model (this calibration's per-joint cos/sin gravity fit holds "
                                           "only along each joint's sweep; re-run bcil identify for one valid in "
                                           "every pose)")
        return nominal_mass_params(), "nominal model (the calibration has no identified gravity)"
    pi = g.params()
    if g.base is not None:
        basis = gravity_basis()
        names = [b.name for b in g.base]
        values = np.array([b.value for b in g.base])
        # the leading term names the independent column; the combination is checked by value below
        if [n.split(" ")[0] for n in names] != [PARAM_NAMES[c] for c in basis.base]:
            raise ConfigError("calibration gravity: its base parameters are not this version's "
                              f"({len(names)} named, {len(basis.names)} expected); re-run bcil identify")
        got = basis.project(pi)
        if not np.allclose(got, values, rtol=1e-6, atol=1e-9):
            worst = int(np.argmax(np.abs(got - values)))
            raise ConfigError(f"calibration gravity: mass/first_moment give base parameter '{names[worst]}' "
                              f"{got[worst]:.6g}, the file says {values[worst]:.6g}; re-run bcil identify")
    if g.tool == "mop" and g.mop_length is not None:
        mass, moment = mop_load(g.mop_length)
        pi = with_tool(pi, -mass, -moment)
    return pi, f"identified ({g.method})"


class ArmGravity:
    """Gravity torque (Nm, shape (6,)) of the arm at `theta` (rad) with its tool: Y_g(theta) pi.

    :param tool: "none" (the bare hand) or "mop" (the slave's mop, of `mop_length`)
    :param mop_length: grasp point to pad tip (m)
    :param mass_params: the bare arm's pi (6, 4): each link's mass (kg) and first mass moment m c (kg m) in its
        own frame; None: the nominal one (`drivers.model.nominal_mass_params`)
    :raises ConfigError: a link's mass is not positive, or `mass_params` is not (6, 4) and finite
    """

    def __init__(self, tool: Literal["none", "mop"] = "none", mop_length: float = MOP_LENGTH,
                 mass_params: npt.ArrayLike | None = None) -> None:
        self.tool = tool
        self.mop_length = mop_length
        pi = nominal_mass_params() if mass_params is None else np.array(mass_params, dtype=np.float64)
        if pi.shape != (N_LINKS, N_LINK_PARAMS) or not np.all(np.isfinite(pi)):
            raise ConfigError(f"gravity mass parameters need shape (6, 4) and finite values, got {pi.shape}")
        if np.any(pi[:, 0] <= 0):
            raise ConfigError(f"gravity mass parameters: every link's mass must be positive, got {pi[:, 0].tolist()}")
        self.mass_params = pi
        self.params = with_tool(pi, *mop_load(mop_length)) if tool == "mop" else pi.copy()
        self._model = mujoco.MjModel.from_xml_string(_mjcf(self.params))
        self._data = mujoco.MjData(self._model)
        self._qpos = self._data.qpos
        self._bias = np.zeros(self._model.nv)

    @classmethod
    def from_calibration(cls, calibration: CalibrationConfig | None, tool: Literal["none", "mop"] = "none",
                         mop_length: float = MOP_LENGTH) -> ArmGravity:
        """The model of `calibration`'s identified gravity (the nominal one for a file without) with a tool."""
        return cls(tool, mop_length, calibration_mass_params(calibration)[0])

    def __reduce__(self) -> tuple[type[ArmGravity], tuple[str, float, list[list[float]]]]:
        # rebuilt from its settings in another process (an SDK arm's own): pickled, _qpos would be a copy, not a view
        return ArmGravity, (self.tool, self.mop_length, self.mass_params.tolist())

    def __call__(self, theta: Vec6) -> Vec6:
        self._qpos[:] = theta
        m, d = self._model, self._data
        # kinematics, centres of mass and RNE at zero velocity: gravity alone, a few us (docs/performance.md)
        mujoco.mj_kinematics(m, d)
        mujoco.mj_comPos(m, d)
        mujoco.mj_rne(m, d, 0, self._bias)
        return self._bias.copy()

    def regressor_torque(self, theta: npt.ArrayLike) -> Mat:
        """Y_g(theta) pi at each pose of `theta` (n, 6) (rad) -> (n, 6) (Nm), from the regressor itself."""
        return gravity_regressor(theta) @ self.params.reshape(-1)

