"""An identification run on one arm: plan every joint's excitation, check it, then drive the joints one by one.

Each joint is one `Runner` run of an `ExcitationCycle` (the planned velocity on the active joint plus a small,
bounded correction toward the planned angle, zero on every other joint), recorded into preallocated arrays. The
Runner stops the arm when a run ends, faults or is interrupted; nothing here writes a file, so an aborted run
leaves nothing behind. `identify_run` fits the recordings and `to_calibration` turns the fits into the
CalibrationConfig that `bcil identify` writes.
"""

from __future__ import annotations

import datetime as _dt
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import numpy.typing as npt

from kinova_bcil.calibration.excitation import ExcitationPlan, ExcitationSpec, plan_all
from kinova_bcil.calibration.gravity_fit import GravityFit, fit_gravity
from kinova_bcil.calibration.identify import JointFit, identify_joint
from kinova_bcil.config import ArmConfig, CalibrationConfig, GravityParams, LoopConfig, TransportConfig
from kinova_bcil.drivers.arms import make_arm
from kinova_bcil.drivers.kinova_gen2 import KinovaGen2
from kinova_bcil.drivers.model import nominal_mass_params
from kinova_bcil.errors import BcilError, SafetyError
from kinova_bcil.runtime.clock import Tick
from kinova_bcil.runtime.loop import Runner
from kinova_bcil.types import N_JOINTS, ArmSample, ArmState, CycleSample, Vec6

Array = npt.NDArray[np.float64]
Progress = Callable[[int, int, int], None]  # (joint, samples done, samples planned)


@dataclass(slots=True)
class Recording:
    """What the arm reported while one joint was excited, one row per control period."""

    joint: int
    period: float
    theta: Array  # (n, 6) rad
    dtheta: Array  # (n, 6) rad/s
    tau_raw: Array  # (n, 6) Nm, gravity included
    cmd: Array  # (n, 6) rad/s, as sent
    missed: int = 0  # cycles whose reply was missed and ridden through (filled by interpolation)
    wall: float = 0.0  # s


class ExcitationCycle:
    """The Cycle of a single arm that plays one joint's plan and records every state it sees."""

    def __init__(self, plan: ExcitationPlan, arm: ArmConfig, progress: Progress | None = None) -> None:
        self.plan = plan
        n = plan.n
        self.theta = np.zeros((n, N_JOINTS))
        self.dtheta = np.zeros((n, N_JOINTS))
        self.tau_raw = np.zeros((n, N_JOINTS))
        self.cmd = np.zeros((n, N_JOINTS))
        self.seen = np.zeros(n, dtype=bool)
        self._vlim = arm.velocity_limit[plan.joint]
        self._kp = plan.spec.feedback_gain
        self._corr = plan.spec.feedback_fraction * self._vlim
        self._progress = progress
        self._out = np.zeros(N_JOINTS)

    def reset(self, states: Sequence[ArmState]) -> None:
        self.seen[:] = False

    def compute(self, tick: Tick, states: Sequence[ArmState]) -> list[Vec6]:
        k, s, p = tick.k, states[0], self.plan
        out = np.zeros(N_JOINTS)
        if k < p.n:
            self.theta[k] = s.theta
            self.dtheta[k] = s.dtheta
            self.tau_raw[k] = s.tau_raw
            self.seen[k] = True
            # Open-loop velocity integrates servo errors into drift; a small, bounded pull toward the plan
            # keeps the joint on the checked path (the bound is part of the safety check).
            corr = min(max(self._kp * (p.theta[k] - s.theta[p.joint]), -self._corr), self._corr)
            out[p.joint] = p.dtheta[k] + corr
            self.cmd[k] = out
            if self._progress is not None and k % 250 == 0:
                self._progress(p.joint, k, p.n)
        return [out]

    def sample(self, tick: Tick, states: Sequence[ArmState], sent: Sequence[Vec6]) -> CycleSample:
        a = ArmSample(states[0], np.asarray(sent[0]), np.zeros(N_JOINTS))
        return CycleSample(tick.k, tick.t, a, a)

    def recording(self, period: float) -> Recording:
        """The recorded arrays; cycles ridden through without a reply are filled by linear interpolation."""
        seen = self.seen
        missed = int((~seen).sum())
        if missed:
            if seen.sum() < 2:
                raise BcilError(f"joint {self.plan.joint}: no state was recorded")
            idx = np.arange(len(seen))
            for arr in (self.theta, self.dtheta, self.tau_raw, self.cmd):
                for j in range(N_JOINTS):
                    arr[~seen, j] = np.interp(idx[~seen], idx[seen], arr[seen, j])
        return Recording(self.plan.joint, period, self.theta, self.dtheta, self.tau_raw, self.cmd, missed)


