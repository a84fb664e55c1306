"""The Gen2 actuators' RS-485 message set, carried as CAN frames.

A Gen2 actuator message is {int16 command, uint8 source, uint8 destination, 16 data bytes} (four float32 or uint32
words). The codes and payloads are the real actuators' (research/kinova-gen2-sdk.md names the public sources: the
command codes from Kinova's comm-layer header as kinova-ros ships it, the payloads from abr_jaco2 and
drake-jaco-driver). On CAN the three header fields go in a 29-bit extended identifier and the data in the payload:

    bit 28      part: 0 for the first (or only) frame, 1 for the second half of a split message
    bits 16-27  command (12 bits)
    bits 8-15   source address
    bits 0-7    destination address

With CAN FD a message is one frame of 16 data bytes; on classic CAN (8 bytes a frame) it is split into two frames,
part 0 and part 1, that `Reassembler` joins again. `rs485_fields` and `rs485_frame` are the one mapping between a
CAN FD frame and an RS485_Message's four fields, for a bus that passes frames to Kinova's SDK.

What the host uses: get position (0x01, answered by 0x02), the position command with all values (0x14: f[0] = f[1]
= target angle; f[2] the torque command in torque mode), answered by 0x15 (current, position, speed, torque with
gravity in it), 0x16 and 0x17; the control-mode switch (0x203, answered by 0x204); the error report (0x30) and clear
fault (0x33). The messages that write an actuator's configuration (limits, gains, filters, the torque sensor's zero
and gain) are known by name so a capture decodes, and `encode` refuses them: nothing in this project sends one.

Wire units are the actuators' own (degrees, degrees per second, Nm, A); the driver converts to SI at its interface.
Addresses: host 0x00, joints 0x10-0x15. Decoding checks the identifier, the length and (for float fields) that every
value is finite, and raises `ProtocolError` naming what was wrong: a frame that fails is never used.
"""

from __future__ import annotations

import math
import struct
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from enum import IntEnum
from typing import NamedTuple

import can

from kinova_bcil.errors import ProtocolError

HOST = 0x00
JOINT_BASE = 0x10
N_JOINTS = 6
JOINTS = tuple(range(JOINT_BASE, JOINT_BASE + N_JOINTS))
MESSAGE_BYTES = 16
CLASSIC_BYTES = 8

_PART_BIT = 1 << 28
_CMD_SHIFT = 16
_CMD_MASK = 0xFFF


class Command(IntEnum):
    GET_POSITION = 0x001  # host -> joint: request the joint's values (the actuator does not move)
    POSITION = 0x002  # joint -> host: current, position, speed, torque
    START_SERVO = 0x003  # host -> joint: start the actuator's position loop
    STOP_SERVO = 0x004  # host -> joint: stop it
    FEEDTHROUGH = 0x009  # host -> joint: bypass the PID (needs the gains written to zero first)
    POSITION_CMD = 0x010  # host -> joint: position command (answered by 0x11)
    POSITION_CURRENT = 0x011  # joint -> host: position and current
    POSITION_CMD_ALL = 0x014  # host -> joint: position command answered by 0x15, 0x16 and 0x17; torque in f[2]
    ALL_VALUES_1 = 0x015  # joint -> host: current, position, speed, torque (gravity in it)
    ALL_VALUES_2 = 0x016  # joint -> host: temperature x 100 in the high half of u[3] (and accelerations)
    ALL_VALUES_3 = 0x017  # joint -> host: further values, not used here
    JOINT_LIMITS = 0x021  # host -> joint, configuration write: the joint's maximum and minimum position
    KP_GAIN = 0x024  # configuration write: the position loop's Kp
    KI_KD_GAIN = 0x025  # configuration write: Ki and Kd
    PROGRAM_JOINT_ZERO = 0x026  # configuration write: the actual position becomes zero
    REPORT_ERROR = 0x030  # joint -> host: an error the actuator raised, its type in u[1]
    CLEAR_ERROR = 0x033  # host -> joint: clear the fault flag
    NACK = 0x03E  # joint -> host: a message refused
    ACK = 0x03F  # joint -> host: a message accepted
    PID_FILTERS = 0x040  # configuration write: the PID's filters
    TORQUE_SENSOR_ZERO = 0x041  # configuration write: the torque sensor's zero
    TORQUE_SENSOR_GAIN = 0x042  # configuration write: the torque sensor's gain
    CONFIG_43 = 0x043  # configuration writes (encoder, advanced PID): 0x43-0x45
    CONFIG_44 = 0x044
    CONFIG_45 = 0x045
    POSITION_TORQUE_CMD = 0x200  # host -> joint: position and torque command with fewer replies
    TORQUE_VALIDATION_REQUEST = 0x201  # host -> joint: torque validation
    TORQUE_VALIDATION = 0x202  # joint -> host: its answer
    SWITCH_MODE = 0x203  # host -> joint: u[0] 0 position, 1 torque
    SWITCH_MODE_REPLY = 0x204  # joint -> host: u[0] 1 position accepted, 257 torque accepted


