"""KinovaApiArm: a Gen2 arm through the base's high-level API, the configuration the paper used.

A second implementation of the arm face the runner drives (connect, enable, read, command, stop), beside
KinovaGen2 over RS-485. The base runs its own 10 ms loop: velocity commands are ANGULAR_VELOCITY trajectory points
(deg/s) sent with SendAdvanceTrajectory once a control period (10 ms: faster fills the base's 2000-point buffer,
slower and the arm does not reach the speed; the base stops the arm when they stop, its own watchdog). Readings
come from the getters: GetAngularPosition (deg), GetAngularVelocity (deg/s), GetAngularForce (Nm) and, without a
host gravity model, GetAngularForceGravityFree, one USB transaction each. With the host's model (`gravity`: the
arm's identified links and its tool, what every run passes), tau is GetAngularForce less that model, as KinovaGen2
makes it: the base's own gravity estimate is the nominal arm with no tool and no per-arm calibration (kinova-ros
#366, #411), so a mop's weight would stay in tau; and one getter fewer is read.

The velocity factor is checked, not assumed: common firmware reports half the true joint speed (public drivers
multiply by 2), so the reading is scaled by `velocity_factor` (default 2) and, while the arm moves, compared with
the speed the position readings give (a least-squares ratio over `velocity_check_samples` moving samples). A ratio
outside 0.8-1.25 stops the arm with a SafetyError naming the factor that would fit. Both speeds are averaged over
windows of `_WINDOW` cycles (the positions' over the longer of the window's periods and its wall-clock time: a
lock-step simulator runs ahead of the wall, a paced loop that overran behind its periods), and a window counts
where both show motion: the
reading is noisy (kinova-ros #381) and the base moves its joints on its own 10 ms tick, so one cycle's pair is
not a fair sample, and a noisy reading selected on its own size would bias the ratio.

`calls_per_cycle` bounds the getters a cycle may afford: the position every cycle, the others in turn (a value not
read this cycle is the last one read; more calls than getters make none extra). Each call blocks on USB, about
USB_CALL_TIME (kinova-ros's 9 calls a cycle reach 40 Hz, #281), so by default a cycle makes as many as
`USB_BUDGET` of its period holds with the trajectory point: 2 getters at 10 ms (3 calls, 8.3 ms; `python
benchmarks/bench_sdk.py --timing` measures it).
Torque mode goes through SwitchTrajectoryTorque and
SendAngularTorqueCommand (the base reverts to position after 250 ms without one). Safety as in KinovaGen2: a
non-finite command is refused, commands are clamped to the speed and torque limits, a joint at its margin may not be
driven further into it, a getter's timeout is a missed reply (ReplyTimeout: the runner holds), a reading out of
the physical range is refused (ReadingRefused), and stop() never raises.
"""

from __future__ import annotations

import ctypes
import math
import time
from dataclasses import dataclass
from types import TracebackType

import numpy as np

from kinova_bcil.config import ArmConfig, LoopConfig, TransportConfig
from kinova_bcil.drivers.kinova_gen2 import GravityModel, ReadingRefused
from kinova_bcil.drivers.kinova_sdk import binding as B
from kinova_bcil.drivers.kinova_sdk.usb_bus import Session, select, session
from kinova_bcil.errors import ReplyTimeout, SafetyError
from kinova_bcil.types import N_JOINTS, ArmState, Vec6

INTERFACE = "kinova-api"
_RAD = math.pi / 180.0
_DEG = 180.0 / math.pi
_GETTERS = ("GetAngularVelocity", "GetAngularForceGravityFree", "GetAngularForce")
_HOST_GETTERS = ("GetAngularVelocity", "GetAngularForce")  # with the host's gravity model: no gravity-free torque
_MOVING = 0.02  # rad/s: a window counts towards the velocity check where both speeds exceed this
_WINDOW = 10  # cycles a velocity-check window spans (100 ms at 10 ms)
USB_CALL_TIME = 1.0 / 40.0 / 9  # s a high-level API call blocks over USB: 25 ms / 9 calls (kinova-ros #281, #372)
USB_BUDGET = 0.85  # share of the period the USB calls may take; the rest is the host's work and the calls' jitter


def default_calls_per_cycle(period: float) -> int:
    """Getters a cycle of `period` (s) affords beside its trajectory point, 2..4."""
    return max(2, min(4, int(USB_BUDGET * period / USB_CALL_TIME) - 1))


