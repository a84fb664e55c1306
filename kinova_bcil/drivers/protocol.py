"""The Gen2 actuator message set, carried as CAN frames.

A Gen2 actuator message is {int16 command, uint8 source, uint8 destination, 16 data bytes}. On CAN the three
header fields go in a 29-bit extended identifier and the data in the payload:

    bit 28      part: 0 for the first (or only) frame, 1 for the second half of a split message
    bits 16-27  command (12 bits)
    bits 8-15   source address
    bits 0-7    destination address

With CAN FD a message is one frame of 16 data bytes. On classic CAN (8 bytes a frame) a message whose layout needs
more than 8 bytes is split into two frames, part 0 and part 1, that `Reassembler` joins again.

Group commands (CAN FD only) carry all six joints' commands in one broadcast frame of 32 data bytes: six float32
values, joint 0 first, and the sequence number. Each joint takes its own value, exactly as if it had received its
own command message. They exist because the cyclic command is the bulk of the host's traffic: one frame instead
of six per period means five fewer arbitrations on the bus and five fewer frames for the host to build and send
(a Gen2 actuator message is 16 bytes, which is why the classic and per-joint forms stay: classic CAN would need
four frames for a group, no better than six single ones, and a single joint can still be commanded alone).

Wire units are the Gen2's own (degrees, degrees per second, Nm); the driver converts to SI at its interface.
Addresses: host 0x00, joints 0x10-0x15, broadcast 0xFF. The command numbers are this project's mapping of the Gen2
actuator commands; `data/kinova_gen2.dbc` publishes the same layout for standard CAN tools.

Decoding checks the identifier, the length and (for float fields) that every value is finite, and raises
`ProtocolError` naming what was wrong: a frame that fails is never used.
"""

from __future__ import annotations

import math
import struct
from collections.abc import Callable
from dataclasses import dataclass
from enum import IntEnum
from typing import NamedTuple

import can

from kinova_bcil.errors import ProtocolError

HOST = 0x00
JOINT_BASE = 0x10
N_JOINTS = 6
JOINTS = tuple(range(JOINT_BASE, JOINT_BASE + N_JOINTS))
BROADCAST = 0xFF
MESSAGE_BYTES = 16
CLASSIC_BYTES = 8

_PART_BIT = 1 << 28
_CMD_SHIFT = 16
_CMD_MASK = 0xFFF


class Command(IntEnum):
    HEARTBEAT = 0x001  # either way: liveness; a joint answers a host heartbeat with its own
    SET_MODE = 0x010  # host -> joint: enter velocity mode or leave it (idle: brake and hold)
    MODE_REPLY = 0x011  # joint -> host: mode now in force
    VELOCITY_CMD = 0x020  # host -> joint: joint velocity command
    POSITION_CMD = 0x021  # host -> joint: joint position command (position-controlled arms)
    TORQUE_CMD = 0x022  # host -> joint: joint torque command (torque-controlled arms, the original method)
    GROUP_VELOCITY_CMD = 0x023  # host -> all joints (broadcast, CAN FD): the six velocity commands in one frame
    GROUP_POSITION_CMD = 0x024  # host -> all joints (broadcast, CAN FD): the six position commands
    GROUP_TORQUE_CMD = 0x025  # host -> all joints (broadcast, CAN FD): the six torque commands
    STATE_REQUEST = 0x030  # host -> joints (broadcast): cyclic state request; the simulator steps one period
    JOINT_STATE = 0x031  # joint -> host: position, velocity, torque, gravity-free torque
    STATUS_REQUEST = 0x040  # host -> joint
    STATUS = 0x041  # joint -> host: status flags, error code, temperature, current
    ERROR = 0x042  # joint -> host, unsolicited: an error the joint raised


class Mode(IntEnum):
    IDLE = 0
    VELOCITY = 1
    POSITION = 2
    TORQUE = 3


class StatusFlag(IntEnum):
    VELOCITY_MODE = 1 << 0
    WATCHDOG_TRIPPED = 1 << 1
    TORQUE_SATURATED = 1 << 2
    AT_LIMIT = 1 << 3
    ERROR = 1 << 4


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


