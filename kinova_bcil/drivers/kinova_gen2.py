"""KinovaGen2: one Gen2 6-DOF arm in joint velocity mode (or position / torque mode), over any transport.

The life cycle follows ros2_control's hardware interface: connect (find the six joints), enable (enter velocity
mode with the arm-side watchdog armed), then read / command once a cycle, and stop / close. Leaving the context
manager, an exception or Ctrl-C stops the arm: zero velocity, then idle (the joints brake and hold).

Safety at this layer: a NaN or inf command is refused (SafetyError), commands are clamped to the speed limits, a
joint near its limit may not be driven further into it, a reply that does not come in time is asked for once more
(a state request to that joint alone) and, still missing, raises ReplyTimeout, a reading outside the physical range
is refused (ReadingRefused), and every SET_MODE arms the arm's own watchdog, which brakes the joints when velocity
commands stop. docs/safety.md is the contract.
"""

from __future__ import annotations

import math
import struct
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from types import TracebackType
from typing import Any

import can
import numpy as np

from kinova_bcil.config import ArmConfig, LoopConfig, TransportConfig
from kinova_bcil.drivers import protocol as P
from kinova_bcil.drivers.transport import Transport, TransportStats
from kinova_bcil.errors import ProtocolError, ReplyTimeout, SafetyError, TransportError
from kinova_bcil.types import N_JOINTS, ArmState, Vec6

_RAD = math.pi / 180.0
_DEG = 180.0 / math.pi
# np.count_nonzero answers "any?" in a third of the time of ndarray.any(), which matters in a 1 kHz Python loop.
_RAD6 = np.full(N_JOINTS, _RAD)
_count = np.count_nonzero
_STATE_BYTES = P.MESSAGE_BYTES  # a JOINT_STATE reply's CAN FD payload
# Readings beyond these are not physical for a Gen2 and mark a corrupted or faulty sensor.
_MAX_ABS_ANGLE = 100.0  # rad (joints turn continuously, so only absurd values are refused)
_SPEED_FACTOR = 4.0  # x the velocity limit
_TORQUE_FACTOR = 2.0  # x the torque limit


class ReadingRefused(SafetyError):
    """A complete set of replies arrived but a value is outside the physical range: a corrupted frame or a sensor
    fault. The runner treats it like a missed reply (docs/safety.md)."""


@dataclass(slots=True)
class DriverStats:
    cycles: int = 0
    commands: int = 0
    clamped: int = 0
    limit_blocks: int = 0
    timeouts: int = 0
    protocol_errors: int = 0
    stale_frames: int = 0
    refused_readings: int = 0
    retries: int = 0  # cycles in which missing joints were asked once more
    joint_errors: list[tuple[int, int]] = field(default_factory=list)  # (joint index, error code)


