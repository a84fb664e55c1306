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

The Gen2's timing (`timing.Gen2Timing`, off by default: `FakeKinova.set_timing`): the calls block for USB
latencies, the base applies velocity points on its own 10 ms tick from a 2000-deep FIFO on the wall clock, torque
mode reverts after 250 ms without a command, the torque offsets drift and the velocity reading is noisy. Off, the
fake is lock-step, as above, and a run equals one on kinova-sim.

It stands where Kinova's libraries would: the binding loads it by path through the same probing, the
`kinova-usb` bus and the API arm drive it through the same calls, so a test runs the whole real path on the
simulator. Fault hooks (`set_fault`) act in C: NACKs, timeouts, a short read, an arm unplugged mid-run; a missing
device is a fake with no device added.
"""

from __future__ import annotations

import collections
import ctypes
import math
import os
import random
import struct
import subprocess
import time
from dataclasses import dataclass, field
from enum import IntEnum
from pathlib import Path
from typing import Any

from kinova_bcil.drivers import protocol as P
from kinova_bcil.drivers.kinova_gen2 import LEAD, STOP_TIME
from kinova_bcil.drivers.kinova_sdk import binding as B
from kinova_bcil.drivers.kinova_sdk.fake.timing import Gen2Timing
from kinova_bcil.drivers.sim.arm import SimArm
from kinova_bcil.drivers.sim.native import find_compiler
from kinova_bcil.errors import ProtocolError

SOURCE = Path(__file__).with_name("fake_kinova.c")
LIBRARY_NAME = B.COMMAND_LAYERS[0]
_RAD = math.pi / 180.0
_DEG = 180.0 / math.pi
_F32X6 = struct.Struct("<6f")
_F32X4 = struct.Struct("<4f")
_STATE_REPLIES = (int(P.Command.ALL_VALUES_1), 0x02)  # RS-485 replies whose f[2], f[3] are speed and torque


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
    # the timing model's state (FakeKinova.set_timing): the torque sensors' drifting offsets (Nm), when they were
    # last advanced, and when the RS-485 replies of the last write become readable (time.perf_counter)
    offsets: list[float] = field(default_factory=lambda: [0.0] * 6)
    offsets_at: float = 0.0
    replies_at: float = 0.0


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
        self.timing: Gen2Timing | None = None
        self._rng = random.Random(0)
        self.blocked = 0.0  # seconds the timing model's latencies have blocked calls, for the benchmark
        self._cb = _BACKEND(self._backend)  # kept referenced: C holds only the pointer
        lib.FakeKinova_SetBackend(self._cb)
        self.reset()

    # ----------------------------------------------------------------- set-up
    def reset(self) -> None:
        """No device, no fault, the API closed, lock-step (no timing model): a fresh library."""
        for d in self.devices:
            if d.bus is not None:
                d.bus.shutdown()
        self.devices = []
        self.errors = []
        self.timing = None
        self.blocked = 0.0
        self.lib.FakeKinova_Reset()

    def set_timing(self, timing: Gen2Timing | None) -> None:
        """Switch the Gen2 timing model on (`timing.gen2()` for the reported figures) or off (None: lock-step).
        Set it before the arms connect: a base already made keeps the mode it was made in until the control API
        restarts."""
        self.timing = timing
        self._rng = random.Random(timing.seed if timing is not None else 0)
        now = time.perf_counter()
        for d in self.devices:
            d.offsets = list(timing.initial_offset) if timing is not None else [0.0] * 6
            d.offsets_at = now
            d.base = None

    def torque_offsets(self, index: int) -> list[float]:
        """Device `index`'s torque-sensor offsets now (Nm): the timing model's ground truth of the drift."""
        d = self.devices[index]
        self._drift(d)
        return list(d.offsets)

    def add_device(self, serial: str, channel: str, model: str = "JACO2 6DOF (fake)",
                   firmware: tuple[int, int, int] = (6, 1, 2), velocity_factor: float = 0.5) -> None:
        """An arm the SDK will list: `serial`, backed by the simulated arm on registry channel `channel`."""
        self.lib.FakeKinova_AddDevice(serial.encode(), model.encode(), *firmware)
        t = self.timing
        self.devices.append(FakeDevice(serial, channel, velocity_factor,
                                       offsets=list(t.initial_offset) if t is not None else [0.0] * 6,
                                       offsets_at=time.perf_counter()))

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
            if self.timing is None:
                return self._handle(Op(op), self.devices[device], buf, n, out)
            # the call lasts its drawn USB latency, the fake's own work (the base's ticks, the physics) inside it:
            # what the base does runs on its own processor, not on the host's time
            end = time.perf_counter() + self._latency(Op(op))
            code = self._handle(Op(op), self.devices[device], buf, n, out)
            while (left := end - time.perf_counter()) > 0:
                time.sleep(left)
            return code
        except BaseException as e:  # an exception must not cross into C
            self.errors.append(e)
            return 666

    def _arm(self, d: FakeDevice) -> Any:
        from kinova_bcil.drivers.sim import registry

        arm = registry.get(d.channel)
        if arm is None:
            raise RuntimeError(f"fake Kinova SDK: no simulated arm on channel '{d.channel}'")
        return arm

    def _new_base(self, arm: SimArm) -> FakeBase:
        return FakeBase(arm) if self.timing is None else TimedBase(arm, self.timing)

    def _base(self, d: FakeDevice, arm: SimArm) -> FakeBase:
        if d.base is None or d.base.arm is not arm:
            d.base = self._new_base(arm)
        return d.base

    # ----------------------------------------------------------------- the timing model
    def _latency(self, op: Op) -> float:
        """The transaction's USB time (s), drawn; the call sleeps it out (the GIL released, as a blocking C call)."""
        assert self.timing is not None
        lat = self.timing.rs485_latency if op in (Op.RS485_READ, Op.RS485_WRITE) else self.timing.api_latency
        x = lat.draw(self._rng)
        self.blocked += x
        return x

    def _drift(self, d: FakeDevice) -> None:
        """Advance the offsets' random walk to now."""
        t = self.timing
        now = time.perf_counter()
        dt, d.offsets_at = now - d.offsets_at, now
        if t is None or t.offset_drift == 0 or dt <= 0:
            return
        s = t.offset_drift * math.sqrt(dt)
        d.offsets = [o + self._rng.gauss(0.0, s) for o in d.offsets]

    def _noise(self) -> float:
        assert self.timing is not None
        return self._rng.gauss(0.0, self.timing.velocity_noise) if self.timing.velocity_noise else 0.0

    def _rs485_reply(self, d: FakeDevice, command: int, src: int, data: bytes) -> bytes:
        """A state reply as the timed sensors give it: the joint's torque offset and the speed's noise added."""
        j = src - B.JOINT_ADDRESSES[0]
        if command not in _STATE_REPLIES or not 0 <= j < 6:
            return data
        f = list(_F32X4.unpack(data))
        f[2] += self._noise()
        f[3] += d.offsets[j]
        return _F32X4.pack(*f)

    def _handle(self, op: Op, d: FakeDevice, buf_or_none: int | None, n: int, out: Any) -> int:
        buf = buf_or_none or 0
        timed = self.timing is not None
        if timed:
            self._drift(d)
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
            if timed:
                assert self.timing is not None
                d.replies_at = time.perf_counter() + self.timing.rs485_reply_delay
            return B.SUCCESS
        if op is Op.RS485_READ:
            msgs = ctypes.cast(buf, ctypes.POINTER(B.RS485_Message))
            k = 0
            if timed and time.perf_counter() < d.replies_at:
                n = 0  # the actuators' answers are not back yet
            while k < n:
                f = d.bus.recv(0)
                if f is None:
                    break
                try:
                    command, src, dst, data = P.rs485_fields(f)
                except ProtocolError:
                    continue  # an error frame, say: nothing an RS-485 message carries
                if timed:
                    data = self._rs485_reply(d, command, src, data)
                B.fill_message(msgs[k], command, src, dst, data)
                k += 1
            out[0] = k
            return B.SUCCESS
        arm = self._arm(d)
        if timed and op is not Op.START_CONTROL:
            base = self._base(d, arm)
            if isinstance(base, TimedBase):
                base.catch_up()  # the base's ticks since the last call, on the wall clock
        if op in (Op.GET_POSITION, Op.GET_VELOCITY, Op.GET_FORCE, Op.GET_FORCE_GF):
            # lock-step, a reading does not advance the world: a command does (below), as on kinova-sim
            theta, dtheta, tau_raw, tau = arm.state()
            vals = {
                Op.GET_POSITION: theta * _DEG,
                Op.GET_VELOCITY: dtheta * _DEG * d.velocity_factor,
                Op.GET_FORCE: tau_raw,
                Op.GET_FORCE_GF: tau,
            }[op]
            arr = ctypes.cast(buf, ctypes.POINTER(ctypes.c_float))
            for j in range(6):
                x = float(vals[j])
                if timed and op is Op.GET_VELOCITY:
                    x += self._noise()
                elif timed and op in (Op.GET_FORCE, Op.GET_FORCE_GF):
                    x += d.offsets[j]
                arr[j] = x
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
            d.base = self._new_base(arm)
            return B.SUCCESS
        if op in (Op.STOP_CONTROL, Op.ERASE):
            self._base(d, arm).hold()  # the base stops the arm where it comes to rest
            return B.SUCCESS
        if op is Op.TORQUE_ZERO:
            d.zeroed.append(n)
            j = n - B.JOINT_ADDRESSES[0]
            if timed and 0 <= j < 6:
                d.offsets[j] = -float(arm.state()[2][j])  # the present reading becomes zero
            return B.SUCCESS
        if op is Op.SWITCH_TORQUE:
            if n:
                arm.set_mode("torque")
                base = self._base(d, arm)
                if isinstance(base, TimedBase):
                    base.torque([0.0] * 6)
            else:
                self._base(d, arm).hold()
            return B.SUCCESS
        if op is Op.TORQUE_COMMAND:
            if arm.mode != "torque":
                return 2100
            tq = ctypes.cast(buf, ctypes.POINTER(ctypes.c_float))
            base = self._base(d, arm)
            if isinstance(base, TimedBase):
                base.torque([float(tq[j]) for j in range(6)])  # the world moves on the base's clock
                return B.SUCCESS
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
        self._move(v_deg, self.arm.period)
        self.arm.step()

    def _move(self, v_deg: list[float], dt: float) -> None:
        self.target = [min(max(o + v * _RAD * dt, t - LEAD), t + LEAD)
                       for o, v, t in zip(self.target, v_deg, self.angles(), strict=True)]
        self._send()

    def _send(self) -> None:
        # the targets as a 0x14 carries them to the actuators: float32 degrees
        for j, x in enumerate(_f32([x * _DEG for x in self.target])):
            self.arm.set_position_command(j, x * _RAD)