@dataclass(slots=True)
class SessionResult:
    theta0: Array  # (6,) pose the excitation started from (rad)
    plans: list[ExcitationPlan]
    recordings: list[Recording]
    wall: float = 0.0
    extras: dict[str, Any] = field(default_factory=dict)


def run_excitation(
    transport: TransportConfig,
    joints: Sequence[int],
    spec: ExcitationSpec | None = None,
    arm: ArmConfig | None = None,
    loop: LoopConfig | None = None,
    realtime: bool = False,
    progress: Progress | None = None,
    on_joint_done: Callable[[Recording], None] | None = None,
) -> SessionResult:
    """Connect, read the pose, plan and check every joint (SafetyError before anything moves), then excite the
    joints one after another and return what was recorded. The arm is stopped on every exit."""
    import time

    spec = spec or ExcitationSpec.model_validate({})
    arm = arm or ArmConfig.model_validate({})
    loop = loop or LoopConfig.model_validate({})
    joints = list(joints)
    if not joints:
        raise SafetyError("excitation refused: no joint selected")
    driver = make_arm(transport, arm, loop)
    arms: list[Any] = [driver]  # KinovaGen2.name is a read-only property, ArmLike's a plain attribute
    wall0 = time.perf_counter()
    try:
        driver.connect()
        theta0 = driver.read().theta.copy()
        plans = plan_all(joints, theta0, arm, spec, loop.control_period)
        recordings: list[Recording] = []
        for plan in plans:
            cycle = ExcitationCycle(plan, arm, progress)
            # stop() leaves the idle-mode replies it did not wait for in the queue; enable() would take them
            # for its own confirmation and fail, so they are drained first.
            if isinstance(driver, KinovaGen2):
                driver.transport.drain()
            driver.enable("velocity")
            t0 = time.perf_counter()
            result = Runner(arms, cycle, loop, realtime=realtime).run(max_cycles=plan.n)
            if not result.completed:
                raise SafetyError(f"joint {plan.joint}: excitation ended early ({result.reason})")
            rec = cycle.recording(loop.control_period)
            rec.missed = result.missed
            rec.wall = time.perf_counter() - t0
            recordings.append(rec)
            if progress is not None:
                progress(plan.joint, plan.n, plan.n)
            if on_joint_done is not None:
                on_joint_done(rec)
    finally:
        driver.close()
    return SessionResult(theta0, plans, recordings, time.perf_counter() - wall0)


def identify_run(session: SessionResult, cutoff: float = 50.0, sensor_delay: float = 0.5) -> list[JointFit]:
    """Fit every recorded joint, with the held joints' coupling columns; raises IdentificationError on the first
    that cannot be fitted. `sensor_delay` (periods): see `identify_joint`; 0.5 matches the zero-order-hold drive
    torque of the Kinova actuators and the simulator."""
    fits = []
    spec = session.plans[0].spec if session.plans else ExcitationSpec.model_validate({})
    for rec in session.recordings:
        i = rec.joint
        held = [j for j in range(rec.dtheta.shape[1]) if j != i]
        fits.append(identify_joint(
            rec.theta[:, i], rec.dtheta[:, i], rec.tau_raw[:, i], rec.period, cutoff, i,
            held_dtheta=rec.dtheta[:, held], held_joints=held, sensor_delay=sensor_delay,
            held_inertia=[spec.nominal_inertia[j] for j in held],
        ))
    return fits