LAYOUTS: dict[Command, Layout] = {
    Command.HEARTBEAT: Layout(
        Command.HEARTBEAT, (_u("counter"), _u("status_flags"), _f("uptime", "s")), "liveness"
    ),
    Command.SET_MODE: Layout(
        Command.SET_MODE, (_u("mode"), _u("watchdog_ms", "ms")), "idle (0), velocity (1), position (2), torque (3)"
    ),
    Command.MODE_REPLY: Layout(Command.MODE_REPLY, (_u("mode"), _u("status_flags")), "mode now in force"),
    Command.VELOCITY_CMD: Layout(
        Command.VELOCITY_CMD, (_f("velocity", "deg/s"), _u("seq")), "joint velocity command"
    ),
    Command.POSITION_CMD: Layout(
        Command.POSITION_CMD, (_f("position", "deg"), _u("seq")), "joint position command"
    ),
    Command.TORQUE_CMD: Layout(Command.TORQUE_CMD, (_f("torque", "Nm"), _u("seq")), "joint torque command"),
    Command.GROUP_VELOCITY_CMD: Layout(
        Command.GROUP_VELOCITY_CMD,
        (*(_f(f"velocity_{j}", "deg/s") for j in range(N_JOINTS)), _u("seq")),
        "the six joints' velocity commands, joint 0 first",
    ),
    Command.GROUP_POSITION_CMD: Layout(
        Command.GROUP_POSITION_CMD,
        (*(_f(f"position_{j}", "deg") for j in range(N_JOINTS)), _u("seq")),
        "the six joints' position commands, joint 0 first",
    ),
    Command.GROUP_TORQUE_CMD: Layout(
        Command.GROUP_TORQUE_CMD,
        (*(_f(f"torque_{j}", "Nm") for j in range(N_JOINTS)), _u("seq")),
        "the six joints' torque commands, joint 0 first",
    ),
    Command.STATE_REQUEST: Layout(Command.STATE_REQUEST, (_u("seq"),), "cyclic state request"),
    Command.JOINT_STATE: Layout(
        Command.JOINT_STATE,
        (_f("position", "deg"), _f("velocity", "deg/s"), _f("torque", "Nm"), _f("torque_gf", "Nm")),
        "joint state reply: torque includes gravity, torque_gf is gravity-free",
    ),
    Command.STATUS_REQUEST: Layout(Command.STATUS_REQUEST, (_u("seq"),), "status request"),
    Command.STATUS: Layout(
        Command.STATUS,
        (_u("status_flags"), _u("error_code"), _f("temperature", "degC"), _f("current", "A")),
        "status reply",
    ),
    Command.ERROR: Layout(Command.ERROR, (_u("error_code"), _u("detail")), "error raised by a joint"),
}

_STRUCTS: dict[Command, struct.Struct] = {
    c: struct.Struct("<" + "".join(f.fmt for f in lay.fields)) for c, lay in LAYOUTS.items()
}
_FLOAT_IDX: dict[Command, tuple[int, ...]] = {
    c: tuple(i for i, f in enumerate(lay.fields) if f.fmt == "f") for c, lay in LAYOUTS.items()
}
# The group command of each single-joint command, and the reverse.
GROUP_OF: dict[Command, Command] = {
    Command.VELOCITY_CMD: Command.GROUP_VELOCITY_CMD,
    Command.POSITION_CMD: Command.GROUP_POSITION_CMD,
    Command.TORQUE_CMD: Command.GROUP_TORQUE_CMD,
}
SINGLE_OF: dict[Command, Command] = {g: c for c, g in GROUP_OF.items()}
GROUP_COMMANDS = frozenset(GROUP_OF.values())
GROUP_BYTES = 32  # the CAN FD length that holds a group command's 28 bytes
# Data bytes of each message's CAN FD frame: the Gen2 message's 16 (shorter layouts zero-padded), 32 for a group.
FD_BYTES: dict[Command, int] = {c: GROUP_BYTES if c in GROUP_COMMANDS else MESSAGE_BYTES for c in Command}
_FD_PAD: dict[Command, bytes] = {c: bytes(FD_BYTES[c] - s.size) for c, s in _STRUCTS.items()}
_VALID_ADDRESSES = frozenset((HOST, BROADCAST, *JOINTS))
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


def joint_address(index: int) -> int:
    if not 0 <= index < N_JOINTS:
        raise ValueError(f"joint index {index} outside 0..{N_JOINTS - 1}")
    return JOINT_BASE + index


def encode(command: Command, src: int, dst: int, values: tuple[float | int, ...], fd: bool = True) -> list[can.Message]:
    """Frames carrying one message: one on CAN FD, one or two on classic CAN."""
    s = _STRUCTS[command]
    try:
        payload = s.pack(*values)
    except struct.error as e:
        raise ProtocolError(f"{command.name}: cannot encode {values!r}: {e}") from None
    if not math.isfinite(sum(values)):
        bad = next(i for i in _FLOAT_IDX[command] if not math.isfinite(values[i]))
        raise ProtocolError(f"{command.name}: field {LAYOUTS[command].fields[bad].name} is not finite")
    if fd:
        return [
            can.Message(
                arbitration_id=make_id(command, src, dst),
                is_extended_id=True,
                is_fd=True,
                bitrate_switch=True,
                data=payload + _FD_PAD[command],
            )
        ]
    if command in GROUP_COMMANDS:
        raise ProtocolError(f"{command.name}: a group command needs CAN FD; send one command per joint on classic CAN")
    if len(payload) <= CLASSIC_BYTES:
        return [can.Message(arbitration_id=make_id(command, src, dst), is_extended_id=True, data=payload)]
    return [
        can.Message(arbitration_id=make_id(command, src, dst, 0), is_extended_id=True, data=payload[:CLASSIC_BYTES]),
        can.Message(arbitration_id=make_id(command, src, dst, 1), is_extended_id=True, data=payload[CLASSIC_BYTES:]),
    ]