class TimedBase(FakeBase):
    """The base on the wall clock (the timing model): a FIFO of velocity points, one applied every `base_tick`,
    torque mode held by re-sending the last torque command each tick until `api_torque_revert` passes."""

    def __init__(self, arm: SimArm, timing: Gen2Timing) -> None:
        self.timing = timing
        self.fifo: collections.deque[list[float]] = collections.deque()
        self.dropped = 0  # points sent to a full FIFO
        self.applied = 0  # points the ticks applied
        self.empty_ticks = 0  # velocity-mode ticks that found no point
        self.tick = timing.base_tick
        steps = self.tick / arm.period
        self.steps = round(steps)
        if self.steps < 1 or abs(steps - self.steps) > 1e-6:
            raise RuntimeError(f"fake Kinova SDK: the simulated arm's period {arm.period} s does not divide the "
                               f"base's tick {self.tick} s")
        self.t0 = time.perf_counter()
        self.ticks = 0
        self.torque_cmd = [0.0] * 6
        self.torque_at = -math.inf  # base-clock time of the last torque command
        super().__init__(arm)

    def hold(self) -> None:
        self.fifo.clear()
        super().hold()

    def velocity(self, v_deg: list[float]) -> None:
        """Queue one ANGULAR_VELOCITY point; a full FIFO drops it."""
        if len(self.fifo) >= self.timing.buffer_depth:
            self.dropped += 1
        else:
            self.fifo.append(list(v_deg))

    def torque(self, tau: list[float]) -> None:
        self.torque_cmd = list(tau)
        self.torque_at = self._now()

    def _now(self) -> float:
        return time.perf_counter() - self.t0

    def catch_up(self) -> None:
        """Run the base's ticks due by now."""
        due = int(self._now() / self.tick)
        while self.ticks < due:
            self.ticks += 1
            self._tick(self.ticks * self.tick)

    def _tick(self, t: float) -> None:
        arm = self.arm
        if arm.mode == "torque":
            if t - self.torque_at > self.timing.api_torque_revert:
                self.hold()  # the base reverts to position, the arm held where it comes to rest
            else:
                for j, x in enumerate(self.torque_cmd):
                    arm.set_torque_command(j, x)
        elif self.fifo:
            if arm.mode != "position":
                super().hold()
            self._move(self.fifo.popleft(), self.tick)
            self.applied += 1
        else:
            self.empty_ticks += 1
            self._send()  # nothing queued: the targets stay, the arm stops on them
        for _ in range(self.steps):
            arm.step()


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


def child_world(sdk_dir: str, serial: str, channel: str, sim: dict[str, Any],
                timing: dict[str, Any] | None = None) -> None:
    """For an arm process (`pair.RemoteArm`'s init): load the fake from `sdk_dir`, create the simulated arm on
    `channel` from SimConfig fields `sim`, and list it as the device `serial`; with `timing` (Gen2Timing fields),
    the timing model on."""
    from kinova_bcil.drivers.sim import registry
    from kinova_bcil.drivers.sim.config import SimConfig

    registry.create(channel, SimConfig(**sim))
    fk = fake_sdk(sdk_dir)
    if timing is not None:
        fk.set_timing(Gen2Timing(**timing))
    fk.add_device(serial, channel)