@dataclass(slots=True)
class ApiStats:
    cycles: int = 0
    commands: int = 0
    clamped: int = 0
    limit_blocks: int = 0
    timeouts: int = 0
    refused_readings: int = 0
    sdk_calls: int = 0
    velocity_ratio: float = float("nan")  # true speed / scaled reading, once checked


class KinovaApiArm:
    def __init__(self, transport: TransportConfig, arm: ArmConfig | None = None, loop: LoopConfig | None = None,
                 velocity_factor: float = 2.0, calls_per_cycle: int | None = None,
                 velocity_check_samples: int = 100, gravity: GravityModel | None = None) -> None:
        """One arm through the high-level API.

        :param transport: interface "kinova-api", channel the arm's serial; kwargs may hold sdk_dir,
            velocity_factor, calls_per_cycle
        :param velocity_factor: true speed / GetAngularVelocity's reading expected (2 on common firmware), checked
        :param calls_per_cycle: getter calls a cycle may make, 2..4 (the position and at least one other); None:
            what the loop's period affords (`default_calls_per_cycle`)
        :param gravity: the host's gravity model (theta rad -> Nm): tau = GetAngularForce less it; None: tau is the
            base's GetAngularForceGravityFree
        """
        kw = dict(transport.kwargs)
        self.transport_cfg = transport
        self.arm = arm or ArmConfig()
        self.loop = loop or LoopConfig()
        self.sdk_dir: str | None = kw.pop("sdk_dir", None)
        self.velocity_factor = float(kw.pop("velocity_factor", velocity_factor))
        calls = kw.pop("calls_per_cycle", calls_per_cycle)
        self.calls_per_cycle = int(calls) if calls is not None else default_calls_per_cycle(
            self.loop.control_period)
        if kw:
            raise SafetyError(f"{INTERFACE}: unknown option(s) {sorted(kw)}")
        if not 2 <= self.calls_per_cycle <= 4:
            raise SafetyError(f"{INTERFACE}: calls_per_cycle must be 2..4, got {self.calls_per_cycle}")
        if not 0.1 <= self.velocity_factor <= 10:
            raise SafetyError(f"{INTERFACE}: velocity_factor {self.velocity_factor} is not plausible")
        self.serial = transport.channel
        self.gravity = gravity
        self._getters = _HOST_GETTERS if gravity is not None else _GETTERS
        self.stats = ApiStats()
        self._check_n = velocity_check_samples
        self._sfv = self._svv = 0.0
        self._nv = 0
        # the open velocity-check window: its first position, the readings' sum and count, its cycles
        self._w_theta: Vec6 | None = None
        self._w_t = 0.0
        self._w_sum = np.zeros(N_JOINTS)
        self._w_n = 0
        self._w_cycles = 0
        self._s: B.Sdk | None = None
        self._session: Session | None = None
        self._enabled = False
        self._mode = "velocity"
        self._turn = 0
        self._vel_limit = self.arm.arr("velocity_limit")
        self._tau_limit = self.arm.arr("torque_limit")
        self._lower = self.arm.arr("joint_lower") + self.arm.joint_margin
        self._upper = self.arm.arr("joint_upper") - self.arm.joint_margin
        self._last: dict[str, np.ndarray] = {}
        self._last_theta: Vec6 | None = None
        self._point = B.TrajectoryPoint()
        self._point.Position.Type = B.ANGULAR_VELOCITY
        self._torque = (ctypes.c_float * B.COMMAND_SIZE)()

    @property
    def name(self) -> str:
        return f"{INTERFACE}/{self.serial}"

    # ----------------------------------------------------------------- life cycle
    def connect(self) -> None:
        """InitAPI, make this arm the active device, start the control API in angular control."""
        if self._session is None:
            s = session(self.sdk_dir, api=True)
            s.open()
            self._session = s
            self._s = s.sdk
        try:
            self._use()
            # public drivers stop and start the control API once more: after a cold boot the first start may not take
            self._call("StartControlAPI")
            self._call("StopControlAPI")
            self._call("StartControlAPI")
            self._call("SetAngularControl")
            self._read_all()
        except BaseException:
            self.close()
            raise

    def enable(self, mode: str = "velocity") -> None:
        """velocity: ANGULAR_VELOCITY trajectory points; torque: the API's torque mode."""
        if mode not in ("velocity", "torque"):
            raise SafetyError(f"{self.name}: the high-level API offers velocity and torque mode, not '{mode}'")
        self._use()
        self._call("EraseAllTrajectories")
        if mode == "torque":
            self._call("SetTorqueSafetyFactor", ctypes.c_float(1.0))
            self._call("SwitchTrajectoryTorque", 1)
        self._mode = mode
        self._enabled = True

    def stop(self) -> None:
        """Zero velocity (or torque), then erase the base's trajectory buffer. Never raises."""
        if self._s is None:
            return
        try:
            self._use()
            if self._enabled:
                if self._mode == "torque":
                    self._send_torque(np.zeros(N_JOINTS))
                    self._call("SwitchTrajectoryTorque", 0)
                else:
                    self._send_velocity(np.zeros(N_JOINTS))
            self._call("EraseAllTrajectories")
        except Exception:  # the base stops the arm by itself when velocity points stop coming
            pass
        self._enabled = False

    def close(self) -> None:
        self.stop()
        if self._session is not None:
            self._session.close()
            self._session = None
            self._s = None

    def __enter__(self) -> KinovaApiArm:
        self.connect()
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()

    # ----------------------------------------------------------------- cyclic I/O
    def read(self) -> ArmState:
        """The position every cycle and the other getters within calls_per_cycle, in SI units."""
        self._use()
        theta_deg = self._get("GetAngularPosition")
        extra = self.calls_per_cycle - 1
        g = self._getters
        names = [g[(self._turn + i) % len(g)] for i in range(min(extra, len(g)))]
        self._turn = (self._turn + len(names)) % len(g)
        for n in names:
            self._last[n] = self._get(n)
        theta = theta_deg * _RAD
        dtheta = self._last["GetAngularVelocity"] * (_RAD * self.velocity_factor)
        tau_raw = self._last["GetAngularForce"]
        if self.gravity is not None:  # the torque and the angles of the same cycle when both were read in it
            tau = tau_raw - np.asarray(self.gravity(theta), dtype=np.float64)
        else:
            tau = self._last["GetAngularForceGravityFree"]
        self._check_reading(theta, dtheta, tau, tau_raw)
        self._check_velocity(theta, dtheta if "GetAngularVelocity" in names else None)
        self._last_theta = theta
        self.stats.cycles += 1
        return ArmState(theta, dtheta, tau.copy(), tau_raw.copy(), time.monotonic())

    def command(self, cmd: Vec6) -> Vec6:
        """rad/s in velocity mode, Nm in torque mode, shape (6,). Returns what was really sent after clamping."""
        cmd = np.asarray(cmd, dtype=np.float64)
        if cmd.shape != (N_JOINTS,):
            raise SafetyError(f"{self.name}: command must have shape (6,), got {cmd.shape}")
        if not math.isfinite(float(cmd.sum())):
            self.stop()
            raise SafetyError(f"{self.name}: refused a non-finite command {cmd.tolist()}")
        if not self._enabled:
            raise SafetyError(f"{self.name}: command before enable()")
        self._use()
        if self._mode == "torque":
            out = np.clip(cmd, -self._tau_limit, self._tau_limit)
            self._send_torque(out)
        else:
            out = np.clip(cmd, -self._vel_limit, self._vel_limit)
            if self._last_theta is not None:
                th = self._last_theta
                into = ((th <= self._lower) & (out < 0)) | ((th >= self._upper) & (out > 0))
                if into.any():
                    out = np.where(into, 0.0, out)
                    self.stats.limit_blocks += 1
            self._send_velocity(out)
        if bool((out != cmd).any()):
            self.stats.clamped += 1
        self.stats.commands += 1
        return out

    def angles_deg(self) -> list[float]:
        """The six joint angles as the base reports them (deg), outside the cycle."""
        self._use()
        return self._get("GetAngularPosition").tolist()

    def torques_raw(self) -> list[float]:
        """The six joints' torque sensors as GetAngularForce reports them (Nm, gravity in them), outside the
        cycle."""
        self._use()
        return self._get("GetAngularForce").tolist()

    def zero_torque_sensors(self) -> None:
        """SetTorqueZero on the six actuators: their present torque becomes zero (do it in the candle pose)."""
        self._use()
        for address in B.JOINT_ADDRESSES:
            self._call("SetTorqueZero", address)

    def fault_counts(self) -> dict[str, int]:
        s = self.stats
        return {"timeouts": s.timeouts, "refused_readings": s.refused_readings, "clamped": s.clamped,
                "limit_blocks": s.limit_blocks}

    # ----------------------------------------------------------------- internals
    def _use(self) -> None:
        """Make this arm the SDK's active device (the SDK holds one per process)."""
        if self._session is None:
            raise SafetyError(f"{self.name}: not connected")
        if self._session.active != self.serial:
            select(self._session, self.serial)

    def _call(self, name: str, *args: object) -> None:
        assert self._s is not None
        self.stats.sdk_calls += 1
        self._s.call(name, *args)

    def _get(self, getter: str) -> np.ndarray:
        assert self._s is not None
        self.stats.sdk_calls += 1
        try:
            return np.array(self._s.angular(getter))
        except B.SdkTimeout as e:
            self.stats.timeouts += 1
            raise ReplyTimeout(f"{self.name}: {e}") from None

    def _read_all(self) -> None:
        for n in self._getters:
            self._last[n] = self._get(n)

    def _send_velocity(self, v: Vec6) -> None:
        a = self._point.Position.Actuators
        d = (v * _DEG).tolist()
        a.Actuator1, a.Actuator2, a.Actuator3, a.Actuator4, a.Actuator5, a.Actuator6 = d
        self._call("SendAdvanceTrajectory", self._point)

    def _send_torque(self, tau: Vec6) -> None:
        for j in range(N_JOINTS):
            self._torque[j] = float(tau[j])
        self._call("SendAngularTorqueCommand", self._torque)

    def _check_reading(self, theta: Vec6, dtheta: Vec6, tau: Vec6, tau_raw: Vec6) -> None:
        ok = (
            np.all(np.abs(theta) < 100.0)
            and np.all(np.abs(dtheta) <= 4 * self._vel_limit)
            and np.all(np.abs(tau) <= 4 * self._tau_limit)
            and np.all(np.abs(tau_raw) <= 2 * self._tau_limit)
        )
        if not ok:  # also catches NaN
            self.stats.refused_readings += 1
            raise ReadingRefused(
                f"{self.name}: refused a reading outside the physical range (theta rad {np.round(theta, 2).tolist()}, "
                f"dtheta rad/s {np.round(dtheta, 2).tolist()}, tau Nm {np.round(tau, 1).tolist()})"
            )

    def _check_velocity(self, theta: Vec6, dtheta: Vec6 | None) -> None:
        """Accumulate the fit of the positions' speed against the scaled velocity reading (`dtheta`: None in a
        cycle that did not read it), one window of _WINDOW cycles at a time."""
        if self._nv >= self._check_n:
            return
        now = time.perf_counter()
        if self._w_theta is None:
            self._w_theta, self._w_t = theta, now
            self._w_sum[:], self._w_n, self._w_cycles = 0.0, 0, 0
            return
        if dtheta is not None:
            self._w_sum += dtheta
            self._w_n += 1
        self._w_cycles += 1
        if self._w_cycles < _WINDOW:
            return
        elapsed, n = max(_WINDOW * self.loop.control_period, now - self._w_t), self._w_n
        fd = (theta - self._w_theta) / elapsed
        v = self._w_sum / max(n, 1)  # the window's mean reading
        self._w_theta, self._w_t = theta, now
        self._w_sum, self._w_n, self._w_cycles = np.zeros(N_JOINTS), 0, 0
        if n == 0:
            return
        moving = (np.abs(v) > _MOVING) & (np.abs(fd) > _MOVING)
        if not moving.any():
            return
        self._sfv += n * float(np.dot(fd[moving], v[moving]))
        self._svv += n * float(np.dot(v[moving], v[moving]))
        self._nv += n * int(moving.sum())
        if self._nv < self._check_n:
            return
        ratio = self._sfv / self._svv
        self.stats.velocity_ratio = ratio
        if not 0.8 <= ratio <= 1.25:
            self.stop()
            raise SafetyError(
                f"{self.name}: GetAngularVelocity x {self.velocity_factor:g} reads {1 / ratio:.2f} x the speed the "
                f"positions give; this firmware needs velocity_factor {self.velocity_factor * ratio:.2g}"
            )


def is_api(cfg: TransportConfig) -> bool:
    return cfg.interface == INTERFACE