# Messages that change what an actuator is (limits, gains, filters, the sensor's zero and gain, its zero position,
# its PID bypassed): decoded so a capture reads, never encoded.
CONFIG_WRITES = frozenset(
    (
        Command.FEEDTHROUGH, Command.JOINT_LIMITS, Command.KP_GAIN, Command.KI_KD_GAIN, Command.PROGRAM_JOINT_ZERO,
        Command.PID_FILTERS, Command.TORQUE_SENSOR_ZERO, Command.TORQUE_SENSOR_GAIN, Command.CONFIG_43,
        Command.CONFIG_44, Command.CONFIG_45,
    )
)


class Mode(IntEnum):
    """u[0] of SWITCH_MODE."""

    POSITION = 0
    TORQUE = 1


# u[0] of SWITCH_MODE_REPLY when the switch was accepted
MODE_ACCEPTED = {Mode.POSITION: 1, Mode.TORQUE: 257}


class ErrorType(IntEnum):
    """u[1] of REPORT_ERROR."""

    NONE = 0
    TEMPERATURE = 1
    TEMPERATURE_2 = 2
    VELOCITY = 3
    POSITION_LIMIT = 4
    ABSOLUTE_POSITION = 5
    RELATIVE_POSITION = 6
    COMMAND = 7
    CURRENT = 8
    TORQUE = 9


@dataclass(frozen=True, slots=True)
class Field:
    name: str
    unit: str
    fmt: str  # struct code: f (float32) or I (uint32)


@dataclass(frozen=True, slots=True)
class Layout:
    command: Command
    fields: tuple[Field, ...]
    comment: str

    @property
    def struct(self) -> struct.Struct:
        return _STRUCTS[self.command]


def _f(name: str, unit: str) -> Field:
    return Field(name, unit, "f")


def _u(name: str, unit: str = "") -> Field:
    return Field(name, unit, "I")


def _words(prefix: str = "u") -> tuple[Field, ...]:
    return tuple(_u(f"{prefix}{i}") for i in range(4))


def _values() -> tuple[Field, ...]:
    return (_f("current", "A"), _f("position", "deg"), _f("speed", "deg/s"), _f("torque", "Nm"))


def _lay(command: Command, fields: tuple[Field, ...], comment: str) -> tuple[Command, Layout]:
    return command, Layout(command, fields, comment)


