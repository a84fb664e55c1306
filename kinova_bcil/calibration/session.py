"""An identification run on one arm: the static gravity poses, then every joint's excitation, each planned and
checked before the arm moves.

The gravity poses are one `Runner` run of a `PoseCycle` (the planned path on every joint plus a small, bounded
correction toward it), whose torques are averaged at rest over each pose's hold window (`StaticReadings`).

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
from kinova_bcil.calibration.gravity_base import StaticGravityFit, fit_static
from kinova_bcil.calibration.identify import JointFit, identify_joint
from kinova_bcil.calibration.poses import PosePlan, PoseSpec, plan_poses
from kinova_bcil.config import ArmConfig, CalibrationConfig, GravityParams, LoopConfig, TransportConfig
from kinova_bcil.drivers.arms import make_arm
from kinova_bcil.drivers.kinova_gen2 import KinovaGen2
from kinova_bcil.drivers.model import mop_load, nominal_mass_params, with_tool
from kinova_bcil.errors import BcilError, SafetyError
from kinova_bcil.runtime.clock import Tick
from kinova_bcil.runtime.loop import Runner
from kinova_bcil.types import N_JOINTS, ArmSample, ArmState, CycleSample, Vec6

Array = npt.NDArray[np.float64]
Progress = Callable[[int, int, int], None]  # (joint, samples done, samples planned)
GravityTorque = Callable[[Array], Array]  # poses (n, 6) rad -> gravity torques (n, 6) Nm
STILL_BOUND = 0.005  # rad: the most a joint may travel while a static pose is read (the servo's creep is ~1e-4)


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


class PoseCycle:
    """The Cycle of a single arm that follows a pose plan and records the state at every sample."""

    def __init__(self, plan: PosePlan, arm: ArmConfig, progress: Progress | None = None) -> None:
        self.plan = plan
        self._progress = progress
        self.theta = np.zeros((plan.n, N_JOINTS))
        self.tau_raw = np.zeros((plan.n, N_JOINTS))
        self.seen = np.zeros(plan.n, dtype=bool)
        vlim = arm.arr("velocity_limit")
        self._kp = plan.spec.feedback_gain
        self._corr = plan.spec.feedback_fraction * vlim

    def reset(self, states: Sequence[ArmState]) -> None:
        self.seen[:] = False

    def compute(self, tick: Tick, states: Sequence[ArmState]) -> list[Vec6]:
        k, s, p = tick.k, states[0], self.plan
        if k >= p.n:
            return [np.zeros(N_JOINTS)]
        self.theta[k] = s.theta
        self.tau_raw[k] = s.tau_raw
        self.seen[k] = True
        # the same bounded pull toward the plan as the excitation: it also holds each pose against servo creep
        corr = np.clip(self._kp * (p.theta[k] - s.theta), -self._corr, self._corr)
        if self._progress is not None and k % 250 == 0:
            self._progress(-1, k, p.n)
        return [p.dtheta[k] + corr]

    def sample(self, tick: Tick, states: Sequence[ArmState], sent: Sequence[Vec6]) -> CycleSample:
        a = ArmSample(states[0], np.asarray(sent[0]), np.zeros(N_JOINTS))
        return CycleSample(tick.k, tick.t, a, a)

    def readings(self) -> StaticReadings:
        """Angle and raw torque averaged over each pose's hold window (the samples the loop saw)."""
        th: list[Array] = []
        tau: list[Array] = []
        spread: list[float] = []
        for a, b in self.plan.windows:
            seen = self.seen[a:b]
            if not seen.any():
                raise BcilError(f"gravity pose {len(th)}: no state was read while it was held")
            th.append(self.theta[a:b][seen].mean(axis=0))
            tau.append(self.tau_raw[a:b][seen].mean(axis=0))
            spread.append(float(np.ptp(self.theta[a:b][seen], axis=0).max()))
        return StaticReadings(np.asarray(th), np.asarray(tau), np.asarray(spread), self.plan)


@dataclass(slots=True)
class StaticReadings:
    """What the arm read at rest at each gravity pose."""

    theta: Array  # (n, 6) rad, mean over the hold window
    tau_raw: Array  # (n, 6) Nm, gravity included, mean over the hold window
    motion: Array  # (n,) rad, the largest joint's travel during its hold: near zero when it was at rest
    plan: PosePlan
    wall: float = 0.0  # s


@dataclass(slots=True)
class SessionResult:
    theta0: Array  # (6,) pose the excitation started from (rad)
    plans: list[ExcitationPlan]
    recordings: list[Recording]
    wall: float = 0.0
    extras: dict[str, Any] = field(default_factory=dict)
    static: StaticReadings | None = None  # the gravity poses, when they were run


