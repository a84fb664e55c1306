"""The first connection to a real Gen2: probe (read-only), zero the torque sensors, jog one joint slowly, and the
checks before a run at rest (`check_at_rest`: the torque sensors' offsets and the gravity model's residual).

All go through Kinova's high-level API (the base on, with its protections), never RS-485. The velocity factor is
checked by the API arm while a joint moves (`jog`, and every run's first moving cycles). docs/hardware.md walks
through them in order.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np

from kinova_bcil.config import ArmConfig, LoopConfig, TransportConfig
from kinova_bcil.drivers.kinova_sdk import binding as B
from kinova_bcil.drivers.kinova_sdk.api_arm import INTERFACE, KinovaApiArm
from kinova_bcil.errors import SafetyError
from kinova_bcil.runtime.clock import Tick
from kinova_bcil.runtime.loop import Runner
from kinova_bcil.types import ArmSample, ArmState, CycleSample, Vec6

# The candle pose (the arm straight up): every joint at 180 degrees; zeroing elsewhere bakes gravity into the zero.
CANDLE_DEG = 180.0
CANDLE_TOLERANCE_DEG = 5.0
JOG_MAX_ANGLE_DEG = 15.0
JOG_MAX_SPEED_DEG = 10.0


@dataclass
class DeviceInfo:
    serial: str
    model: str
    firmware: str
    theta_deg: list[float]


@dataclass
class ProbeReport:
    library: str
    flavour: str
    api_version: str
    devices: list[DeviceInfo]


def probe(sdk_dir: str | None) -> ProbeReport:
    """Load the SDK, list its arms and read each one's joint angles. Moves nothing, switches nothing.

    :raises LibraryNotFound: no SDK where the settings say
    :raises NoDevice: no arm (Kinova's 1015)
    """
    sdk = B.load(sdk_dir)
    sdk.call("InitAPI")
    try:
        version = ".".join(map(str, sdk.api_version())) if sdk.has("GetAPIVersion") else "unknown"
        out = []
        for d in sdk.devices():
            sdk.call("SetActiveDevice", d)
            theta = sdk.angular("GetAngularPosition")
            out.append(DeviceInfo(d.SerialNumber.decode(errors="replace"), d.Model.decode(errors="replace"),
                                  f"{d.VersionMajor}.{d.VersionMinor}.{d.VersionRelease}", theta))
        return ProbeReport(sdk.command_path, sdk.flavour, version, out)
    finally:
        sdk.call("CloseAPI")


def _api_arm(serial: str, sdk_dir: str | None, arm: ArmConfig | None, loop: LoopConfig | None) -> KinovaApiArm:
    kw = {"sdk_dir": sdk_dir} if sdk_dir else {}
    return KinovaApiArm(TransportConfig(interface=INTERFACE, channel=serial, kwargs=kw), arm, loop)


def candle_offsets(theta_deg: Sequence[float]) -> list[float]:
    """Each joint's distance from the candle pose (deg, wrapped to -180..180)."""
    return [((t - CANDLE_DEG + 180.0) % 360.0) - 180.0 for t in theta_deg]


def zero_torque(serial: str, sdk_dir: str | None) -> list[float]:
    """Zero the six torque sensors (SetTorqueZero) once the arm is checked to be in the candle pose.

    :returns: the joint angles it was zeroed at (deg)
    :raises SafetyError: a joint more than CANDLE_TOLERANCE_DEG from the candle pose
    """
    a = _api_arm(serial, sdk_dir, None, None)
    a.connect()
    try:
        theta = a.angles_deg()
        off = candle_offsets(theta)
        bad = [f"joint {j + 1} at {theta[j]:.1f} deg" for j in range(6) if abs(off[j]) > CANDLE_TOLERANCE_DEG]
        if bad:
            raise SafetyError(
                f"not in the candle pose (every joint at {CANDLE_DEG:g} +- {CANDLE_TOLERANCE_DEG:g} deg): "
                f"{', '.join(bad)}; move the arm there with the joystick first"
            )
        a.zero_torque_sensors()
        return theta
    finally:
        a.close()


class JogCycle:
    """One joint to `target` (rad) at most `speed` (rad/s), the others held at zero velocity."""

    def __init__(self, joint: int, delta: float, speed: float, gain: float = 2.0) -> None:
        self.joint, self.delta, self.speed, self.gain = joint, delta, speed, gain
        self.target = math.nan
        self.done = False

    def reset(self, states: Sequence[ArmState]) -> None:
        self.target = float(states[0].theta[self.joint]) + self.delta

    def compute(self, tick: Tick, states: Sequence[ArmState]) -> list[Vec6]:
        cmd = np.zeros(6)
        err = self.target - float(states[0].theta[self.joint])
        self.done = abs(err) < math.radians(0.1)
        if not self.done:
            cmd[self.joint] = float(np.clip(self.gain * err, -self.speed, self.speed))
        return [cmd]

    def sample(self, tick: Tick, states: Sequence[ArmState], sent: Sequence[Vec6]) -> CycleSample:
        s = ArmSample(states[0], sent[0], np.zeros(6))
        return CycleSample(tick.k, tick.t, s, s, {})


def jog(serial: str, sdk_dir: str | None, joint: int, angle_deg: float, speed_deg: float, loop: LoopConfig,
        realtime: bool = True, arm: ArmConfig | None = None) -> tuple[float, float]:
    """Move joint `joint` (1-6) by `angle_deg` at most `speed_deg` deg/s through the API, then stop.

    :returns: (start, end) angle of the joint (deg)
    :raises SafetyError: an angle or a speed beyond the jog's bounds, or the move did not finish in time
    """
    if not 1 <= joint <= 6:
        raise SafetyError(f"joint must be 1..6, got {joint}")
    if not 0 < abs(angle_deg) <= JOG_MAX_ANGLE_DEG:
        raise SafetyError(f"a jog moves at most {JOG_MAX_ANGLE_DEG:g} deg, asked {angle_deg:g}")
    if not 0 < speed_deg <= JOG_MAX_SPEED_DEG:
        raise SafetyError(f"a jog runs at most {JOG_MAX_SPEED_DEG:g} deg/s, asked {speed_deg:g}")
    a = _api_arm(serial, sdk_dir, arm, loop)
    cycle = JogCycle(joint - 1, math.radians(angle_deg), math.radians(speed_deg))
    first: list[float] = []
    last: list[float] = []

    def watch(s: CycleSample) -> None:
        if not first:
            first.append(math.degrees(s.master.state.theta[joint - 1]))
        last[:] = [math.degrees(s.master.state.theta[joint - 1])]
        if cycle.done:
            runner.request_stop()

    a.connect()
    try:
        a.enable("velocity")
        runner = Runner([a], cycle, loop, realtime=realtime, listeners=[watch])
        r = runner.run(duration=abs(angle_deg) / speed_deg * 3 + 3.0)
    finally:
        a.close()
    if not cycle.done:
        raise SafetyError(f"joint {joint} did not reach its target in time ({r.reason}); stopped")
    return first[0], last[0]


# ------------------------------------------------------------------------------------------ checks before a run


@dataclass(frozen=True)
class RestBounds:
    """What the checks at rest allow (Nm). Offsets drift (kinova-ros #366, #411); the gravity model is the host's,
    identified (`bcil identify`) or nominal."""

    offset: float = 0.3  # a torque sensor's reading beyond gravity, on a joint gravity cannot load at this pose
    unloaded: float = 0.5  # a joint counts as unloaded where the model's gravity torque is below this
    gravity_abs: float = 0.4  # the gravity model's residual allowed on every joint ...
    gravity_rel: float = 0.05  # ... plus this share of the joint's gravity torque (identification's 5%)
    still_deg: float = 0.2  # the arm counts as at rest when no joint moves more than this over the samples


@dataclass
class RestCheck:
    """Readings at rest and what the checks made of them. theta in rad, torques in Nm, per joint."""

    theta: list[float]
    tau_raw: list[float]  # the torque sensors' mean over the samples
    gravity: list[float]  # the host's model at theta
    residual: list[float]  # tau_raw - gravity
    unloaded: list[int]  # joints (0-based) the offset check covered
    problems: list[str] = field(default_factory=list)  # one line each, what to do

    @property
    def ok(self) -> bool:
        return not self.problems


def rest_readings(a: KinovaApiArm, samples: int = 20, still_deg: float = 0.2) -> tuple[list[float], list[float]]:
    """The joint angles (rad) and the torque sensors' mean (Nm) over `samples` readings at rest.

    :raises SafetyError: a joint moved more than `still_deg` meanwhile: the checks need the arm still
    """
    thetas, taus = [], []
    for _ in range(samples):
        thetas.append(a.angles_deg())
        taus.append(a.torques_raw())
    th = np.array(thetas)
    spread = th.max(axis=0) - th.min(axis=0)
    if spread.max() > still_deg:
        j = int(spread.argmax())
        raise SafetyError(f"the arm is not at rest: joint {j + 1} moved {spread[j]:.2f} deg while being read; "
                          "let it come to rest and check again")
    return np.radians(th.mean(axis=0)).tolist(), np.array(taus).mean(axis=0).tolist()


def judge_at_rest(theta: Sequence[float], tau_raw: Sequence[float], gravity: Callable[[Vec6], Vec6],
                  bounds: RestBounds = RestBounds()) -> RestCheck:
    """The two checks on readings at rest.

    Offsets: on a joint the model's gravity hardly loads at this pose (joint 1 always; in the candle pose all), the
    reading at rest is its sensor's offset. Gravity: on every joint the reading less the model's torque; where it
    is beyond the bound, either the offsets or the model are off, and zeroing comes first because it is cheap.
    """
    th = np.asarray(theta, dtype=np.float64)
    tau = np.asarray(tau_raw, dtype=np.float64)
    g = np.asarray(gravity(th), dtype=np.float64)
    r = tau - g
    unloaded = [j for j in range(6) if abs(g[j]) < bounds.unloaded]
    out = RestCheck(th.tolist(), tau.tolist(), g.tolist(), r.tolist(), unloaded)
    drift = [j for j in unloaded if abs(r[j]) > bounds.offset]
    if drift:
        j = max(drift, key=lambda k: abs(r[k]))
        out.problems.append(
            f"torque offset drifted: joint {j + 1} reads {r[j]:+.2f} Nm at rest where gravity loads it "
            f"{g[j]:+.2f} Nm (bound {bounds.offset:g} Nm); run `bcil hw zero-torque` in the candle pose")
    allowed = bounds.gravity_abs + bounds.gravity_rel * np.abs(g)
    off = [j for j in range(6) if abs(r[j]) > allowed[j] and j not in drift]
    if off:
        j = max(off, key=lambda k: abs(r[k]) - allowed[k])
        out.problems.append(
            f"the gravity model misses {r[j]:+.2f} Nm at joint {j + 1} at the start pose (model {g[j]:+.2f} Nm, "
            f"bound {allowed[j]:.2f} Nm); zero the torque sensors in the candle pose (`bcil hw zero-torque`) and, "
            "if it stays, identify the arm with its tool (`bcil identify`)")
    return out


def check_at_rest(serial: str, sdk_dir: str | None, gravity: Callable[[Vec6], Vec6],
                  bounds: RestBounds = RestBounds(), samples: int = 20) -> RestCheck:
    """Read the arm at rest through the API and judge its torque offsets and the gravity model (`gravity`: the
    host's, theta rad -> Nm) at its pose. Moves nothing."""
    a = _api_arm(serial, sdk_dir, None, None)
    a.connect()
    try:
        theta, tau = rest_readings(a, samples, bounds.still_deg)
    finally:
        a.close()
    return judge_at_rest(theta, tau, gravity, bounds)