class KinovaGen2:
    def __init__(
        self,
        transport: TransportConfig | None = None,
        arm: ArmConfig | None = None,
        loop: LoopConfig | None = None,
        watchdog_timeout: float = 0.05,
    ) -> None:
        self.transport_cfg = transport or TransportConfig()
        self.arm = arm or ArmConfig()
        self.loop = loop or LoopConfig()
        self.watchdog_ms = max(1, round(watchdog_timeout * 1000))
        self.stats = DriverStats()
        self._t: Transport | None = None
        self._tstats = TransportStats()  # the last transport's counts, kept after close for the run's summary
        self._reasm = P.Reassembler()
        self._seq = 0
        self._enabled = False
        self._mode = P.Mode.VELOCITY
        self._vel_limit = self.arm.arr("velocity_limit")
        self._tau_limit = self.arm.arr("torque_limit")
        self._lower = self.arm.arr("joint_lower") + self.arm.joint_margin
        self._upper = self.arm.arr("joint_upper") - self.arm.joint_margin
        self._near_limit = False  # the last reading had a joint at its margin: command() runs the exact check
        self._neg_vel_limit = -self._vel_limit
        self._neg_tau_limit = -self._tau_limit
        self._reply_timeout = self.loop.reply_timeout
        self._vel_limit_l: list[float] = self._vel_limit.tolist()
        self._last_theta: Vec6 | None = None
        self._encoders: dict[P.Command, list[Callable[..., can.Message]]] = {}
        # each joint's JOINT_STATE payload of this cycle (16 bytes, wire layout), decoded all six at once
        self._rows: list[bytes | bytearray | None] = [None] * N_JOINTS
        self._state_ids = {P.make_id(P.Command.JOINT_STATE, a, P.HOST): a - P.JOINT_BASE for a in P.JOINTS}
        state_struct = P.LAYOUTS[P.Command.JOINT_STATE].struct
        self._state_unpack = state_struct.unpack_from
        self._state_pack = state_struct.pack
        # the six payloads in one call; through struct rather than np.frombuffer, whose float32 -> float64 cast
        # warns on a signalling NaN (a flipped bit can make one)
        self._block_unpack = struct.Struct("<" + state_struct.format[1:] * N_JOINTS).unpack
        self._state_request: Callable[..., can.Message] = P.fast_encoder(
            P.Command.STATE_REQUEST, P.HOST, P.BROADCAST, self.transport_cfg.fd
        )
        # The tables below are laid out as the six payloads decode, joint by joint and four fields a joint, flat,
        # so the block needs neither reshape nor transpose. The physical range of a reading, in wire units (deg,
        # deg/s, Nm, Nm):
        self._wire_limit = np.vstack(
            [
                np.full(N_JOINTS, _MAX_ABS_ANGLE * _DEG),
                _SPEED_FACTOR * self._vel_limit * _DEG,
                _TORQUE_FACTOR * self._tau_limit,
                2 * _TORQUE_FACTOR * self._tau_limit,
            ]
        ).T.ravel()
        # read()'s one test, in wire units: an angle within 1 nrad of a joint margin (the slack only ever makes
        # command() check more often), or a speed or torque beyond the range above. It is written "inside", so a
        # NaN fails it too and one comparison also finds a reply that was not yet checked to be finite.
        centre = (self._lower + self._upper) / 2
        half = (self._upper - self._lower) / 2 - 1e-9
        self._wire_centre = np.zeros(4 * N_JOINTS)
        self._wire_centre[0::4] = centre * _DEG
        self._wire_bound = self._wire_limit.copy()
        self._wire_bound[0::4] = half * _DEG
        self._si_scale = np.vstack([_RAD6, _RAD6, np.ones(N_JOINTS), np.ones(N_JOINTS)]).T.ravel()

    # ----------------------------------------------------------------- life cycle
    @property
    def name(self) -> str:
        return f"{self.transport_cfg.interface}/{self.transport_cfg.channel}"

    @property
    def transport(self) -> Transport:
        if self._t is None:
            raise TransportError(f"{self.name}: not connected")
        return self._t

    def connect(self) -> None:
        """Open the bus and check that all six joints answer a status request."""
        if self._t is None:
            self._t = Transport(self.transport_cfg)
            self._tstats = self._t.stats
        self._t.drain()
        self.status()

    def status(self) -> list[P.Gen2Message]:
        """Each joint's STATUS reply; ReplyTimeout naming the joints that did not answer."""
        for j in range(N_JOINTS):
            self._send(P.Command.STATUS_REQUEST, P.joint_address(j), (self._next_seq(),))
        got = self._collect(P.Command.STATUS, self.loop.reply_timeout * 20)
        missing = [j for j in range(N_JOINTS) if got[j] is None]
        if missing:
            self.stats.timeouts += 1
            raise ReplyTimeout(f"{self.name}: no answer from joint(s) {', '.join(map(str, missing))}")
        return [g for g in got if g is not None]

    def enable(self, mode: str = "velocity") -> None:
        """Enter a command mode on every joint (velocity: the Gen2's; position, torque: other arms), with the
        arm's command watchdog armed."""
        try:
            self._mode = {"velocity": P.Mode.VELOCITY, "position": P.Mode.POSITION, "torque": P.Mode.TORQUE}[mode]
        except KeyError:
            raise SafetyError(f"{self.name}: unknown command mode '{mode}'") from None
        self._set_mode(self._mode)
        self._enabled = True

    def stop(self) -> None:
        """Zero velocity, then idle. Best effort: never raises, so it is safe in every exit path."""
        if self._t is None:
            return
        try:
            if self._enabled:
                if self._mode is P.Mode.POSITION and self._last_theta is not None:
                    self._send_cmd(P.Command.POSITION_CMD, (self._last_theta * _DEG).tolist())
                elif self._mode is P.Mode.TORQUE:
                    self._send_cmd(P.Command.TORQUE_CMD, [0.0] * N_JOINTS)
                else:
                    self._send_cmd(P.Command.VELOCITY_CMD, [0.0] * N_JOINTS)
            self._set_mode(P.Mode.IDLE, wait=False)
        except Exception:  # the arm's own watchdog brakes it if these frames never arrive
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
        """One cyclic state request and the six replies, in SI units."""
        t = self.transport
        self.stats.stale_frames += t.drain()
        t.send(self._state_request(self._next_seq()))
        rows: list[bytes | bytearray | None] = [None] * N_JOINTS
        self._rows = rows
        remaining = N_JOINTS
        # A reply carrying NaN or inf is dropped and counted, as if it never came. Checking each frame on arrival
        # costs a decode per frame, so the payloads are kept as bytes and the six are checked at once when they are
        # complete (the range test below fails on a non-finite value); `checked` switches to the frame-by-frame
        # check for the rest of the read once the block held a bad reply or a joint answered twice (a late reply
        # of an earlier cycle). Either way a bad reply is dropped, counted once, and its joint is still awaited.
        checked = False
        ids = self._state_ids
        poll = t.poll
        inside: int | np.signedinteger[Any] = 0
        for attempt in (0, 1):
            deadline = time.perf_counter() + self._reply_timeout
            while True:
                while remaining:
                    # replies already waiting are taken without a clock read; only an empty queue waits
                    frame = poll()
                    if frame is None:
                        frame = t.recv(max(0.0, deadline - time.perf_counter()))
                        if frame is None:
                            if time.perf_counter() >= deadline:
                                break
                            continue
                    data: bytes | bytearray = frame.data
                    j = ids.get(frame.arbitration_id) if frame.is_fd else None
                    if j is None or len(data) != _STATE_BYTES:
                        m = self._decode_other(frame)
                        if m is None or m.command is not P.Command.JOINT_STATE:
                            continue
                        j, data = m.src - P.JOINT_BASE, self._state_pack(*m.values)  # exact: float32 values
                    if not checked:
                        if rows[j] is None:
                            rows[j] = data
                            remaining -= 1
                            continue
                        remaining += self._drop_nonfinite()
                        checked = True
                    if not math.isfinite(sum(self._state_unpack(data))):
                        self.stats.protocol_errors += 1  # counted and dropped, never used
                        continue
                    if rows[j] is None:
                        remaining -= 1
                    rows[j] = data
                if remaining:
                    if not checked:
                        remaining += self._drop_nonfinite()
                        checked = True
                    break
                b = np.array(self._block_unpack(b"".join(rows)))  # type: ignore[arg-type]
                inside = _count(np.abs(b - self._wire_centre) <= self._wire_bound)
                if inside == b.size or checked or math.isfinite(b.sum()):
                    break
                remaining += self._drop_nonfinite()
                checked = True
            if not remaining or attempt:
                break
            # One lost frame should not cost a cycle: ask the missing joints once more, each on its own (a targeted
            # request does not advance a simulated world). Costs one reply timeout more, only on this cold path.
            self.stats.retries += 1
            for i in range(N_JOINTS):
                if rows[i] is None:
                    self._send(P.Command.STATE_REQUEST, P.joint_address(i), (self._seq,))
        if remaining:
            missing = [j for j in range(N_JOINTS) if rows[j] is None]
            self.stats.timeouts += 1
            raise ReplyTimeout(f"{self.name}: joint(s) {', '.join(map(str, missing))} did not answer in time")
        # The two rare cases of the test: a joint at (or within 1 nrad of) its margin, or a reading out of range.
        self._near_limit = False
        if inside != b.size:
            if _count(np.abs(b) > self._wire_limit):
                self._refuse_reading(b.reshape(N_JOINTS, 4).T)
            self._near_limit = True  # the velocity and torque rows share the range's bound, so it was an angle
        si = b * self._si_scale  # deg -> rad, deg/s -> rad/s; Nm stay (x 1.0 is exact)
        theta, dtheta, tau_raw, tau = si[0::4], si[1::4], si[2::4], si[3::4]
        self._last_theta = theta
        self.stats.cycles += 1
        return ArmState(theta, dtheta, tau, tau_raw, time.monotonic())

    def _drop_nonfinite(self) -> int:
        """Check the replies kept so far one by one: drop (and count) those carrying NaN or inf. How many."""
        rows, unpack = self._rows, self._state_unpack
        n = 0
        for j in range(N_JOINTS):
            r = rows[j]
            if r is not None and not math.isfinite(sum(unpack(r))):
                self.stats.protocol_errors += 1
                rows[j] = None
                n += 1
        return n

    def _decode_other(self, frame: can.Message, expected: P.Command = P.Command.JOINT_STATE) -> P.Gen2Message | None:
        """The generic path: split classic frames, errors raised by joints, anything not for the host; a message of
        another command than `expected` is counted as stale and still returned."""
        try:
            m = self._reasm.feed(frame)
        except ProtocolError:
            self.stats.protocol_errors += 1
            return None
        if m is None or m.dst not in (P.HOST, P.BROADCAST) or not 0 <= m.src - P.JOINT_BASE < N_JOINTS:
            return None
        if m.command is P.Command.ERROR:
            self.stats.joint_errors.append((m.src - P.JOINT_BASE, int(m.values[0])))
            return None
        if m.command is not expected:
            self.stats.stale_frames += 1
        return m

    def command(self, cmd: Vec6) -> Vec6:
        """Send one command per joint, shape (6,): rad/s in velocity mode, rad in position mode, Nm in torque mode.

        Returns what was really sent, after clamping to the limits."""
        cmd = np.asarray(cmd, dtype=np.float64)
        if cmd.shape != (N_JOINTS,):
            raise SafetyError(f"{self.name}: command must have shape (6,), got {cmd.shape}")
        values = cmd.tolist()
        if not math.isfinite(sum(values)):  # a sum is finite exactly when every term is (or 1e308 overflows)
            self.stop()
            raise SafetyError(f"{self.name}: refused a non-finite command {values}")
        if not self._enabled:
            raise SafetyError(f"{self.name}: command before enable()")
        if self._mode is P.Mode.VELOCITY:
            # The cyclic case, on the six floats: what np.minimum(np.maximum(cmd, -limit), limit) and out * 180/pi
            # give, without five numpy calls on six numbers.
            lims = self._vel_limit_l
            sent = [lim if v > lim else (-lim if v < -lim else v) for v, lim in zip(values, lims, strict=True)]
            out = np.array(sent)
            if self._near_limit and self._last_theta is not None:
                # a joint at its margin may move away from the limit, never further into it
                th = self._last_theta
                into = ((th <= self._lower) & (out < 0)) | ((th >= self._upper) & (out > 0))
                if _count(into):
                    out = np.where(into, 0.0, out)
                    sent = out.tolist()
                    self.stats.limit_blocks += 1
            clamped = sent != values
            wire, command = [v * _DEG for v in sent], P.Command.VELOCITY_CMD
        else:
            if self._mode is P.Mode.POSITION:
                out = np.clip(cmd, self._lower, self._upper)
                if self._last_theta is not None:
                    # never ask for a jump the arm could not make at full speed within a few cycles
                    step = self._vel_limit * self.loop.control_period * 5
                    out = np.clip(out, self._last_theta - step, self._last_theta + step)
                wire, command = (out * _DEG).tolist(), P.Command.POSITION_CMD
            else:
                out = np.minimum(np.maximum(cmd, self._neg_tau_limit), self._tau_limit)
                wire, command = out.tolist(), P.Command.TORQUE_CMD
            clamped = bool(_count(out != cmd))
        if clamped:
            self.stats.clamped += 1
        self._send_cmd(command, wire)
        self.stats.commands += 1
        return out

    # ----------------------------------------------------------------- internals
    def _next_seq(self) -> int:
        self._seq = (self._seq + 1) & 0xFFFFFFFF
        return self._seq

    def _send(self, command: P.Command, dst: int, values: tuple[float | int, ...]) -> None:
        self.transport.send_all(P.encode(command, P.HOST, dst, values, fd=self.transport.fd))

    def _send_cmd(self, command: P.Command, values: list[float]) -> None:
        """The six commands: one group frame on CAN FD (unless transport.group_commands is off), else one frame per
        joint."""
        seq = self._next_seq()
        t = self.transport
        encs = self._encoders.get(command)
        if encs is None:
            if t.fd and self.transport_cfg.group_commands:
                encs = [P.fast_encoder(P.GROUP_OF[command], P.HOST, P.BROADCAST, True)]
            else:
                encs = [P.fast_encoder(command, P.HOST, P.JOINT_BASE + j, t.fd) for j in range(N_JOINTS)]
            self._encoders[command] = encs
        if len(encs) == 1:
            t.send(encs[0](*values, seq))
            return
        send = t.send
        for enc, v in zip(encs, values, strict=True):
            send(enc(v, seq))

    def _set_mode(self, mode: P.Mode, wait: bool = True) -> None:
        if wait:
            # replies to an earlier unconfirmed mode change (stop() does not wait) must not count as this one's
            self.stats.stale_frames += self.transport.drain()
        self._send(P.Command.SET_MODE, P.BROADCAST, (int(mode), self.watchdog_ms))
        if not wait:
            return
        got = self._collect(P.Command.MODE_REPLY, self.loop.reply_timeout * 20)
        bad = [j for j in range(N_JOINTS) if got[j] is None or got[j].values[0] != int(mode)]  # type: ignore[union-attr]
        if bad:
            raise ReplyTimeout(f"{self.name}: joint(s) {', '.join(map(str, bad))} did not confirm mode {mode.name}")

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
            "tx_errors": ts.tx_errors,
            "rx_errors": ts.rx_errors,
            "error_frames": ts.error_frames,
        }

    def _refuse_reading(self, wire: np.ndarray) -> None:
        self.stats.refused_readings += 1
        raise ReadingRefused(
            f"{self.name}: refused a reading outside the physical range "
            f"(theta deg {np.round(wire[0], 1).tolist()}, dtheta deg/s {np.round(wire[1], 1).tolist()}, "
            f"tau Nm {np.round(wire[2], 1).tolist()}, tau_gf Nm {np.round(wire[3], 1).tolist()})"
        )
