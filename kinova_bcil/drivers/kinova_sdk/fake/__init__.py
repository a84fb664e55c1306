"""The fake SDK: `fake_kinova.c` (a C library of the project's own with the SDK's symbols and struct layouts),
compiled with the machine's C compiler, and the Python backend that routes its device transactions into simulated
arms (`drivers/sim`).

RS-485: each message goes to a `kinova-sim` bus as the CAN FD frame `protocol.rs485_frame` makes of it, and the
bus's answers come back through `protocol.rs485_fields`: the simulated actuators answer the real message set
(0x01/0x02, 0x14 answered by 0x15-0x17, 0x203/0x204, 0x30, 0x33, ACK/NACK) exactly as they do to `KinovaGen2` on
`kinova-sim`, and the world advances when all six joints have their 0x14.

The high-level API: the fake plays the base (`FakeBase`). Like a Gen2's base it has no velocity servo of its own in
the actuators to lean on: the actuators take position targets (the simulated arm's position mode), and the base
turns each ANGULAR_VELOCITY trajectory point into six targets, moved by v T and kept within the driver's `LEAD` of
the angles it reads, as `KinovaGen2` does on the host in velocity mode; each trajectory point (or torque command)
then advances the world one control period, as a cycle's six 0x14 do on `kinova-sim`. When points stop, the
actuators hold the last targets. The getters read the arm's state through the actuators' float32 words; the
gravity-free torque is the base's model's (the simulated arm's own, tool included).

It stands where Kinova's libraries would: the binding loads it by path through the same probing, the
`kinova-usb` bus and the API arm drive it through the same calls, so a test runs the whole real path on the
simulator. Fault hooks (`set_fault`) act in C: NACKs, timeouts, a short read, an arm unplugged mid-run; a missing
device is a fake with no device added.
"""

from __future__ import annotations

import ctypes
import math
import os
import struct
import subprocess
from dataclasses import dataclass, field
from enum import IntEnum
from pathlib import Path
from typing import Any

from kinova_bcil.drivers import protocol as P
from kinova_bcil.drivers.kinova_gen2 import LEAD, STOP_TIME
from kinova_bcil.drivers.kinova_sdk import binding as B
from kinova_bcil.drivers.sim.arm import SimArm
from kinova_bcil.drivers.sim.native import find_compiler
from kinova_bcil.errors import ProtocolError

SOURCE = Path(__file__).with_name("fake_kinova.c")
LIBRARY_NAME = B.COMMAND_LAYERS[0]
_RAD = math.pi / 180.0
_DEG = 180.0 / math.pi
_F32X6 = struct.Struct("<6f")


class Fault(IntEnum):
    NONE = 0
    NACK = 1
    TIMEOUT = 2
    SHORT_READ = 3
    UNPLUG = 4


class Op(IntEnum):
    RS485_WRITE = 1
    RS485_READ = 2
    GET_POSITION = 3
    GET_VELOCITY = 4
    GET_FORCE = 5
    GET_FORCE_GF = 6
    TRAJECTORY = 7
    TORQUE_ZERO = 8
    START_CONTROL = 9
    STOP_CONTROL = 10
    RS485_ACTIVATE = 11
    ERASE = 12
    TORQUE_COMMAND = 13
    SWITCH_TORQUE = 14


def build(out_dir: str | os.PathLike[str], prefix: str = "OpenRS485_", compiler: str | None = None) -> Path:
    """Compile the fake into `out_dir` under the SDK's command-layer file name; the folder to pass as --sdk-dir.

    :param prefix: the flavour of the RS-485 names it exports (one of binding.RS485_FLAVOURS' prefixes)
    :raises RuntimeError: no C compiler, or the compile failed
    """
    cc = compiler or find_compiler()
    if cc is None:
        raise RuntimeError("no C compiler (cc, gcc or clang) to build the fake Kinova SDK")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    tmp = out / (LIBRARY_NAME + ".tmp")
    r = subprocess.run(
        [cc, "-shared", "-fPIC", "-O1", "-std=c11", "-Wall", "-Werror", f"-DRS485_PREFIX={prefix}", str(SOURCE),
         "-o", str(tmp)],
        capture_output=True, text=True, check=False,
    )
    if r.returncode != 0:
        raise RuntimeError(f"building the fake Kinova SDK failed: {r.stderr.strip()}")
    tmp.replace(out / LIBRARY_NAME)
    return out


_BACKEND = ctypes.CFUNCTYPE(ctypes.c_int, ctypes.c_int, ctypes.c_int, ctypes.c_void_p, ctypes.c_int,
                            ctypes.POINTER(ctypes.c_int))


@dataclass
class FakeDevice:
    serial: str
    channel: str  # the simulated arm's registry name
    velocity_factor: float  # what GetAngularVelocity reports of the true speed (0.5: the common firmware's half)
    bus: Any = None  # the kinova-sim bus its RS-485 messages cross, opened when RS-485 is activated
    zeroed: list[int] = field(default_factory=list)  # actuator addresses SetTorqueZero was called for
    trajectory_points: int = 0
    base: FakeBase | None = None  # the base's velocity mode, made when the control API starts


