"""KinovaGen2: one Gen2 6-DOF arm over its actuators' RS-485 message set, through any python-can transport.

The life cycle follows ros2_control's hardware interface: connect (every joint answers GET_POSITION), enable
(SWITCH_MODE to position or torque on every joint), then read / command once a cycle, and stop / close.

The actuators take position targets (POSITION_CMD_ALL, 0x14) and answer each with their values (ALL_VALUES_1-3,
0x15-0x17); they have no velocity command. Velocity mode, the paper's, is therefore the host's: each command
moves a position target by v T, and the target is kept within `lead` of the measured angle (the clamp is
counted). Position mode sends the target itself; torque mode switches the actuators with SWITCH_MODE and sends
the torque in 0x14's torque field. The torque the actuators report has gravity in it; the host removes it with its
own model (`drivers/gravity.py`).

Safety at this layer (docs/safety.md is the contract): a NaN or inf command is refused (SafetyError), commands are
clamped to the speed, torque and joint limits, a joint at its margin may not be driven further into it, the
velocity-mode target never leads the arm by more than `lead` (so a host that goes silent leaves the arm at most that
far from where it was: the actuators hold their last target and the arm comes to rest there), a reply that does not
come in time is asked for once more (GET_POSITION to that joint) and, still missing, raises ReplyTimeout, a reading
outside the physical range is refused (ReadingRefused), and an actuator's REPORT_ERROR raises ActuatorError.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from types import TracebackType

import can
import numpy as np
from can.typechecking import CanFilter

from kinova_bcil.config import ArmConfig, LoopConfig, TransportConfig
from kinova_bcil.drivers import protocol as P
from kinova_bcil.drivers.gravity import ArmGravity
from kinova_bcil.drivers.transport import Transport, TransportStats
from kinova_bcil.errors import ProtocolError, ReadingRefused, ReplyTimeout, SafetyError, TransportError
from kinova_bcil.types import N_JOINTS, ArmState, Vec6

_RAD = math.pi / 180.0
_DEG = 180.0 / math.pi
_count = np.count_nonzero
_ZEROS = [0.0] * N_JOINTS
_NO_CONFIG = [0] * N_JOINTS  # 0x14's torque_config word
# Readings beyond these are not physical for a Gen2 and mark a corrupted or faulty sensor.
_MAX_ABS_ANGLE = 100.0  # rad (joints turn continuously, so only absurd values are refused)
_SPEED_FACTOR = 4.0  # x the velocity limit
_TORQUE_FACTOR = 2.0  # x the torque limit
_MAX_CURRENT = 100.0  # A
# How far the velocity-mode target may lead the measured angle: above the tracking error of the actuators' loop
# under the largest load they hold (the torque limit over Kp: 3.7 deg on the wrist), a few degrees of drift at most.
LEAD = 5.0 * _RAD
# stop() holds each joint where it comes to rest: the measured angle plus its speed times this, the time constant of
# the actuators' critically damped position loop (the simulated one's 1/sqrt(Kp/J) = 1/40 s), so the arm
# decelerates without the overshoot of a target at the angle itself.
STOP_TIME = 1.0 / 40.0
GravityModel = Callable[[Vec6], Vec6]
_RECEIVED = (P.Command.POSITION, P.Command.ALL_VALUES_1, P.Command.REPORT_ERROR, P.Command.NACK, P.Command.ACK,
             P.Command.SWITCH_MODE_REPLY)


class ActuatorError(SafetyError):
    """An actuator reported an error (REPORT_ERROR, 0x30): the run stops and every arm is stopped."""


@dataclass(slots=True)
class DriverStats:
    cycles: int = 0
    commands: int = 0
    clamped: int = 0
    limit_blocks: int = 0
    lead_clamps: int = 0  # commands whose velocity-mode target was held back to `lead` ahead of the arm
    timeouts: int = 0
    protocol_errors: int = 0
    stale_frames: int = 0
    refused_readings: int = 0
    retries: int = 0  # cycles in which missing joints were asked once more
    joint_errors: list[tuple[int, int]] = field(default_factory=list)  # (joint index, error type)


class KinovaGen2:
    """One Kinova Gen2 6-DOF arm, driven joint by joint over its actuators' RS-485 message set.

    Use as a context manager (connect on entry, stop and close on exit), then `enable` a mode and call `read` and
    `command` once a control cycle. Everything at this face is SI (rad, rad/s, Nm, s) and per-joint numpy (6,).

    :param transport: the bus the arm is on (python-can interface and channel); default the simulated slave.
    :param arm: joint limits (rad), velocity limits (rad/s), torque limits (Nm) and the joint margin (rad).
    :param loop: control period (s) and reply timeout (s).
    :param gravity: the host's gravity model, theta (rad) -> tau (Nm); default the bare arm's (`ArmGravity()`).
    :param lead: largest distance of the velocity-mode target ahead of the measured angle (rad), 0 < lead <= 10 deg.
    :raises SafetyError: `lead` is outside its range.
    """

    def __init__(
        self,
        transport: TransportConfig | None = None,
        arm: ArmConfig | None = None,
        loop: LoopConfig | None = None,
        gravity: GravityModel | None = None,
        lead: float = LEAD,
    ) -> None:
        if not 0.0 < lead <= 10.0 * _RAD:
            raise SafetyError(f"lead {lead} rad outside (0, {10.0 * _RAD:.4f}] rad")
        self.transport_cfg = transport or TransportConfig()
        self.arm = arm or ArmConfig()
        self.loop = loop or LoopConfig()
        self.gravity: GravityModel = gravity if gravity is not None else ArmGravity()
        self.lead = lead
        self.stats = DriverStats()
        self._t: Transport | None = None
        self._tstats = TransportStats()  # the last transport's counts, kept after close for the run's summary
        self._reasm = P.Reassembler()
        self._enabled = False
        self._mode = "velocity"
        self._period = self.loop.control_period
        self._vel_limit = self.arm.arr("velocity_limit")
        self._vel_limit_l: list[float] = self._vel_limit.tolist()
        self._tau_limit = self.arm.arr("torque_limit")
        self._lower = self.arm.arr("joint_lower") + self.arm.joint_margin
        self._upper = self.arm.arr("joint_upper") - self.arm.joint_margin
        self._lower_l: list[float] = self._lower.tolist()
        self._upper_l: list[float] = self._upper.tolist()
        self._near_limit = False  # the last reading had a joint at its margin: command() runs the exact check
        self._last_theta: Vec6 | None = None
        self._last_dtheta: Vec6 = np.zeros(N_JOINTS)
        self._target_l: list[float] | None = None  # the position targets (rad) the actuators hold
        self._awaiting = False  # a 0x14 was sent: its replies are this cycle's reading
        self._cmd_frames = P.fast_frames(P.Command.POSITION_CMD_ALL, [(P.HOST, a) for a in P.JOINTS])
        self._values = P.LAYOUTS[P.Command.ALL_VALUES_1].struct.unpack  # POSITION has the same four values
        # arbitration id -> joint, for the two replies that carry the values, and the ids read past unseen
        self._value_ids = {
            c: {P.make_id(c, a, P.HOST): a - P.JOINT_BASE for a in P.JOINTS}
            for c in (P.Command.ALL_VALUES_1, P.Command.POSITION)
        }
        self._skip_ids = frozenset(
            P.make_id(c, a, P.HOST) for c in (P.Command.ALL_VALUES_2, P.Command.ALL_VALUES_3) for a in P.JOINTS
        )
        # the physical range of a reading, (6, 4) as the replies come (a row a joint): current (A), angle (deg),
        # speed (deg/s), torque (Nm)
        self._wire_limit = np.column_stack(
            [
                np.full(N_JOINTS, _MAX_CURRENT),
                np.full(N_JOINTS, _MAX_ABS_ANGLE * _DEG),
                _SPEED_FACTOR * self._vel_limit * _DEG,
                _TORQUE_FACTOR * self._tau_limit,
            ]
        )
        # read()'s one test: the range above, with the angle column narrowed to the joint margins (less 1 nrad, so
        # the slack only ever makes command() check more often)
        self._wire_centre = np.zeros((N_JOINTS, 4))
        self._wire_centre[:, 1] = (self._lower + self._upper) / 2 * _DEG
        self._wire_bound = self._wire_limit.copy()
        self._wire_bound[:, 1] = ((self._upper - self._lower) / 2 - 1e-9) * _DEG
        self._si_scale = np.array([1.0, _RAD, _RAD, 1.0])
        # the replies' 16 data bytes as they came, a joint's at 16 j: read() widens them to float64 in one call,
        # where an array built from six tuples of floats costs five times as much
        self._wire_bytes = bytearray(N_JOINTS * P.MESSAGE_BYTES)
        self._wire32 = np.frombuffer(self._wire_bytes, dtype="<f4").reshape(N_JOINTS, 4)
        self._pack_values = P.LAYOUTS[P.Command.ALL_VALUES_1].struct.pack_into

    # ----------------------------------------------------------------- life cycle
    @property
    def name(self) -> str:
        return f"{self.transport_cfg.interface}/{self.transport_cfg.channel}"

    @property
    def mode(self) -> str:
        """The command mode (velocity, position, torque) enabled last; "off" before enable() or after stop()."""
        return self._mode if self._enabled else "off"

    @property
    def transport(self) -> Transport:
        if self._t is None:
            raise TransportError(f"{self.name}: not connected")
        return self._t

    def connect(self) -> None:
        """Open the bus and check that all six joints answer GET_POSITION.

        :raises TransportError: the bus cannot be opened.
        :raises ReplyTimeout: a joint did not answer (the message names it).
        """
        if self._t is None:
            self._t = Transport(self.transport_cfg)
            self._tstats = self._t.stats
            # only what the host uses, addressed to it: ALL_VALUES_2 and _3 (two of each joint's three answers to
            # every command) never reach the driver on a bus that filters
            self._t.set_filters([CanFilter(can_id=P.make_id(c, 0, P.HOST), can_mask=(0xFFF << 16) | 0xFF,
                                           extended=True) for c in _RECEIVED])
        self._t.drain()
        self.status()

    def status(self) -> list[P.Gen2Message]:
        """Each joint's POSITION reply (current, angle, speed, torque); ReplyTimeout naming the joints that did not
        answer."""
        for a in P.JOINTS:
            self._send(P.Command.GET_POSITION, a, (0, 0, 0, 0))
        got = self._collect(P.Command.POSITION, self.loop.reply_timeout * 20)
        missing = [j for j in range(N_JOINTS) if got[j] is None]
        if missing:
            self.stats.timeouts += 1
            raise ReplyTimeout(f"{self.name}: no answer from joint(s) {', '.join(map(str, missing))}")
        self._last_theta = np.array([float(g.values[1]) * _RAD for g in got if g is not None])
        self._last_dtheta = np.array([float(g.values[2]) * _RAD for g in got if g is not None])
        return [g for g in got if g is not None]

    def enable(self, mode: str = "velocity") -> None:
        """Enter a command mode on every joint: velocity (the paper's, a host-integrated position target) and
        position switch the actuators to position control, torque to torque control (SWITCH_MODE, 0x203)."""
        if mode not in ("velocity", "position", "torque"):
            raise SafetyError(f"{self.name}: unknown command mode '{mode}'")
        self._switch(P.Mode.TORQUE if mode == "torque" else P.Mode.POSITION)
        self._mode = mode
        self._target_l = None if self._last_theta is None else self._last_theta.tolist()
        self._enabled = True

    def stop(self) -> None:
        """Hold where the arm comes to rest: the target at the measured angle plus speed x STOP_TIME (torque mode:
        back to position control first).
        Best effort: never raises, so it is safe in every exit path; without these frames the actuators hold their
        last target, at most `lead` from the arm (torque mode reverts to holding by itself)."""
        if self._t is None:
            return
        try:
            if self._enabled and self._last_theta is not None:
                if self._mode == "torque":
                    self._switch(P.Mode.POSITION, wait=False)
                self._target_l = (self._last_theta + self._last_dtheta * STOP_TIME).tolist()
                self._send_targets(self._target_l, None)
        except Exception:
            pass
        self._enabled = False

    def close(self) -> None:
        self.stop()
        if self._t is not None:
            self._t.close()
            self._t = None

    def __enter__(self) -> KinovaGen2:
        self.connect()
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()

    # ----------------------------------------------------------------- cyclic I/O
    def read(self) -> ArmState:
        """This cycle's values in SI units: the answers to the last command (ALL_VALUES_1), or, with no command
        outstanding, GET_POSITION's. A joint still missing after the reply timeout is asked once more with
        GET_POSITION; a reply carrying NaN or inf is counted and dropped, as if it never came.

        :returns: theta (rad), dtheta (rad/s), tau (Nm, gravity removed by the host's model) and tau_raw (Nm, the
            sensors' reading), each (6,), and the time (s).
        :raises ReplyTimeout: a joint's reply is still missing after the second request.
        :raises ReadingRefused: a value lies outside the physical range (a corrupted frame or a sensor fault).
        :raises ActuatorError: an actuator reported an error (REPORT_ERROR).
        """
        if self._awaiting:
            self._awaiting = False
            rows = self._gather(P.Command.ALL_VALUES_1, [None] * N_JOINTS)
        else:
            rows = self._ask(range(N_JOINTS), [None] * N_JOINTS)
        if None in rows:
            self.stats.retries += 1
            rows = self._ask([j for j in range(N_JOINTS) if rows[j] is None], rows)
            if None in rows:
                missing = [j for j in range(N_JOINTS) if rows[j] is None]
                self.stats.timeouts += 1
                raise ReplyTimeout(f"{self.name}: joint(s) {', '.join(map(str, missing))} did not answer in time")
        # (6, 4) as the rows came, a joint a row: transposed, each numpy call below would cost a tenth more
        wire = self._wire32.astype(np.float64)
        # one test for the two rare cases: a value out of its physical range, or an angle within 1 nrad of a
        # joint margin (written "inside", so it holds for neither)
        self._near_limit = False
        if _count(np.abs(wire - self._wire_centre) <= self._wire_bound) != 4 * N_JOINTS:
            if _count(np.abs(wire) > self._wire_limit):
                self._refuse_reading(wire.T)
            self._near_limit = True  # the other columns share the range's bound: it was an angle
        si = wire * self._si_scale  # deg -> rad, deg/s -> rad/s; A and Nm stay (x 1.0 is exact)
        theta, dtheta, tau_raw = si[:, 1], si[:, 2], si[:, 3]
        self._last_theta = theta
        self._last_dtheta = dtheta
        self.stats.cycles += 1
        return ArmState(theta, dtheta, tau_raw - self.gravity(theta), tau_raw, time.monotonic())

    def _ask(self, joints: range | list[int], rows: list[tuple[float, ...] | None]) -> list[tuple[float, ...] | None]:
        """GET_POSITION to `joints`, and their POSITION replies into `rows`."""
        for j in joints:
            self._send(P.Command.GET_POSITION, P.JOINT_BASE + j, (0, 0, 0, 0))
        return self._gather(P.Command.POSITION, rows)

    def _gather(self, reply: P.Command, rows: list[tuple[float, ...] | None]) -> list[tuple[float, ...] | None]:
        """Fill `rows` (joint -> four values) from `reply` frames until every joint has one or the reply timeout
        passes, each row's data bytes into `_wire_bytes`. Frames that carry no values for this read are passed over;
        errors are raised."""
        t = self.transport
        ids = self._value_ids[reply]
        skip = self._skip_ids
        unpack = self._values
        wire = self._wire_bytes
        poll = t.poll
        remaining = rows.count(None)
        deadline = time.perf_counter() + self.loop.reply_timeout
        while remaining:
            frame = poll()  # replies already waiting are taken without a clock read
            if frame is None:
                frame = t.recv(max(0.0, deadline - time.perf_counter()))
                if frame is None:
                    if time.perf_counter() >= deadline:
                        break
                    continue
            aid = frame.arbitration_id
            j = ids.get(aid) if frame.is_fd else None
            if j is None:
                if aid in skip and frame.is_fd:
                    continue
                m = self._decode_other(frame, reply)
                if m is None or m.command is not reply:
                    continue
                j, data = m.src - P.JOINT_BASE, m.values
                raw = None
            else:
                raw = frame.data
                data = unpack(raw)
            if not math.isfinite(sum(data)):
                self.stats.protocol_errors += 1  # counted and dropped, never used
                continue
            if rows[j] is not None:
                self.stats.stale_frames += 1  # a late reply of an earlier cycle: the first of this one stands
                continue
            rows[j] = data
            if raw is not None:
                wire[j << 4:(j + 1) << 4] = raw
            else:
                self._pack_values(wire, j << 4, *data)  # float32 values: packed again exactly
            remaining -= 1
        return rows

    def _decode_other(self, frame: can.Message, expected: P.Command) -> P.Gen2Message | None:
        """The generic path: split classic frames, errors raised by joints, anything not for the host; a message of
        another command than `expected` is counted as stale and still returned."""
        try:
            m = self._reasm.feed(frame)
        except ProtocolError:
            self.stats.protocol_errors += 1
            return None
        if m is None or m.dst != P.HOST or not 0 <= m.src - P.JOINT_BASE < N_JOINTS:
            return None
        j = m.src - P.JOINT_BASE
        if m.command is P.Command.REPORT_ERROR:
            kind = int(m.values[1])
            self.stats.joint_errors.append((j, kind))
            name = P.ErrorType(kind).name if kind in P.ErrorType._value2member_map_ else str(kind)
            raise ActuatorError(f"{self.name}: joint {j} reported error {kind} ({name}): stopping")
        if m.command in (P.Command.ALL_VALUES_2, P.Command.ALL_VALUES_3):
            return None
        if m.command is not expected:
            self.stats.stale_frames += 1
        return m

    def command(self, cmd: Vec6) -> Vec6:
        """Send one command per joint, clamped to the speed, torque and joint limits.

        :param cmd: shape (6,): rad/s in velocity mode, rad in position mode, Nm in torque mode.
        :returns: what was really sent, after clamping (velocity mode: the target's rate, rad/s), shape (6,).
        :raises SafetyError: a NaN or inf command (the arm is stopped first), a wrong shape, or no `enable` before.
        :raises TransportError: the frame could not be sent.
        """
        cmd = np.asarray(cmd, dtype=np.float64)
        if cmd.shape != (N_JOINTS,):
            raise SafetyError(f"{self.name}: command must have shape (6,), got {cmd.shape}")
        values = cmd.tolist()
        if not math.isfinite(sum(values)):  # a sum is finite exactly when every term is (or 1e308 overflows)
            self.stop()
            raise SafetyError(f"{self.name}: refused a non-finite command {values}")
        if not self._enabled:
            raise SafetyError(f"{self.name}: command before enable()")
        theta = self._last_theta
        if theta is None:
            raise SafetyError(f"{self.name}: command before a reading")
        if self._mode == "velocity":
            out, clamped = self._velocity_target(values, theta)
            self._send_targets(self._target_l, None)  # type: ignore[arg-type]
        elif self._mode == "position":
            out = np.clip(cmd, self._lower, self._upper)
            # never ask for a jump the arm could not make at full speed within a few cycles
            step = self._vel_limit * self._period * 5
            out = np.clip(out, theta - step, theta + step)
            self._target_l = out.tolist()
            clamped = bool(_count(out != cmd))
            self._send_targets(self._target_l, None)
        else:
            out = np.minimum(np.maximum(cmd, -self._tau_limit), self._tau_limit)
            clamped = bool(_count(out != cmd))
            self._send_targets(theta.tolist(), out.tolist())
        if clamped:
            self.stats.clamped += 1
        self.stats.commands += 1
        return out

    def _velocity_target(self, values: list[float], theta: Vec6) -> tuple[Vec6, bool]:
        """Velocity mode: clamp to the speed limits, keep a joint at its margin from going further, move the
        target by v T within `lead` of the measured angle. Returns the target's rate and whether anything was
        clamped. On plain floats, one pass over the joints: a dozen numpy calls on six numbers cost more than the
        arithmetic."""
        th = theta.tolist()
        old = self._target_l if self._target_l is not None else th
        T, lead = self._period, self.lead
        near = self._near_limit
        sent: list[float] = []
        target: list[float] = []
        clamped = blocked = held = False
        for v, lim, o, t, lo, hi in zip(values, self._vel_limit_l, old, th, self._lower_l, self._upper_l,
                                        strict=True):
            if v > lim:
                v, clamped = lim, True
            elif v < -lim:
                v, clamped = -lim, True
            # a joint at its margin may move away from the limit, never further into it
            if near and ((t <= lo and v < 0) or (t >= hi and v > 0)):
                v, blocked = 0.0, True
            x = o + v * T
            if x > t + lead:
                x, held = t + lead, True
            elif x < t - lead:
                x, held = t - lead, True
            sent.append(v)
            target.append(x)
        if blocked:
            self.stats.limit_blocks += 1
        if held:
            sent = [(x - o) / T for x, o in zip(target, old, strict=True)]  # what the arm is really told
            self.stats.lead_clamps += 1
        self._target_l = target
        return np.array(sent), clamped

    # ----------------------------------------------------------------- internals
    def _send(self, command: P.Command, dst: int, values: tuple[float | int, ...]) -> None:
        self.transport.send_all(P.encode(command, P.HOST, dst, values, fd=self.transport.fd))

    def _send_targets(self, target: list[float], torque: list[float] | None) -> None:
        """The six POSITION_CMD_ALL messages: the target (deg) in both angle fields, the torque (Nm) in torque mode."""
        deg = [x * _DEG for x in target]
        tq = torque if torque is not None else _ZEROS
        t = self.transport
        if t.fd:
            t.send_all(self._cmd_frames(deg, deg, tq, _NO_CONFIG))
        else:
            for j in range(N_JOINTS):
                self._send(P.Command.POSITION_CMD_ALL, P.JOINT_BASE + j, (deg[j], deg[j], tq[j], 0))
        self._awaiting = True

    def _switch(self, mode: P.Mode, wait: bool = True) -> None:
        """SWITCH_MODE on every joint; with `wait`, each must answer that it accepted."""
        if wait:
            # replies to an earlier unconfirmed switch (stop() does not wait) must not count as this one's
            self.stats.stale_frames += self.transport.drain()
        for a in P.JOINTS:
            self._send(P.Command.SWITCH_MODE, a, (int(mode), 0, 0, 0))
        if not wait:
            return
        got = self._collect(P.Command.SWITCH_MODE_REPLY, self.loop.reply_timeout * 20)
        ok = P.MODE_ACCEPTED[mode]
        bad = [j for j in range(N_JOINTS) if got[j] is None or got[j].values[0] != ok]  # type: ignore[union-attr]
        if bad:
            raise ReplyTimeout(f"{self.name}: joint(s) {', '.join(map(str, bad))} did not accept {mode.name} mode")

    def _collect(self, command: P.Command, timeout: float) -> list[P.Gen2Message | None]:
        """Wait for one `command` message from each joint; other traffic is decoded for errors, else dropped."""
        got: list[P.Gen2Message | None] = [None] * N_JOINTS
        remaining = N_JOINTS
        t = self.transport
        deadline = time.perf_counter() + timeout
        while remaining:
            left = deadline - time.perf_counter()
            frame = t.recv(left if left > 0 else 0.0)
            if frame is None:
                if time.perf_counter() >= deadline:
                    break
                continue
            m = self._decode_other(frame, command)
            if m is None or m.command is not command:
                continue
            j = m.src - P.JOINT_BASE
            if got[j] is None:
                remaining -= 1
            got[j] = m
        return got

    def fault_counts(self) -> dict[str, int]:
        """Every fault this arm met, for the run's summary and the episode's attributes."""
        s, ts = self.stats, self._tstats
        return {
            "timeouts": s.timeouts,
            "retries": s.retries,
            "protocol_errors": s.protocol_errors,
            "stale_frames": s.stale_frames,
            "refused_readings": s.refused_readings,
            "joint_errors": len(s.joint_errors),
            "clamped": s.clamped,
            "limit_blocks": s.limit_blocks,
            "lead_clamps": s.lead_clamps,
            "tx_errors": ts.tx_errors,
            "rx_errors": ts.rx_errors,
            "error_frames": ts.error_frames,
        }

    def _refuse_reading(self, wire: np.ndarray) -> None:
        self.stats.refused_readings += 1
        raise ReadingRefused(
            f"{self.name}: refused a reading outside the physical range "
            f"(current A {np.round(wire[0], 1).tolist()}, theta deg {np.round(wire[1], 1).tolist()}, "
            f"dtheta deg/s {np.round(wire[2], 1).tolist()}, tau Nm {np.round(wire[3], 1).tolist()})"
        )