def run_excitation(
    transport: TransportConfig,
    joints: Sequence[int],
    spec: ExcitationSpec | None = None,
    arm: ArmConfig | None = None,
    loop: LoopConfig | None = None,
    realtime: bool = False,
    progress: Progress | None = None,
    on_joint_done: Callable[[Recording], None] | None = None,
    poses: PoseSpec | None = None,
) -> SessionResult:
    """Connect, read the pose, plan and check the gravity poses (with `poses`) and every joint (SafetyError before
    anything moves), then visit the poses and excite the joints one after another, and return what was recorded.
    The arm is stopped on every exit. Progress of the poses is reported as joint -1."""
    import time

    spec = spec or ExcitationSpec.model_validate({})
    arm = arm or ArmConfig.model_validate({})
    loop = loop or LoopConfig.model_validate({})
    joints = list(joints)
    if not joints and poses is None:
        raise SafetyError("excitation refused: no joint selected and no gravity pose")
    driver = make_arm(transport, arm, loop)
    arms: list[Any] = [driver]  # KinovaGen2.name is a read-only property, ArmLike's a plain attribute
    wall0 = time.perf_counter()
    try:
        driver.connect()
        theta0 = driver.read().theta.copy()
        pose_plan = None if poses is None else plan_poses(theta0, arm, poses, loop.control_period)
        plans = plan_all(joints, theta0, arm, spec, loop.control_period) if joints else []
        static = None
        if pose_plan is not None:
            static = _visit_poses(driver, arms, pose_plan, arm, loop, realtime, progress)
        recordings: list[Recording] = []
        for plan in plans:
            cycle = ExcitationCycle(plan, arm, progress)
            result, wall = _run_cycle(driver, arms, cycle, plan.n, loop, realtime, f"joint {plan.joint}: excitation")
            rec = cycle.recording(loop.control_period)
            rec.missed = result.missed
            rec.wall = wall
            recordings.append(rec)
            if progress is not None:
                progress(plan.joint, plan.n, plan.n)
            if on_joint_done is not None:
                on_joint_done(rec)
    finally:
        driver.close()
    return SessionResult(theta0, plans, recordings, time.perf_counter() - wall0, static=static)


def _run_cycle(driver: Any, arms: list[Any], cycle: Any, n: int, loop: LoopConfig, realtime: bool,
               what: str) -> tuple[Any, float]:
    """One Runner run of `n` cycles in velocity mode: its result and wall time (s); SafetyError if it ends early."""
    import time

    # stop() leaves the idle-mode replies it did not wait for in the queue; enable() would take them for its own
    # confirmation and fail, so they are drained first.
    if isinstance(driver, KinovaGen2):
        driver.transport.drain()
    driver.enable("velocity")
    t0 = time.perf_counter()
    result = Runner(arms, cycle, loop, realtime=realtime).run(max_cycles=n)
    if not result.completed:
        raise SafetyError(f"{what} ended early ({result.reason})")
    return result, time.perf_counter() - t0


def _visit_poses(driver: Any, arms: list[Any], plan: PosePlan, arm: ArmConfig, loop: LoopConfig, realtime: bool,
                 progress: Progress | None) -> StaticReadings:
    """One Runner run through the pose plan; SafetyError if it ends early."""
    cycle = PoseCycle(plan, arm, progress)
    _, wall = _run_cycle(driver, arms, cycle, plan.n, loop, realtime, "gravity poses: the run")
    if progress is not None:
        progress(-1, plan.n, plan.n)
    out = cycle.readings()
    out.wall = wall
    return out


def identify_run(session: SessionResult, cutoff: float = 50.0, sensor_delay: float = 0.5,
                 gravity: GravityTorque | None = None) -> list[JointFit]:
    """Fit every recorded joint, with the held joints' coupling columns and the gravity torque of `gravity` (poses
    (n, 6) rad -> (n, 6) Nm; default: the model fitted to the session's static poses) taken out; raises
    IdentificationError on the first joint that cannot be fitted. `sensor_delay` (periods): see `identify_joint`;
    0.5 matches the zero-order-hold drive torque of the Kinova actuators and the simulator."""
    if gravity is None:
        gravity = identify_gravity(session).torque
    fits = []
    spec = session.plans[0].spec if session.plans else ExcitationSpec.model_validate({})
    for rec in session.recordings:
        i = rec.joint
        held = [j for j in range(rec.dtheta.shape[1]) if j != i]
        fits.append(identify_joint(
            rec.theta[:, i], rec.dtheta[:, i], rec.tau_raw[:, i], rec.period, cutoff, joint=i,
            gravity=gravity(rec.theta)[:, i], held_dtheta=rec.dtheta[:, held], held_joints=held,
            sensor_delay=sensor_delay, held_inertia=[spec.nominal_inertia[j] for j in held],
        ))
    return fits