class FakeKinova:
    """The loaded fake library and its backend. One per library file: the SDK's state is process-wide."""

    def __init__(self, sdk_dir: str | os.PathLike[str]) -> None:
        self.path = str(Path(sdk_dir) / LIBRARY_NAME)
        self.lib = ctypes.CDLL(self.path, mode=ctypes.RTLD_GLOBAL)
        lib = self.lib
        lib.FakeKinova_AddDevice.argtypes = [ctypes.c_char_p, ctypes.c_char_p, ctypes.c_int, ctypes.c_int,
                                             ctypes.c_int]
        lib.FakeKinova_AddDevice.restype = ctypes.c_int
        lib.FakeKinova_SetFault.argtypes = [ctypes.c_int, ctypes.c_int, ctypes.c_int]
        lib.FakeKinova_SetFault.restype = None
        lib.FakeKinova_PowerCycle.argtypes = [ctypes.c_int]
        lib.FakeKinova_Transactions.restype = ctypes.c_long
        lib.FakeKinova_Switches.restype = ctypes.c_long
        lib.FakeKinova_SetBackend.argtypes = [_BACKEND]
        lib.FakeKinova_Reset.restype = None
        self.devices: list[FakeDevice] = []
        self.errors: list[BaseException] = []  # exceptions the backend met (returned to C as 666)
        self._cb = _BACKEND(self._backend)  # kept referenced: C holds only the pointer
        lib.FakeKinova_SetBackend(self._cb)
        self.reset()

    # ----------------------------------------------------------------- set-up
    def reset(self) -> None:
        """No device, no fault, the API closed: a fresh library."""
        for d in self.devices:
            if d.bus is not None:
                d.bus.shutdown()
        self.devices = []
        self.errors = []
        self.lib.FakeKinova_Reset()

    def add_device(self, serial: str, channel: str, model: str = "JACO2 6DOF (fake)",
                   firmware: tuple[int, int, int] = (6, 1, 2), velocity_factor: float = 0.5) -> None:
        """An arm the SDK will list: `serial`, backed by the simulated arm on registry channel `channel`."""
        self.lib.FakeKinova_AddDevice(serial.encode(), model.encode(), *firmware)
        self.devices.append(FakeDevice(serial, channel, velocity_factor))

    def set_fault(self, kind: Fault, after: int = 0, count: int = -1) -> None:
        """From the `after`-th device transaction on, `count` transactions (-1: all) meet `kind`."""
        self.lib.FakeKinova_SetFault(int(kind), after, count)

    def power_cycle(self, index: int) -> None:
        """Power the arm off and on: RS-485 mode ends, and so does its link to the simulated actuators."""
        self.lib.FakeKinova_PowerCycle(index)
        d = self.devices[index]
        if d.bus is not None:
            d.bus.shutdown()
            d.bus = None
        d.base = None

    @property
    def transactions(self) -> int:
        return int(self.lib.FakeKinova_Transactions())

    @property
    def switches(self) -> int:
        """How often SetActiveDevice changed the active arm."""
        return int(self.lib.FakeKinova_Switches())

    # ----------------------------------------------------------------- the backend
    def _backend(self, op: int, device: int, buf: int | None, n: int, out: Any) -> int:
        try:
            return self._handle(Op(op), self.devices[device], buf, n, out)
        except BaseException as e:  # an exception must not cross into C
            self.errors.append(e)
            return 666

    def _arm(self, d: FakeDevice) -> Any:
        from kinova_bcil.drivers.sim import registry

        arm = registry.get(d.channel)
        if arm is None:
            raise RuntimeError(f"fake Kinova SDK: no simulated arm on channel '{d.channel}'")
        return arm

    @staticmethod
    def _base(d: FakeDevice, arm: SimArm) -> FakeBase:
        if d.base is None or d.base.arm is not arm:
            d.base = FakeBase(arm)
        return d.base

    def _handle(self, op: Op, d: FakeDevice, buf_or_none: int | None, n: int, out: Any) -> int:
        buf = buf_or_none or 0
        if op is Op.RS485_ACTIVATE:
            from kinova_bcil.drivers.sim.bus import KinovaSimBus

            if d.bus is None:
                d.bus = KinovaSimBus(channel=d.channel, fd=True)
            return B.SUCCESS
        if op is Op.RS485_WRITE:
            msgs = ctypes.cast(buf, ctypes.POINTER(B.RS485_Message))
            for i in range(n):
                d.bus.send(P.rs485_frame(*B.message_fields(msgs[i])))
            out[0] = n
            return B.SUCCESS
        if op is Op.RS485_READ:
            msgs = ctypes.cast(buf, ctypes.POINTER(B.RS485_Message))
            k = 0
            while k < n:
                f = d.bus.recv(0)
                if f is None:
                    break
                try:
                    fields = P.rs485_fields(f)
                except ProtocolError:
                    continue  # an error frame, say: nothing an RS-485 message carries
                B.fill_message(msgs[k], *fields)
                k += 1
            out[0] = k
            return B.SUCCESS
        arm = self._arm(d)
        if op in (Op.GET_POSITION, Op.GET_VELOCITY, Op.GET_FORCE, Op.GET_FORCE_GF):
            # a reading does not advance the world: a command does (below), as on kinova-sim
            theta, dtheta, tau_raw, tau = arm.state()
            vals = {
                Op.GET_POSITION: theta * _DEG,
                Op.GET_VELOCITY: dtheta * _DEG * d.velocity_factor,
                Op.GET_FORCE: tau_raw,
                Op.GET_FORCE_GF: tau,
            }[op]
            arr = ctypes.cast(buf, ctypes.POINTER(ctypes.c_float))
            for j in range(6):
                arr[j] = float(vals[j])
            return B.SUCCESS
        if op is Op.TRAJECTORY:
            p = ctypes.cast(buf, ctypes.POINTER(B.TrajectoryPoint)).contents
            if p.Position.Type != B.ANGULAR_VELOCITY:
                return 2100
            a = p.Position.Actuators
            self._base(d, arm).velocity([a.Actuator1, a.Actuator2, a.Actuator3, a.Actuator4, a.Actuator5,
                                         a.Actuator6])
            d.trajectory_points += 1
            return B.SUCCESS
        if op is Op.START_CONTROL:
            d.base = FakeBase(arm)
            return B.SUCCESS
        if op in (Op.STOP_CONTROL, Op.ERASE):
            self._base(d, arm).hold()  # the base stops the arm where it comes to rest
            return B.SUCCESS
        if op is Op.TORQUE_ZERO:
            d.zeroed.append(n)
            return B.SUCCESS
        if op is Op.SWITCH_TORQUE:
            if n:
                arm.set_mode("torque")
            else:
                self._base(d, arm).hold()
            return B.SUCCESS
        if op is Op.TORQUE_COMMAND:
            if arm.mode != "torque":
                return 2100
            tq = ctypes.cast(buf, ctypes.POINTER(ctypes.c_float))
            for j in range(6):
                arm.set_torque_command(j, float(tq[j]))
            arm.step()
            return B.SUCCESS
        return 2100


