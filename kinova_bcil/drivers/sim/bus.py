"""The simulated loopback backend as a python-can interface: `can.Bus(interface="kinova-sim", channel=NAME)`.

Behind the bus sits a `SimArm` (MuJoCo physics, the arm's velocity servo, torque sensors, the arm-side watchdog),
found by channel name in the process-wide registry, or created from the keyword arguments that name SimConfig
fields. The bus answers the Gen2 actuator messages as the six joints would. Timing is lock-step: each cyclic
STATE_REQUEST advances the arm exactly one control period, then the six JOINT_STATE replies are queued, so a run is
deterministic and as fast as the host can go.

Pass `capture=[]` to collect every frame that crosses the bus (both directions) for offline decoding.

Pass `faults=FaultConfig(...)` (or a mapping of its fields) to inject faults (`drivers/sim/faults.py`): the bus then
sends through `_send_faulty`; without it the plain path below runs untouched. A STATE_REQUEST addressed to one joint
(the host's retry of a missing reply) re-sends that joint's current state without advancing the world.
"""

from __future__ import annotations

import collections
import math
import threading
from collections.abc import Callable
from typing import Any

import can

from kinova_bcil.drivers import protocol as P
from kinova_bcil.drivers.sim import faults as F
from kinova_bcil.drivers.sim import registry
from kinova_bcil.drivers.sim.arm import SimArm
from kinova_bcil.drivers.sim.config import SimConfig
from kinova_bcil.errors import ProtocolError

_RAD = 3.141592653589793 / 180.0
_CMD_STRUCT = P.LAYOUTS[P.Command.VELOCITY_CMD].struct  # velocity, position and torque commands share it
_GROUP_STRUCT = P.LAYOUTS[P.Command.GROUP_VELOCITY_CMD].struct  # and so do the three group commands
_MODES = frozenset(int(m) for m in P.Mode)
_BUS_KWARGS = {"bitrate", "data_bitrate", "fd", "receive_own_messages", "can_filters", "capture", "interface", "faults"}
_BCAST_REQUEST = P.make_id(P.Command.STATE_REQUEST, P.HOST, P.BROADCAST)
_REQUEST_BYTES = P.LAYOUTS[P.Command.STATE_REQUEST].struct.size  # classic CAN: the payload, unpadded