def identify_gravity(session: SessionResult) -> StaticGravityFit:
    """Fit the gravity base parameters and the sensors' offsets to the torques read at rest at the static poses
    (`gravity_base.fit_static`); BcilError when the session did not visit them or the arm was not at rest."""
    st = session.static
    if st is None:
        raise BcilError("gravity: the session visited no static pose")
    moving = np.nonzero(st.motion > STILL_BOUND)[0]
    if len(moving):
        k = int(moving[0])
        raise BcilError(f"gravity pose {k}: the arm moved {st.motion[k]:.3g} rad while it was read (more than "
                        f"{STILL_BOUND:g} rad); it was not at rest: lengthen the settle time")
    return fit_static(st.theta, st.tau_raw)


def to_calibration(
    session: SessionResult,
    fits: Sequence[JointFit],
    base: CalibrationConfig,
    arm_name: str,
    extras: dict[str, Any] | None = None,
    gravity: StaticGravityFit | None = None,
    tool: tuple[str, float | None] = ("none", None),
) -> CalibrationConfig:
    """The calibration file's content. Joints not identified keep `base`'s values, with an infinite standard
    error, R^2 0 and an infinite residual RMS, so nobody mistakes them for measured ones. `gravity`: the fitted
    base parameters, stored as the file's `gravity` (None keeps `base`'s) with `tool` (what the hand held, and the
    mop's length in m)."""
    inf = float("inf")
    J, D, Fc = list(base.inertia), list(base.viscous), list(base.coulomb)
    se_J, se_D, se_F = [inf] * N_JOINTS, [inf] * N_JOINTS, [inf] * N_JOINTS
    r2, rms = [0.0] * N_JOINTS, [inf] * N_JOINTS
    for f in fits:
        i = f.joint
        if not f.J > 0:
            raise BcilError(f"joint {i}: identified inertia {f.J:.4g} kg m^2 is not positive; the fit failed")
        J[i], D[i], Fc[i] = f.J, f.D, f.Fc
        se_J[i], se_D[i], se_F[i] = f.stderr["J"], f.stderr["D"], f.stderr["Fc"]
        r2[i], rms[i] = f.r2, f.residual_rms
    ids = [f.joint for f in fits]
    spec = session.plans[0].spec if session.plans else ExcitationSpec.model_validate({})
    excitation: dict[str, Any] = {
        "spec": spec.model_dump(mode="json"),
        "joints": ids,
        "theta0_rad": [float(x) for x in session.theta0],
        "plans": [p.describe() for p in session.plans],
        "model": "tau_raw - g(theta) = J ddtheta + D dtheta + Fc sign(dtheta) + c, g the static-pose gravity model",
        "constant_Nm": {str(f.joint): f.c for f in fits},
    }
    if session.static is not None:
        st = session.static
        excitation["gravity_poses"] = {
            "spec": st.plan.spec.model_dump(mode="json"),
            "theta_rad": st.theta.tolist(),
            "tau_raw_Nm": st.tau_raw.tolist(),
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
        "gravity": base.gravity if gravity is None else _gravity_params(gravity, tool),
    })


def _gravity_params(g: StaticGravityFit, tool: tuple[str, float | None]) -> GravityParams:
    kind, length = tool
    # the link parameters the host evaluates: the nominal ones (with the tool held) moved the least distance that
    # gives the identified base parameters
    ref = nominal_mass_params() if kind == "none" or length is None else with_tool(nominal_mass_params(),
                                                                                 *mop_load(length))
    pi = g.basis.full(g.values, ref)
    bad = [i for i in range(len(pi)) if not pi[i, 0] > 0]
    if bad:
        raise BcilError(f"gravity: the identified model needs link {bad[0]}'s mass at {pi[bad[0], 0]:.3g} kg; "
                        "the readings are not of this arm at rest (check the tool and --mop-length)")
    return GravityParams.model_validate({
        "kind": "base-parameters", "mass": pi[:, 0].tolist(), "first_moment": pi[:, 1:].tolist(),
        "base": [{"name": n, "value": float(v), "stderr": float(e)}
                 for n, v, e in zip(g.basis.names, g.values, g.stderr, strict=True)],
        "tool": kind, "mop_length": length,
        "sensor_offset": g.sensor_offset.tolist(), "residual_rms": g.residual_rms,
        "method": f"least squares over {g.n_poses} static poses, {len(g.values)} base parameters "
                  f"and 6 sensor offsets (condition number {g.cond:.3g})",
    })