def _f32(values: list[float]) -> list[float]:
    """`values` rounded to float32, as the actuators' words carry them."""
    return list(_F32X6.unpack(_F32X6.pack(*values)))


class FakeBase:
    """The base's velocity mode over the simulated actuators' position loops (see the module's doc)."""

    def __init__(self, arm: SimArm) -> None:
        self.arm = arm
        self.target: list[float] = []
        self.hold()

    def angles(self) -> list[float]:
        """The angles the base reads from its actuators (rad, through their float32 degrees)."""
        return [x * _RAD for x in _f32(self.arm.wire_values()[0])]

    def hold(self) -> None:
        """Position control, the targets where the arm comes to rest: angle + speed x STOP_TIME (KinovaGen2.stop's)."""
        self.arm.set_mode("position")
        th, dth, _ = self.arm.wire_values()
        self.target = [(a + v * STOP_TIME) * _RAD for a, v in zip(_f32(th), _f32(dth), strict=True)]
        self._send()

    def velocity(self, v_deg: list[float]) -> None:
        """One ANGULAR_VELOCITY point (deg/s): each target moves by v T within LEAD of its angle, then the world
        advances one control period."""
        if self.arm.mode != "position":
            self.hold()
        T = self.arm.period
        self.target = [min(max(o + v * _RAD * T, t - LEAD), t + LEAD)
                       for o, v, t in zip(self.target, v_deg, self.angles(), strict=True)]
        self._send()
        self.arm.step()

    def _send(self) -> None:
        # the targets as a 0x14 carries them to the actuators: float32 degrees
        for j, x in enumerate(_f32([x * _DEG for x in self.target])):
            self.arm.set_position_command(j, x * _RAD)


_LOADED: dict[str, FakeKinova] = {}


def fake_sdk(sdk_dir: str | os.PathLike[str]) -> FakeKinova:
    """The fake built into `sdk_dir` (see `build`), loaded once per process, reset to no device and no fault."""
    path = str(Path(sdk_dir).resolve())
    if path not in _LOADED:
        _LOADED[path] = FakeKinova(path)
    fk = _LOADED[path]
    fk.reset()
    return fk


def sdk_dir_of(fk: FakeKinova) -> str:
    return str(Path(fk.path).parent)


def child_world(sdk_dir: str, serial: str, channel: str, sim: dict[str, Any]) -> None:
    """For an arm process (`pair.RemoteArm`'s init): load the fake from `sdk_dir`, create the simulated arm on
    `channel` from SimConfig fields `sim`, and list it as the device `serial`."""
    from kinova_bcil.drivers.sim import registry
    from kinova_bcil.drivers.sim.config import SimConfig

    registry.create(channel, SimConfig(**sim))
    fake_sdk(sdk_dir).add_device(serial, channel)