def identify_gravity(session: SessionResult, fits: Sequence[JointFit], base: CalibrationConfig,
                     cutoff: float = 50.0, sensor_delay: float = 0.5) -> GravityFit:
    """Fit the links' mass moments pi to every joint's torque in every run (`gravity_fit.fit_gravity`), toward
    `base`'s identified gravity if it has one, else the nominal model; held joints' inertia from `fits`, else
    `base`."""
    inertia = list(base.inertia)
    for f in fits:
        inertia[f.joint] = f.J
    nominal = base.gravity.params() if base.gravity is not None else nominal_mass_params()
    return fit_gravity(session.recordings, fits, nominal, inertia, cutoff, sensor_delay)


def to_calibration(
    session: SessionResult,
    fits: Sequence[JointFit],
    base: CalibrationConfig,
    arm_name: str,
    extras: dict[str, Any] | None = None,
    gravity: GravityFit | None = None,
) -> CalibrationConfig:
    """The calibration file's content. Joints not identified keep `base`'s values, with an infinite standard
    error, R^2 0 and an infinite residual RMS, so nobody mistakes them for measured ones. `gravity`: the fitted
    pi, stored as the file's `gravity` (None keeps `base`'s)."""
    inf = float("inf")
    J, D, Fc = list(base.inertia), list(base.viscous), list(base.coulomb)
    se_J, se_D, se_F = [inf] * N_JOINTS, [inf] * N_JOINTS, [inf] * N_JOINTS
    r2, rms = [0.0] * N_JOINTS, [inf] * N_JOINTS
    joint_gravity: dict[str, Any] = {}
    for f in fits:
        i = f.joint
        if not f.J > 0:
            raise BcilError(f"joint {i}: identified inertia {f.J:.4g} kg m^2 is not positive; the fit failed")
        J[i], D[i], Fc[i] = f.J, f.D, f.Fc
        se_J[i], se_D[i], se_F[i] = f.stderr["J"], f.stderr["D"], f.stderr["Fc"]
        r2[i], rms[i] = f.r2, f.residual_rms
        joint_gravity[str(i)] = {
            "a_cos_Nm": f.a, "b_sin_Nm": f.b, "c_const_Nm": f.c,
            "a_stderr": f.stderr["a"], "b_stderr": f.stderr["b"], "c_stderr": f.stderr["c"],
            "n_samples": f.n_samples, "n_eff": round(f.n_eff, 1),
        }
    ids = [f.joint for f in fits]
    spec = session.plans[0].spec if session.plans else ExcitationSpec.model_validate({})
    excitation: dict[str, Any] = {
        "spec": spec.model_dump(mode="json"),
        "joints": ids,
        "theta0_rad": [float(x) for x in session.theta0],
        "plans": [p.describe() for p in session.plans],
        "model": "tau_raw = J ddtheta + D dtheta + Fc sign(dtheta) + a cos(theta) + b sin(theta) + c",
        "joint_gravity": joint_gravity,
    }
    if extras:
        excitation.update(extras)
    others = sorted(set(range(N_JOINTS)) - set(ids))
    source = "bcil identify" + (f" (joints {','.join(map(str, others))} from {base.source})" if others else "")
    return CalibrationConfig.model_validate({
        "arm": arm_name,
        "source": source,
        "date": _dt.datetime.now(_dt.UTC).date().isoformat(),
        "inertia": J, "viscous": D, "coulomb": Fc,
        "inertia_stderr": se_J, "viscous_stderr": se_D, "coulomb_stderr": se_F,
        "r2": r2, "residual_rms": rms, "excitation": excitation,
        "gravity": base.gravity if gravity is None else _gravity_params(gravity),
    })


def _gravity_params(g: GravityFit) -> GravityParams:
    return GravityParams.model_validate({
        "mass": g.params[:, 0].tolist(), "first_moment": g.params[:, 1:].tolist(),
        "mass_stderr": g.stderr[:, 0].tolist(), "first_moment_stderr": g.stderr[:, 1:].tolist(),
        "sensor_offset": None if g.sensor_offset is None else g.sensor_offset.tolist(),
        "residual_rms": g.residual_rms, "method": g.method,
    })