def fast_encoder(command: Command, src: int, dst: int, fd: bool = True) -> Callable[..., can.Message]:
    """A function values -> one frame for a fixed (command, src, dst): the hot path of the cyclic messages.

    It skips the generic path's look-ups; values must be finite (the caller has checked them) and the layout must
    fit one frame (always on FD; on classic CAN only layouts of at most 8 bytes)."""
    s = _STRUCTS[command]
    if not fd and s.size > CLASSIC_BYTES:
        raise ValueError(f"{command.name} needs two classic frames; use encode()")
    arb = make_id(command, src, dst)
    pad = _FD_PAD[command] if fd else b""
    pack = s.pack
    msg = can.Message
    if not _SLOTS_KNOWN:
        def enc_kw(*values: float | int) -> can.Message:
            return msg(arbitration_id=arb, is_extended_id=True, is_fd=fd, bitrate_switch=fd, data=pack(*values) + pad)

        return enc_kw
    new = msg.__new__
    dlc = s.size + len(pad)

    def enc(*values: float | int) -> can.Message:
        # every slot of can.Message set directly: the keyword constructor costs three times as much, and this
        # runs for each of the 13 frames an arm exchanges per period
        m = new(msg)
        m.timestamp = 0.0
        m.arbitration_id = arb
        m.is_extended_id = True
        m.is_remote_frame = False
        m.is_error_frame = False
        m.channel = None
        m.dlc = dlc
        m.data = bytearray(pack(*values) + pad)
        m.is_fd = fd
        m.is_rx = True
        m.bitrate_switch = fd
        m.error_state_indicator = False
        return m

    return enc


# fast_encoder fills can.Message's slots itself only while they are the ones it knows; a python-can that adds one
# gets the keyword constructor instead, so no frame ever lacks an attribute.
_SLOTS_KNOWN = set(getattr(can.Message, "__slots__", ())) - {"__weakref__"} == {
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
    if len(payload) < s.size:
        raise ProtocolError(f"{command.name} from 0x{src:02X}: {len(payload)} data bytes, needs {s.size}")
    values = s.unpack_from(payload)
    # a sum of float32 values cannot overflow a double, so it is finite exactly when every value is
    if not math.isfinite(sum(values)):
        bad = next(i for i in _FLOAT_IDX[command] if not math.isfinite(values[i]))
        raise ProtocolError(f"{command.name} from 0x{src:02X}: field {LAYOUTS[command].fields[bad].name} is not finite")
    return Gen2Message(command, src, dst, values)


def decode(msg: can.Message) -> Gen2Message:
    """Decode one self-contained frame (CAN FD, or a classic message that fits 8 bytes)."""
    if msg.is_error_frame or msg.is_remote_frame:
        raise ProtocolError("error or remote frame")
    command, src, dst, part = _check_header(msg.arbitration_id, msg.is_extended_id)
    if part:
        raise ProtocolError(f"{command.name} from 0x{src:02X}: second half of a split message without its first")
    data = bytes(msg.data)
    s = _STRUCTS[command]
    if msg.is_fd and len(data) != FD_BYTES[command]:
        raise ProtocolError(
            f"{command.name} from 0x{src:02X}: FD frame of {len(data)} bytes, expected {FD_BYTES[command]}"
        )
    if not msg.is_fd and command in GROUP_COMMANDS:
        raise ProtocolError(f"{command.name} from 0x{src:02X}: a group command comes only on CAN FD")
    if not msg.is_fd and s.size > CLASSIC_BYTES:
        raise ProtocolError(f"{command.name} from 0x{src:02X}: needs two classic frames, got one")
    return decode_payload(command, src, dst, data)


class Reassembler:
    """Joins the two halves of split classic-CAN messages; passes FD and short messages straight through."""

    def __init__(self) -> None:
        self._first: dict[tuple[int, int, int], bytes] = {}
        self.orphans = 0  # halves dropped because their twin never came

    def feed(self, msg: can.Message) -> Gen2Message | None:
        """A complete message, or None while waiting for the second half. Raises ProtocolError."""
        if msg.is_fd or msg.is_error_frame or msg.is_remote_frame:
            return decode(msg)
        command, src, dst, part = _check_header(msg.arbitration_id, msg.is_extended_id)
        if command in GROUP_COMMANDS:
            raise ProtocolError(f"{command.name} from 0x{src:02X}: a group command comes only on CAN FD")
        s = _STRUCTS[command]
        if s.size <= CLASSIC_BYTES:
            if part:
                raise ProtocolError(f"{command.name} from 0x{src:02X}: has no second part")
            return decode_payload(command, src, dst, bytes(msg.data))
        key = (command, src, dst)
        data = bytes(msg.data)
        if part == 0:
            if len(data) != CLASSIC_BYTES:
                raise ProtocolError(f"{command.name} from 0x{src:02X}: first half of {len(data)} bytes, expected 8")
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
