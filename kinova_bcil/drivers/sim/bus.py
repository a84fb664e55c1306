"""The simulated Gen2 as a python-can interface: `can.Bus(interface="kinova-sim", channel=NAME)`.

Behind the bus sits a `SimArm` (MuJoCo physics, the actuators' position loops, torque sensors), found by channel
name in the process-wide registry, or created from the keyword arguments that name SimConfig fields. The bus
answers the real actuators' RS-485 messages (protocol.py) as the six joints would:

- POSITION_CMD_ALL (0x14): the joint takes the target (position mode) or the torque (torque mode); when every joint
  of the arm has its command of the period, the world advances one control period and each joint answers with
  ALL_VALUES_1, _2 and _3 (0x15-0x17) carrying the state at that instant (lock-step: deterministic and as fast as
  the host can go); a joint's second command before that means one of the period was lost: the period passes then,
  unanswered, the joint that missed it on its old target. ALL_VALUES_1's torque is the sensor's reading, gravity in
  it, as a real actuator's is.
- GET_POSITION (0x01): POSITION (0x02) with the present values; the world does not advance.
- SWITCH_MODE (0x203): position (0) or torque (1), answered by SWITCH_MODE_REPLY (0x204: 1 or 257).
- CLEAR_ERROR (0x33): answered by ACK. A configuration write, or any message the simulator does not model: NACK.

When commands stop, the actuators hold their last target (torque mode falls back to holding position after
`torque_revert`). One bus per channel: a second connection to a channel in use is refused.

Pass `capture=[]` to collect every frame that crosses the bus (both directions) for offline decoding. Pass
`faults=FaultConfig(...)` (or a mapping of its fields) to inject faults (`drivers/sim/faults.py`): they filter
the frames `_answer` returns; without it the filter is not on the path.

Two hot pieces of a lock-step period have a compiled form (`native.py`, built on first use where a C compiler is):
the five commands of a period that only set a target, and the six ALL_VALUES_1 replies. The Python code here is
their reference and the fallback; the two give the same frames and the same run to the bit.
"""

from __future__ import annotations

import collections
import struct
import threading
from typing import Any

import can

from kinova_bcil.drivers import protocol as P
from kinova_bcil.drivers.sim import faults as F
from kinova_bcil.drivers.sim import native, registry
from kinova_bcil.drivers.sim.arm import SimArm
from kinova_bcil.drivers.sim.config import SimConfig
from kinova_bcil.errors import ProtocolError

_RAD = 3.141592653589793 / 180.0
_DEG = 180.0 / 3.141592653589793
_CMD_UNPACK = P.LAYOUTS[P.Command.POSITION_CMD_ALL].struct.unpack
_MESSAGE_BYTES = P.MESSAGE_BYTES
_BUS_KWARGS = {"bitrate", "data_bitrate", "fd", "receive_own_messages", "can_filters", "capture", "interface", "faults"}
TEMPERATURE = 35.0  # what the simulated actuators report (degC)
_MODE_NAMES = {P.Mode.POSITION: "position", P.Mode.TORQUE: "torque"}
_NOTHING: list[can.Message] = []  # shared, never appended to: an answer of no frames
_NONE_YET = [False] * P.N_JOINTS