# Every message is 16 bytes; words whose meaning the sources do not give are carried as raw uint32.
LAYOUTS: dict[Command, Layout] = dict(
    (
        _lay(Command.GET_POSITION, _words(), "request the joint's values"),
        _lay(Command.POSITION, _values(), "the joint's values: torque with gravity in it"),
        _lay(Command.START_SERVO, _words(), "start the position loop"),
        _lay(Command.STOP_SERVO, _words(), "stop the position loop"),
        _lay(Command.FEEDTHROUGH, (_f("low", "1"), _f("high", "1"), _u("u2"), _u("u3")), "bypass the PID"),
        _lay(Command.POSITION_CMD, (_f("position", "deg"), _f("position_copy", "deg"), _u("u2"), _u("u3")),
             "position command; both angles equal"),
        _lay(Command.POSITION_CURRENT, (_f("current", "A"), _f("position", "deg"), _u("u2"), _u("u3")),
             "reply to a position command"),
        _lay(Command.POSITION_CMD_ALL,
             (_f("position", "deg"), _f("position_copy", "deg"), _f("torque", "Nm"), _u("torque_config")),
             "position command answered with all values; both angles equal; torque used in torque mode"),
        _lay(Command.ALL_VALUES_1, _values(), "first reply to 0x14: torque with gravity in it"),
        _lay(Command.ALL_VALUES_2, _words(), "second reply to 0x14: temperature x 100 in u3 >> 16"),
        _lay(Command.ALL_VALUES_3, _words(), "third reply to 0x14"),
        _lay(Command.JOINT_LIMITS, (_f("maximum", "deg"), _f("minimum", "deg"), _u("u2"), _u("u3")),
             "configuration write: joint limits"),
        _lay(Command.KP_GAIN, (_f("kp", "1"), _f("kp_copy", "1"), _u("u2"), _u("u3")), "configuration write: Kp"),
        _lay(Command.KI_KD_GAIN, (_f("ki", "1"), _f("kd", "1"), _u("u2"), _u("u3")), "configuration write: Ki, Kd"),
        _lay(Command.PROGRAM_JOINT_ZERO, _words(), "configuration write: the actual position is zero"),
        _lay(Command.REPORT_ERROR, (_u("u0"), _u("error_type"), _u("u2"), _u("u3")), "error raised by a joint"),
        _lay(Command.CLEAR_ERROR, _words(), "clear the fault flag"),
        _lay(Command.NACK, _words(), "message refused"),
        _lay(Command.ACK, _words(), "message accepted"),
        _lay(Command.PID_FILTERS, _words(), "configuration write: PID filters"),
        _lay(Command.TORQUE_SENSOR_ZERO, _words(), "configuration write: torque sensor zero"),
        _lay(Command.TORQUE_SENSOR_GAIN, _words(), "configuration write: torque sensor gain"),
        _lay(Command.CONFIG_43, _words(), "configuration write"),
        _lay(Command.CONFIG_44, _words(), "configuration write"),
        _lay(Command.CONFIG_45, _words(), "configuration write"),
        _lay(Command.POSITION_TORQUE_CMD, (_f("position", "deg"), _u("u1"), _f("torque", "Nm"), _u("torque_config")),
             "position and torque command"),
        _lay(Command.TORQUE_VALIDATION_REQUEST, _words(), "torque validation"),
        _lay(Command.TORQUE_VALIDATION, _words(), "torque validation answer"),
        _lay(Command.SWITCH_MODE, (_u("mode"), _u("u1"), _u("u2"), _u("u3")), "0 position, 1 torque"),
        _lay(Command.SWITCH_MODE_REPLY, (_u("accepted"), _u("u1"), _u("u2"), _u("u3")),
             "1 position accepted, 257 torque accepted"),
    )
)

_STRUCTS: dict[Command, struct.Struct] = {
    c: struct.Struct("<" + "".join(f.fmt for f in lay.fields)) for c, lay in LAYOUTS.items()
}
_FLOAT_IDX: dict[Command, tuple[int, ...]] = {
    c: tuple(i for i, f in enumerate(lay.fields) if f.fmt == "f") for c, lay in LAYOUTS.items()
}
_VALID_ADDRESSES = frozenset((HOST, *JOINTS))
_COMMAND_BY_VALUE = {int(c): c for c in Command}


class Gen2Message(NamedTuple):
    # a NamedTuple, not a frozen dataclass: it is built for every frame, and is several times cheaper to create
    command: Command
    src: int
    dst: int
    values: tuple[float | int, ...]

    def get(self, name: str) -> float | int:
        for f, v in zip(LAYOUTS[self.command].fields, self.values, strict=True):
            if f.name == name:
                return v
        raise KeyError(name)


def make_id(command: int, src: int, dst: int, part: int = 0) -> int:
    """The 29-bit identifier of a message (or of its second half, part=1)."""
    return (_PART_BIT if part else 0) | ((command & _CMD_MASK) << _CMD_SHIFT) | ((src & 0xFF) << 8) | (dst & 0xFF)


def split_id(arbitration_id: int) -> tuple[int, int, int, int]:
    """(command, src, dst, part) from a 29-bit identifier."""
    return (
        (arbitration_id >> _CMD_SHIFT) & _CMD_MASK,
        (arbitration_id >> 8) & 0xFF,
        arbitration_id & 0xFF,
        1 if arbitration_id & _PART_BIT else 0,
    )


def rs485_fields(msg: can.Message) -> tuple[int, int, int, bytes]:
    """The RS485_Message of one CAN FD frame: (command, source, destination, the 16 data bytes).

    :param msg: a frame of this layout (extended identifier, part 0, 16 data bytes)
    :returns: the four fields of the RS-485 message, unchecked beyond the frame's shape
    :raises ProtocolError: a frame that is not one whole Gen2 message
    """
    aid = msg.arbitration_id
    if not msg.is_extended_id or aid >> 28 or len(msg.data) != MESSAGE_BYTES:
        raise ProtocolError(f"frame 0x{aid:X}: not one whole Gen2 message (extended id, part 0, 16 bytes)")
    return (aid >> _CMD_SHIFT) & _CMD_MASK, (aid >> 8) & 0xFF, aid & 0xFF, bytes(msg.data)