def _each_joint(setter: Callable[[int, float], None]) -> Callable[[tuple[float, ...], float], None]:
    """A setter of all six joints from a setter of one: joint j takes values[j] * scale."""

    def set_all(values: tuple[float, ...], scale: float) -> None:
        for j in range(P.N_JOINTS):
            setter(j, values[j] * scale)

    return set_all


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
        self.arm: SimArm = arm
        # one-frame encoders of the six state replies (CAN FD); classic CAN splits them, through encode()
        self._state_enc = (
            [P.fast_encoder(P.Command.JOINT_STATE, P.JOINT_BASE + j, P.HOST, True) for j in range(P.N_JOINTS)]
            if self.fd
            else None
        )
        self._cmd_ids: dict[int, tuple[Any, int, float]] = {}
        for j in range(P.N_JOINTS):
            a = P.JOINT_BASE + j
            self._cmd_ids[P.make_id(P.Command.VELOCITY_CMD, P.HOST, a)] = (arm.set_velocity_command, j, _RAD)
            self._cmd_ids[P.make_id(P.Command.POSITION_CMD, P.HOST, a)] = (arm.set_position_command, j, _RAD)
            self._cmd_ids[P.make_id(P.Command.TORQUE_CMD, P.HOST, a)] = (arm.set_torque_command, j, 1.0)
        # the group commands: a setter of all six joints (velocity: the arm's own, in one call) and the unit scale
        self._group_ids: dict[int, tuple[Callable[[tuple[float, ...], float], None], float]] = {
            P.make_id(P.Command.GROUP_VELOCITY_CMD, P.HOST, P.BROADCAST): (arm.set_velocity_commands, _RAD),
            P.make_id(P.Command.GROUP_POSITION_CMD, P.HOST, P.BROADCAST): (_each_joint(arm.set_position_command), _RAD),
            P.make_id(P.Command.GROUP_TORQUE_CMD, P.HOST, P.BROADCAST): (_each_joint(arm.set_torque_command), 1.0),
        }
        self._rx: collections.deque[can.Message] = collections.deque()
        self._ready = threading.Event()
        self._reasm = P.Reassembler()
        self.protocol_errors = 0
        self._heartbeat = 0
        self._last_state: tuple[list[float], list[float], list[float], list[float]] | None = None
        spec = kwargs.get("faults")
        self.faults: F.FaultInjector | None = F.make(spec, self.channel_name) if spec is not None else None
        if self.faults is not None:
            # an instance attribute shadows the method: the healthy bus keeps its plain send with no fault test
            self.send = self._send_faulty  # type: ignore[method-assign]
        super().__init__(channel=channel, can_filters=can_filters)

    # ------------------------------------------------------------------ python-can face
    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        if self.capture is not None:
            self.capture.append(self._stamped(msg, is_rx=False))
        aid = msg.arbitration_id
        if aid == _BCAST_REQUEST and len(msg.data) == (P.MESSAGE_BYTES if msg.is_fd else _REQUEST_BYTES):
            # the cyclic state request (the payload is only a sequence number): one period, six replies
            self._advance()
            return
        group = self._group_ids.get(aid) if msg.is_fd else None
        if group is not None and len(msg.data) == P.GROUP_BYTES:
            vals = _GROUP_STRUCT.unpack_from(msg.data)
            if not math.isfinite(sum(vals)):  # the joints ignore a frame they cannot use, all six of them
                self.protocol_errors += 1
                return
            gsetter, gscale = group
            gsetter(vals[: P.N_JOINTS], gscale)
            return
        fast = self._cmd_ids.get(aid) if msg.is_fd else None
        if fast is not None and len(msg.data) == P.MESSAGE_BYTES:
            # the cyclic command frames: decoded here without the generic dispatch (same checks)
            setter, joint, scale = fast
            v = _CMD_STRUCT.unpack_from(msg.data)[0]
            if v - v != 0.0:  # NaN or inf: a real actuator ignores a frame it cannot use
                self.protocol_errors += 1
                return
            setter(joint, v * scale)
            return
        try:
            m = P.decode(msg) if msg.is_fd else self._reasm.feed(msg)
        except ProtocolError:
            self.protocol_errors += 1  # a real actuator ignores a frame it cannot parse
            return
        if m is None or m.src != P.HOST:
            return
        self._handle(m)

    def recv(self, timeout: float | None = None) -> can.Message | None:
        # Fast path when a reply is waiting and no filter is set: BusABC.recv would add its logging call and
        # filter test to every frame, a quarter of a lock-step cycle's cost.
        if not self._filters:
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

    def shutdown(self) -> None:
        super().shutdown()

    # ------------------------------------------------------------------ the six joints
    def _handle(self, m: P.Gen2Message) -> None:
        targets = range(P.N_JOINTS) if m.dst == P.BROADCAST else [m.dst - P.JOINT_BASE]
        arm = self.arm
        c = m.command
        if c is P.Command.VELOCITY_CMD:
            for j in targets:
                if 0 <= j < P.N_JOINTS:
                    arm.set_velocity_command(j, float(m.values[0]) * _RAD)
        elif c is P.Command.POSITION_CMD:
            for j in targets:
                if 0 <= j < P.N_JOINTS:
                    arm.set_position_command(j, float(m.values[0]) * _RAD)
        elif c is P.Command.TORQUE_CMD:
            for j in targets:
                if 0 <= j < P.N_JOINTS:
                    arm.set_torque_command(j, float(m.values[0]))
        elif c in P.GROUP_COMMANDS:
            single = P.SINGLE_OF[c]
            for j in range(P.N_JOINTS):
                self._handle(P.Gen2Message(single, m.src, P.JOINT_BASE + j, (m.values[j], m.values[-1])))
        elif c is P.Command.STATE_REQUEST:
            if m.dst != P.BROADCAST:
                # a retry for one joint: its reading of this period again, the world does not advance
                if self._last_state is None:
                    self._last_state = self.arm.wire_readings()
                th, dth, tr, tg = self._last_state
                for j in targets:
                    if 0 <= j < P.N_JOINTS:
                        self._reply(P.Command.JOINT_STATE, j, (th[j], dth[j], tr[j], tg[j]))
                return
            self._advance()
        elif c is P.Command.SET_MODE:
            mode = P.Mode(int(m.values[0])) if int(m.values[0]) in _MODES else P.Mode.IDLE
            if int(m.values[1]) > 0:
                arm.watchdog_timeout = int(m.values[1]) / 1000.0
            arm.set_mode(mode.name.lower())
            for j in targets:
                self._reply(P.Command.MODE_REPLY, j, (int(mode), self._flags()))
        elif c is P.Command.STATUS_REQUEST:
            for j in targets:
                self._reply(P.Command.STATUS, j, (self._flags(), 0, 35.0, 0.0))
        elif c is P.Command.HEARTBEAT:
            self._heartbeat += 1
            for j in targets:
                self._reply(P.Command.HEARTBEAT, j, (self._heartbeat, self._flags(), float(arm.time)))

    def _advance(self) -> None:
        """One control period of the world, then the six joints' state replies."""
        self.arm.step()
        self._last_state = th, dth, tr, tg = self.arm.wire_readings()
        if self._state_enc is None:
            for j in range(P.N_JOINTS):
                self._reply(P.Command.JOINT_STATE, j, (th[j], dth[j], tr[j], tg[j]), notify=False)
        else:
            now = self.arm.time
            rx = self._rx
            cap = self.capture
            for j, enc in enumerate(self._state_enc):
                frame = enc(th[j], dth[j], tr[j], tg[j])
                frame.timestamp = now
                if cap is not None:
                    frame.channel = self.channel_name
                    cap.append(frame)
                rx.append(frame)
        if not self._ready.is_set():  # set() takes a lock and notifies: most periods nobody is waiting
            self._ready.set()

    # ------------------------------------------------------------------ faults
    def _send_faulty(self, msg: can.Message, timeout: float | None = None) -> None:
        """send() with the configured faults: the host frame may be lost, the joints' answers dropped, held back,
        corrupted or silenced, and while bus-off nothing is sent at all."""
        inj = self.faults
        assert inj is not None
        arm = self.arm
        t = arm.time
        aid = msg.arbitration_id
        request = aid == _BCAST_REQUEST
        if inj.bus_off(t):
            inj.counts.bus_off_sends += 1
            if request:
                arm.step()  # the world goes on while the host cannot reach it
            raise can.CanOperationError(f"kinova-sim arm '{self.channel_name}': bus-off")
        cap = self.capture
        if cap is not None:
            cap.append(self._stamped(msg, is_rx=False))
        command, _, dst, _ = P.split_id(aid)
        if request:
            inj.begin_cycle(round(t / arm.period) + 1)  # the cycle index the world is about to reach
        rx = self._rx
        if inj.drop_host_frame(command, dst == P.BROADCAST, t):
            if request:
                arm.step()  # lost on the way: the period still passes, but no joint answers
                self._last_state = self.arm.wire_readings()
                inj.end_first_request()
            return
        n0 = len(rx)
        self.capture = None  # the answers are captured below, as the host will see them
        try:
            KinovaSimBus.send(self, msg, timeout)
        finally:
            self.capture = cap
        new = [rx.pop() for _ in range(len(rx) - n0)]
        new.reverse()
        t = arm.time
        if request and inj.error_passive(t):
            err = can.Message(timestamp=t, is_error_frame=True, channel=self.channel_name)
            rx.append(err)
            inj.counts.error_frames += 1
        for f in new:
            out = inj.reply(f, t)
            if out is not None:
                rx.append(out)
                if cap is not None:
                    cap.append(out)
        if request:
            inj.end_first_request()
            # replies held back from earlier cycles arrive now, behind this cycle's own
            for f in inj.release():
                rx.append(f)
                if cap is not None:
                    cap.append(f)
        if rx:
            self._ready.set()

    def _flags(self) -> int:
        f = 0
        if self.arm.mode != "idle":
            f |= P.StatusFlag.VELOCITY_MODE
        if self.arm.watchdog_trips:
            f |= P.StatusFlag.WATCHDOG_TRIPPED
        return int(f)

    def _reply(self, command: P.Command, joint: int, values: tuple[float | int, ...], notify: bool = True) -> None:
        if not 0 <= joint < P.N_JOINTS:
            return
        now = self.arm.time
        for frame in P.encode(command, P.JOINT_BASE + joint, P.HOST, values, fd=self.fd):
            frame.timestamp = now
            frame.channel = self.channel_name
            if self.capture is not None:
                self.capture.append(frame)
            self._rx.append(frame)
        if notify:
            self._ready.set()

    def _stamped(self, msg: can.Message, is_rx: bool) -> can.Message:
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