class KinovaSimBus(can.BusABC):
    def __init__(self, channel: Any = "slave", can_filters: Any = None, **kwargs: Any) -> None:
        self.channel_name = str(channel)
        self.channel_info = f"kinova-sim arm '{self.channel_name}'"
        self.fd = bool(kwargs.get("fd", False))
        self.capture: list[can.Message] | None = kwargs.get("capture")
        sim_kwargs = {k: v for k, v in kwargs.items() if k not in _BUS_KWARGS}
        arm = registry.get(self.channel_name)
        if arm is None:
            arm = registry.create(self.channel_name, SimConfig(**sim_kwargs))
        elif sim_kwargs:
            raise ValueError(
                f"simulated arm '{self.channel_name}' already exists; configure it before opening, not with "
                f"{sorted(sim_kwargs)}"
            )
        registry.claim(self.channel_name, self)  # ValueError when another bus holds the channel
        self._claimed = True
        # Fewer than 30 instance attributes (29 now): CPython 3.11 keeps an object's attribute reads fast up to 29
        # and slows each by ~15% past them, dozens a period here (one more cost a lock-step cycle ~2%).
        self.arm: SimArm = arm
        if arm.mode == "idle":
            arm.set_mode("position")  # a powered Gen2 actuator holds its position until told otherwise
        to_host = [(a, P.HOST) for a in P.JOINTS]
        # ALL_VALUES_1 (current, angle deg, speed deg/s, torque Nm) from the arm's arrays: compiled when it can be
        self._reply_frames = native.value_frames(P.Command.ALL_VALUES_1, to_host, (_DEG, _DEG, 1.0))
        self._pos_enc = [P.fast_encoder(P.Command.POSITION, a, P.HOST) for a in P.JOINTS]
        # ALL_VALUES_2 and _3 carry nothing that changes here (the temperature, zeros): one frame each, reused
        temp_word = (round(TEMPERATURE * 100) & 0xFFFF) << 16
        zeros = [0] * P.N_JOINTS
        self._const2 = P.fast_frames(P.Command.ALL_VALUES_2, to_host)(zeros, zeros, zeros, [temp_word] * P.N_JOINTS)
        self._const3 = P.fast_frames(P.Command.ALL_VALUES_3, to_host)(zeros, zeros, zeros, zeros)
        self._targets = arm.position_targets
        self._cmd_ids = {P.make_id(P.Command.POSITION_CMD_ALL, P.HOST, a): a - P.JOINT_BASE for a in P.JOINTS}
        self._have = [False] * P.N_JOINTS  # which joints have their command of this period (reset in place)
        self._missing = P.N_JOINTS
        # the compiled first branch of _answer for the five commands of a period that only set a target, or None
        self._take = native.target_taker(arm.actuators, self._have, self._targets, min(self._cmd_ids), _RAD)
        self._rx: collections.deque[can.Message] = collections.deque()
        self._ready = threading.Event()
        self._reasm = P.Reassembler()
        self.protocol_errors = 0
        self.lost_periods = 0  # periods that passed without every joint's command (a command frame was lost)
        self.error_flags = [0] * P.N_JOINTS  # each joint's raised error type, until CLEAR_ERROR
        self._accept: frozenset[int] | None = None  # ids the host's filters let through (None: no filters)
        self._extra_ok = True  # the host takes ALL_VALUES_2 and _3
        self._reply_ok = True  # ... and ALL_VALUES_1
        self._prefiltered: list[can.Message] | None = None  # the last reply list built already filtered
        spec = kwargs.get("faults")
        self.faults: F.FaultInjector | None = F.make(spec, self.channel_name) if spec is not None else None
        super().__init__(channel=channel, can_filters=can_filters)

    # ------------------------------------------------------------------ python-can face
    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        cap = self.capture
        if cap is not None:
            cap.append(self._stamped(msg, is_rx=False))
        if self.faults is None:
            take = self._take
            if take is not None and take(self, msg):
                return  # a command that only set its joint's target: nothing to answer yet
            out = self._answer(msg)
        else:
            out = self._filtered(msg)
        if out:
            if cap is not None:
                for f in out:  # copies: the constant replies are one frame each, reused
                    cap.append(self._stamped(f, is_rx=True))
            acc = self._accept
            if acc is not None and out is not self._prefiltered:
                # the host's acceptance filters, applied as a CAN controller applies them
                out = [f for f in out if f.arbitration_id in acc or f.is_error_frame]
            self._rx.extend(out)
            if not self._ready.is_set():  # set() takes a lock and notifies: most periods nobody is waiting
                self._ready.set()

    def recv(self, timeout: float | None = None) -> can.Message | None:
        # Fast path when a reply is waiting (the filters were applied when it was queued): BusABC.recv would add
        # its logging call and filter test to every frame.
        if not self._filters or self._accept is not None:
            if self._rx:
                return self._rx.popleft()
            if timeout == 0:
                return None
        return super().recv(timeout)

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        if not self._rx:
            if timeout == 0:
                return None, False
            self._ready.clear()
            if not self._rx and not self._ready.wait(timeout):
                return None, False
        try:
            return self._rx.popleft(), False
        except IndexError:
            return None, False

    def _apply_filters(self, filters: Any) -> None:
        """Acceptance filters as a CAN controller has them: frames that match none are never queued."""
        if not filters:
            self._accept, self._extra_ok, self._reply_ok = None, True, True
            return
        ids = {P.make_id(c, a, d, part) for c in P.Command for a in (P.HOST, *P.JOINTS) for d in (P.HOST, *P.JOINTS)
               for part in (0, 1)}
        probe = can.Message(is_extended_id=True)
        acc = set()
        for i in ids:
            probe.arbitration_id = i
            if self._matches_filters(probe):
                acc.add(i)
        self._accept = frozenset(acc)
        self._extra_ok = self._const2[0].arbitration_id in acc or self._const3[0].arbitration_id in acc
        self._reply_ok = all(P.make_id(P.Command.ALL_VALUES_1, a, P.HOST) in acc for a in P.JOINTS)

    def shutdown(self) -> None:
        if self._claimed:
            self._claimed = False
            registry.unclaim(self.channel_name, self)
        super().shutdown()

    # ------------------------------------------------------------------ the six joints
    def _answer(self, msg: can.Message) -> list[can.Message]:
        """What the six actuators answer to one host frame (possibly nothing yet)."""
        j = self._cmd_ids.get(msg.arbitration_id) if msg.is_fd else None
        data = msg.data
        if j is not None and len(data) == _MESSAGE_BYTES:
            # the cyclic command: decoded here without the generic dispatch (same checks)
            pos, _, torque, _ = _CMD_UNPACK(data)
            if pos - pos != 0.0 or torque - torque != 0.0:  # NaN or inf: a real actuator ignores the frame
                self.protocol_errors += 1
                return []
            have = self._have
            if not have[j] and self._missing > 1 and self.arm.actuators.mode == "position":
                # the five commands of a period that only set a target (the sixth steps the world)
                self._targets[j] = pos * _RAD
                have[j] = True
                self._missing -= 1
                return _NOTHING
            return self._command(j, pos, torque)
        try:
            m = P.decode(msg) if msg.is_fd else self._reasm.feed(msg)
        except ProtocolError:
            self.protocol_errors += 1  # a real actuator ignores a frame it cannot parse
            return []
        if m is None or m.src != P.HOST or not 0 <= m.dst - P.JOINT_BASE < P.N_JOINTS:
            return []
        j = m.dst - P.JOINT_BASE
        c = m.command
        if c is P.Command.POSITION_CMD_ALL:  # classic CAN, joined from its two halves
            return self._command(j, float(m.values[0]), float(m.values[2]))
        if c is P.Command.GET_POSITION:
            th, dth, tr, _ = self.arm.wire_readings()
            return self._out(P.Command.POSITION, self._pos_enc[j], j, (0.0, th[j], dth[j], tr[j]))
        if c is P.Command.SWITCH_MODE and int(m.values[0]) in _MODE_NAMES:
            mode = P.Mode(int(m.values[0]))
            self.arm.set_mode(_MODE_NAMES[mode])
            return self._out(P.Command.SWITCH_MODE_REPLY, None, j, (P.MODE_ACCEPTED[mode], 0, 0, 0))
        if c is P.Command.CLEAR_ERROR:
            self.error_flags[j] = 0
            return self._out(P.Command.ACK, None, j, (0, 0, 0, 0))
        return self._out(P.Command.NACK, None, j, (int(c), 0, 0, 0))

    def _command(self, j: int, pos_deg: float, torque: float) -> list[can.Message]:
        arm = self.arm
        have = self._have
        if have[j]:
            # a second command of one joint before the period was complete: the host has moved on and a command
            # of the last period was lost. That period passes now, the joint that missed it on its old target;
            # its answers are the ones the lost frame cost.
            have[:] = _NONE_YET
            self._missing = P.N_JOINTS
            self.lost_periods += 1
            arm.step()
        if arm.actuators.mode == "torque":  # the attribute, not the arm's property: this runs six times a period
            arm.set_torque_command(j, torque)
        else:
            self._targets[j] = pos_deg * _RAD  # finite: _answer checked it
        have[j] = True
        self._missing -= 1
        if self._missing:
            return []
        have[:] = _NONE_YET
        self._missing = P.N_JOINTS
        arm.step()
        return self._replies()

    def _replies(self) -> list[can.Message]:
        """Every joint's three answers to its 0x14, with the state of this instant."""
        if not self.fd:
            th, dth, tr = self.arm.wire_values()
            out: list[can.Message] = []
            for j in range(P.N_JOINTS):
                out += self._out(P.Command.ALL_VALUES_1, None, j, (0.0, th[j], dth[j], tr[j]))
                out += self._out(P.Command.ALL_VALUES_2, None, j, tuple(struct.unpack("<4I", self._const2[j].data)))
                out += self._out(P.Command.ALL_VALUES_3, None, j, (0, 0, 0, 0))
            return out
        frames = self._reply_frames(self.arm.time, *self.arm.sensor_arrays())
        if not self._extra_ok and self.capture is None:  # ALL_VALUES_2 and _3 filtered out anyway: not even queued
            if self._reply_ok:
                self._prefiltered = frames  # what the filters let through already: send() need not test it again
            return frames
        out = []
        for frame, c2, c3 in zip(frames, self._const2, self._const3, strict=True):
            out += (frame, c2, c3)
        return out

    def _out(self, command: P.Command, enc: Any, j: int, values: tuple[float | int, ...]) -> list[can.Message]:
        now = self.arm.time
        frames = [enc(*values)] if enc is not None and self.fd else P.encode(
            command, P.JOINT_BASE + j, P.HOST, values, fd=self.fd)
        for f in frames:
            f.timestamp = now
        return frames

    # ------------------------------------------------------------------ faults
    def _filtered(self, msg: can.Message) -> list[can.Message]:
        """`_answer` with the configured faults around it: the host frame may be lost, the joints' answers dropped,
        held back, corrupted or silenced, errors raised, and while bus-off nothing is sent at all."""
        inj = self.faults
        assert inj is not None
        arm = self.arm
        t = arm.time
        if inj.bus_off(t):
            inj.counts.bus_off_sends += 1
            raise can.CanOperationError(f"kinova-sim arm '{self.channel_name}': bus-off")
        command = P.split_id(msg.arbitration_id)[0]
        if inj.drop_host_frame(command, t):
            return []
        k0 = arm.step_count
        answers = self._answer(msg)
        if arm.step_count == k0:
            return [g for f in answers if (g := inj.reply(f, t)) is not None]
        t = arm.time
        inj.begin_cycle(arm.step_count)
        out: list[can.Message] = []
        if inj.error_passive(t):
            out.append(can.Message(timestamp=t, is_error_frame=True, channel=self.channel_name))
            inj.counts.error_frames += 1
        for j, kind in inj.errors_due(t):
            self.error_flags[j] = kind
            out += self._out(P.Command.REPORT_ERROR, None, j, (0, kind, 0, 0))
        for f in answers:
            g = inj.reply(f, t)
            if g is not None:
                out.append(g)
        inj.end_first_request()
        out += inj.release()  # replies held back from earlier cycles arrive now, behind this cycle's own
        return out

    def _stamped(self, msg: can.Message, is_rx: bool) -> can.Message:
        if msg.is_error_frame:
            return can.Message(timestamp=self.arm.time, is_error_frame=True, channel=self.channel_name, is_rx=is_rx)
        return can.Message(
            timestamp=self.arm.time,
            arbitration_id=msg.arbitration_id,
            is_extended_id=msg.is_extended_id,
            is_fd=msg.is_fd,
            bitrate_switch=msg.bitrate_switch,
            data=bytes(msg.data),
            channel=self.channel_name,
            is_rx=is_rx,
        )
