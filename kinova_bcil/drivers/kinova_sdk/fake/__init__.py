"""The fake SDK: `fake_kinova.c` (a C library of the project's own with the SDK's symbols and struct layouts),
compiled with the machine's C compiler, and the Python backend that routes its device transactions into simulated
arms (`drivers/sim`): RS-485 messages go through a `kinova-sim` bus as the CAN frames the generic mapping makes of
them (arbitration id = command << 16 | source << 8 | destination, 16 data bytes), and the high-level API's
getters and trajectory points go to the arm itself, each position reading advancing it one control period.

It stands where Kinova's libraries would: the binding loads it by path through the same probing, the
`kinova-usb` bus and the API arm drive it through the same calls, so a test runs the whole real path on the
simulator. Fault hooks (`set_fault`) act in C: NACKs, timeouts, a short read, an arm unplugged mid-run; a missing
device is a fake with no device added.
"""

from __future__ import annotations

import ctypes
import os
import shutil
import subprocess
from dataclasses import dataclass, field
from enum import IntEnum
from pathlib import Path
from typing import Any

import can

from kinova_bcil.drivers.kinova_sdk import binding as B

SOURCE = Path(__file__).with_name("fake_kinova.c")
LIBRARY_NAME = B.COMMAND_LAYERS[0]
_RAD = 3.141592653589793 / 180.0
_DEG = 180.0 / 3.141592653589793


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


def find_compiler() -> str | None:
    """$CC, else cc, gcc or clang on the path; None when the machine has none."""
    for c in (os.environ.get("CC"), "cc", "gcc", "clang"):
        if c and shutil.which(c):
            return shutil.which(c)
    return None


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
        self.lib.FakeKinova_PowerCycle(index)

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
                d.bus.send(to_frame(msgs[i]))
            out[0] = n
            return B.SUCCESS
        if op is Op.RS485_READ:
            msgs = ctypes.cast(buf, ctypes.POINTER(B.RS485_Message))
            k = 0
            while k < n:
                f = d.bus.recv(0)
                if f is None:
                    break
                if from_frame(f, msgs[k]):
                    k += 1
            out[0] = k
            return B.SUCCESS
        arm = self._arm(d)
        if op in (Op.GET_POSITION, Op.GET_VELOCITY, Op.GET_FORCE, Op.GET_FORCE_GF):
            if op is Op.GET_POSITION:
                # the cycle's first reading: one period of the base's loop passes, as a kinova-sim bus advances on
                # the cyclic state request, so both paths see the same world at the same cycle
                arm.step()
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
            v = [a.Actuator1, a.Actuator2, a.Actuator3, a.Actuator4, a.Actuator5, a.Actuator6]
            for j in range(6):
                arm.set_velocity_command(j, v[j] * _RAD)
            d.trajectory_points += 1
            return B.SUCCESS
        if op is Op.START_CONTROL:
            arm.set_mode("velocity")
            return B.SUCCESS
        if op is Op.STOP_CONTROL:
            arm.set_mode("idle")
            return B.SUCCESS
        if op is Op.ERASE:
            for j in range(6):
                arm.set_velocity_command(j, 0.0)
            return B.SUCCESS
        if op is Op.TORQUE_ZERO:
            d.zeroed.append(n)
            return B.SUCCESS
        if op is Op.SWITCH_TORQUE:
            arm.set_mode("torque" if n else "velocity")
            return B.SUCCESS
        if op is Op.TORQUE_COMMAND:
            if arm.mode != "torque":
                return 2100
            tq = ctypes.cast(buf, ctypes.POINTER(ctypes.c_float))
            for j in range(6):
                arm.set_torque_command(j, float(tq[j]))
            return B.SUCCESS
        return 2100


def to_frame(m: B.RS485_Message) -> can.Message:
    """The CAN frame the generic mapping makes of an RS-485 message."""
    return can.Message(
        arbitration_id=((m.Command & 0xFFF) << 16) | (m.SourceAddress << 8) | m.DestinationAddress,
        is_extended_id=True, is_fd=True, bitrate_switch=True, data=bytes(m.Data.bytes),
    )


def from_frame(f: can.Message, m: B.RS485_Message) -> bool:
    """Fill `m` from a frame; False for a frame no RS-485 message can carry (error frames, over 16 bytes)."""
    if f.is_error_frame or len(f.data) > 16:
        return False
    aid = f.arbitration_id
    m.Command = (aid >> 16) & 0xFFF
    m.SourceAddress = (aid >> 8) & 0xFF
    m.DestinationAddress = aid & 0xFF
    ctypes.memmove(m.Data.bytes, bytes(f.data).ljust(16, b"\0"), 16)
    return True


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