def rs485_frame(command: int, src: int, dst: int, data: bytes, timestamp: float = 0.0) -> can.Message:
    """The CAN FD frame of one RS485_Message (the inverse of `rs485_fields`).

    :param command: the message's command code (12 bits)
    :param src: source address; :param dst: destination address
    :param data: its 16 data bytes
    :param timestamp: the frame's timestamp (s)
    :raises ProtocolError: data not 16 bytes, or a field out of range
    """
    if len(data) != MESSAGE_BYTES or not 0 <= command <= _CMD_MASK or not 0 <= src <= 0xFF or not 0 <= dst <= 0xFF:
        raise ProtocolError(f"RS-485 message 0x{command:X} {src:#x}->{dst:#x}: not a 12-bit code, 8-bit addresses "
                            f"and 16 data bytes")
    return can.Message(timestamp=timestamp, arbitration_id=make_id(command, src, dst), is_extended_id=True,
                       is_fd=True, bitrate_switch=True, data=data)


def joint_address(index: int) -> int:
    if not 0 <= index < N_JOINTS:
        raise ValueError(f"joint index {index} outside 0..{N_JOINTS - 1}")
    return JOINT_BASE + index


def pack(command: Command, values: tuple[float | int, ...]) -> bytes:
    """The 16 data bytes of a message; ProtocolError on a value that does not fit or a non-finite float."""
    try:
        payload = _STRUCTS[command].pack(*values)
    except struct.error as e:
        raise ProtocolError(f"{command.name}: cannot encode {values!r}: {e}") from None
    if not math.isfinite(sum(values)):
        bad = next(i for i in _FLOAT_IDX[command] if not math.isfinite(values[i]))
        raise ProtocolError(f"{command.name}: field {LAYOUTS[command].fields[bad].name} is not finite")
    return payload


def encode(command: Command, src: int, dst: int, values: tuple[float | int, ...], fd: bool = True) -> list[can.Message]:
    """Frames carrying one message: one on CAN FD, two on classic CAN. A configuration write is refused."""
    if command in CONFIG_WRITES:
        raise ProtocolError(f"{command.name} (0x{int(command):02X}) writes an actuator's configuration: never sent")
    payload = pack(command, values)
    if fd:
        return [rs485_frame(command, src, dst, payload)]
    return [
        can.Message(arbitration_id=make_id(command, src, dst, 0), is_extended_id=True, data=payload[:CLASSIC_BYTES]),
        can.Message(arbitration_id=make_id(command, src, dst, 1), is_extended_id=True, data=payload[CLASSIC_BYTES:]),
    ]


def fast_encoder(command: Command, src: int, dst: int) -> Callable[..., can.Message]:
    """A function values -> one CAN FD frame for a fixed (command, src, dst), for frames sent now and then.

    Values must be finite (the caller has checked them); `fast_frames` builds a cycle's frames in one call."""
    frames = fast_frames(command, ((src, dst),))

    def enc(*values: float | int) -> can.Message:
        return frames(*([v] for v in values))[0]

    return enc


Column = Sequence[float] | Sequence[int]


def fast_frames(command: Command, addresses: Sequence[tuple[int, int]]) -> Callable[..., list[can.Message]]:
    """A function (u0, u1, u2, u3, timestamp) -> one CAN FD frame per (src, dst) of `addresses`, frame i carrying
    the words u0[i]..u3[i] (each column a sequence as long as `addresses`): the hot path of the cyclic messages, a
    period's frames of one arm in one call.

    It skips the generic path's look-ups; values must be finite (the caller has checked them)."""
    if command in CONFIG_WRITES:
        raise ProtocolError(f"{command.name} writes an actuator's configuration: never sent")
    arbs = [make_id(command, src, dst) for src, dst in addresses]
    pack_ = _STRUCTS[command].pack
    msg = can.Message
    if not SLOTS_KNOWN:
        def frames_kw(u0: Column, u1: Column, u2: Column, u3: Column, timestamp: float = 0.0) -> list[can.Message]:
            return [msg(timestamp=timestamp, arbitration_id=arb, is_extended_id=True, is_fd=True, bitrate_switch=True,
                        data=pack_(a, b, c, d)) for arb, a, b, c, d in zip(arbs, u0, u1, u2, u3, strict=True)]

        return frames_kw
    new = msg.__new__

    def frames(u0: Column, u1: Column, u2: Column, u3: Column, timestamp: float = 0.0) -> list[can.Message]:
        # every slot of can.Message set directly: the keyword constructor costs three times as much, and this
        # runs for each of the frames an arm exchanges per period
        out = []
        for arb, a, b, c, d in zip(arbs, u0, u1, u2, u3, strict=True):
            m = new(msg)
            m.timestamp = timestamp
            m.arbitration_id = arb
            m.is_extended_id = True
            m.is_remote_frame = False
            m.is_error_frame = False
            m.channel = None
            m.dlc = MESSAGE_BYTES
            m.data = bytearray(pack_(a, b, c, d))
            m.is_fd = True
            m.is_rx = True
            m.bitrate_switch = True
            m.error_state_indicator = False
            out.append(m)
        return out

    return frames


# fast_frames fills can.Message's slots itself only while they are the ones it knows; a python-can that adds one
# gets the keyword constructor instead, so no frame ever lacks an attribute.
SLOTS_KNOWN = set(getattr(can.Message, "__slots__", ())) - {"__weakref__"} == {
    "timestamp", "arbitration_id", "is_extended_id", "is_remote_frame", "is_error_frame", "channel", "dlc", "data",
    "is_fd", "is_rx", "bitrate_switch", "error_state_indicator",
}


def _diagnose(arbitration_id: int, is_extended: bool) -> ProtocolError:
    if not is_extended:
        return ProtocolError(f"frame 0x{arbitration_id:X}: standard identifier, Gen2 frames use 29-bit identifiers")
    if arbitration_id >> 29:
        return ProtocolError(f"frame 0x{arbitration_id:X}: identifier wider than 29 bits")
    cmd, src, dst, _ = split_id(arbitration_id)
    if cmd not in _COMMAND_BY_VALUE:
        return ProtocolError(f"frame 0x{arbitration_id:08X}: unknown command 0x{cmd:03X}")
    return ProtocolError(f"frame 0x{arbitration_id:08X}: unknown address (src 0x{src:02X}, dst 0x{dst:02X})")


def _check_header(arbitration_id: int, is_extended: bool) -> tuple[Command, int, int, int]:
    # one dict look-up validates command, addresses and part together; the slow path only words the error
    info = _ID_TABLE.get(arbitration_id) if is_extended else None
    if info is None:
        raise _diagnose(arbitration_id, is_extended)
    return info


def decode_payload(command: Command, src: int, dst: int, payload: bytes) -> Gen2Message:
    s = _STRUCTS[command]
    if len(payload) != s.size:
        raise ProtocolError(f"{command.name} from 0x{src:02X}: {len(payload)} data bytes, needs {s.size}")
    values = s.unpack(payload)
    # a sum of float32 values cannot overflow a double, so it is finite exactly when every value is
    if not math.isfinite(sum(values)):
        bad = next(i for i in _FLOAT_IDX[command] if not math.isfinite(values[i]))
        raise ProtocolError(f"{command.name} from 0x{src:02X}: field {LAYOUTS[command].fields[bad].name} is not finite")
    return Gen2Message(command, src, dst, values)


def decode(msg: can.Message) -> Gen2Message:
    """Decode one self-contained (CAN FD) frame."""
    if msg.is_error_frame or msg.is_remote_frame:
        raise ProtocolError("error or remote frame")
    command, src, dst, part = _check_header(msg.arbitration_id, msg.is_extended_id)
    if part:
        raise ProtocolError(f"{command.name} from 0x{src:02X}: second half of a split message without its first")
    if not msg.is_fd:
        raise ProtocolError(f"{command.name} from 0x{src:02X}: a classic frame holds half a message")
    return decode_payload(command, src, dst, bytes(msg.data))


class Reassembler:
    """Joins the two halves of split classic-CAN messages; passes FD frames straight through."""

    def __init__(self) -> None:
        self._first: dict[tuple[int, int, int], bytes] = {}
        self.orphans = 0  # halves dropped because their twin never came

    def feed(self, msg: can.Message) -> Gen2Message | None:
        """A complete message, or None while waiting for the second half. Raises ProtocolError."""
        if msg.is_fd or msg.is_error_frame or msg.is_remote_frame:
            return decode(msg)
        command, src, dst, part = _check_header(msg.arbitration_id, msg.is_extended_id)
        key = (command, src, dst)
        data = bytes(msg.data)
        if len(data) != CLASSIC_BYTES:
            raise ProtocolError(f"{command.name} from 0x{src:02X}: half of {len(data)} bytes, expected 8")
        if part == 0:
            if key in self._first:
                self.orphans += 1
            self._first[key] = data
            return None
        first = self._first.pop(key, None)
        if first is None:
            self.orphans += 1
            raise ProtocolError(f"{command.name} from 0x{src:02X}: second half without its first")
        return decode_payload(command, src, dst, first + data)


_ID_TABLE: dict[int, tuple[Command, int, int, int]] = {
    make_id(c, a, b, p): (c, a, b, p)
    for c in Command
    for a in _VALID_ADDRESSES
    for b in _VALID_ADDRESSES
    for p in (0, 1)
}
