"""`kinova-usb`: a python-can interface over Kinova's SDK RS-485 pass-through, so KinovaGen2 drives a real arm.

    can.Bus(interface="kinova-usb", channel="PJ00900006153440001", confirm_rs485=True, sdk_dir="/opt/kinova/lib")

opens the SDK, makes the arm with that serial the active device and activates RS-485 on it. **Activating RS-485
switches the arm's base off until the arm is power-cycled**: the joystick, the high-level API and the base's
protections (its joint, speed and torque limits, its collision checks) no longer act, only the host's do. So the
bus refuses to open without `confirm_rs485=True` (the CLI's --confirm-rs485).

A frame maps to an RS485_Message through `protocol.rs485_fields` / `rs485_frame`, the project's one mapping of the
actuators' message set onto CAN FD frames: the identifier carries command, source and destination, the 16 data
bytes are the message's. A frame that is not one whole message (a classic-CAN half, a standard identifier) cannot
cross RS-485 and is refused, so the transport must use the CAN FD framing (TransportConfig.fd, the default).

Batching: the SDK's write takes up to 50 messages a call (one USB packet carries 3), so sends are kept and written
together: when `batch` of them wait (default 6, one per joint: a cycle's command burst), when the host starts to
read (a request then its replies), or on flush_tx_buffer() / shutdown. A read takes every message waiting, up to
50 a call, and polls every `poll_interval` seconds until its timeout. An RS-485 timeout (1020) from a read is "no
message yet"; any other error of the SDK is a CanOperationError naming Kinova's code, which the Transport turns
into a TransportError (the runner stops every arm).

The SDK holds one active device per process. Two buses in one process take turns (SetActiveDevice before each
call when the other arm was active); the real SDK's behaviour when switching in RS-485 mode is not known (see
docs/hardware.md), so with two real arms run one process per arm (`kinova_bcil.drivers.kinova_sdk.pair`).
"""

from __future__ import annotations

import collections
import ctypes
import time
from typing import Any

import can

from kinova_bcil.drivers import protocol as P
from kinova_bcil.drivers.kinova_sdk import binding as B
from kinova_bcil.errors import ProtocolError

_BUS_KWARGS = {"bitrate", "data_bitrate", "fd", "receive_own_messages", "interface"}


class Session:
    """The process's one SDK session: opened by the first bus, closed by the last."""

    def __init__(self, sdk: B.Sdk, api: bool) -> None:
        self.sdk = sdk
        self.users = 0
        self.active: str | None = None
        self.known: dict[str, B.KinovaDevice] = {}  # serial -> the SDK's record of it, for SetActiveDevice
        self.init_call = "InitCommunication" if "InitCommunication" in sdk.comm and not api else "InitAPI"

    def open(self) -> None:
        if self.users == 0:
            self.sdk.call(self.init_call)
        self.users += 1

    def close(self) -> None:
        self.users -= 1
        if self.users <= 0:
            self.users = 0
            self.active = None
            self.known = {}
            try:
                self.sdk.call("CloseCommunication" if self.init_call == "InitCommunication" else "CloseAPI")
            except B.SdkError:
                pass


_SESSIONS: dict[tuple[str, bool], Session] = {}


def session(sdk_dir: str | None, api: bool = False) -> Session:
    """The session of the SDK in `sdk_dir` (loaded once per process): the comm layer's for RS-485, the command
    layer's (InitAPI) for the high-level API."""
    sdk = B.load(sdk_dir)
    key = (sdk.command_path, api)
    s = _SESSIONS.get(key)
    if s is None:
        s = _SESSIONS[key] = Session(sdk, api)
    return s


def select(s: Session, serial: str) -> B.KinovaDevice:
    """Make the arm with `serial` the active device; NoDevice naming the serials seen when it is not there.

    The device list is asked for once per arm; later switches (two arms in one process) reuse its record."""
    known = s.known.get(serial)
    if known is not None:
        s.sdk.call("SetActiveDevice", known)
        s.active = serial
        return known
    devices = s.sdk.devices()
    for d in devices:
        if d.SerialNumber.decode(errors="replace") == serial:
            s.sdk.call("SetActiveDevice", d)
            s.active = serial
            s.known[serial] = d
            return d
    seen = ", ".join(d.SerialNumber.decode(errors="replace") for d in devices)
    raise B.NoDevice(f"GetDevices (no arm with serial {serial}; seen: {seen})", 1015)


class KinovaUsbBus(can.BusABC):
    def __init__(self, channel: Any = None, can_filters: Any = None, confirm_rs485: bool = False,
                 sdk_dir: str | None = None, batch: int = 6, poll_interval: float = 0.00025,
                 **kwargs: Any) -> None:
        """Open the arm with serial `channel` in RS-485 mode.

        :param channel: the arm's serial number (``bcil hw probe`` lists it)
        :param confirm_rs485: must be True: activating RS-485 disables the base until a power cycle
        :param sdk_dir: folder of Kinova's libraries (None: $KINOVA_SDK_DIR, then the loader path)
        :param batch: messages kept before one write call (1..50)
        :param poll_interval: pause between read calls while waiting for a reply (s)
        :raises can.CanInitializationError: not confirmed, no SDK, no such arm, or activation refused
        """
        unknown = set(kwargs) - _BUS_KWARGS
        if unknown:
            raise ValueError(f"kinova-usb: unknown option(s) {sorted(unknown)}")
        if not channel:
            raise can.CanInitializationError("kinova-usb: the channel must be the arm's serial (bcil hw probe)")
        self.serial = str(channel)
        if not confirm_rs485:
            raise can.CanInitializationError(
                f"kinova-usb: activating RS-485 on arm {self.serial} switches its base off (joystick, high-level API "
                "and the base's protections) until the arm is power-cycled; confirm with --confirm-rs485 "
                "(confirm_rs485=True) once the power switch is in reach"
            )
        if not 1 <= batch <= B.MAX_RS485:
            raise ValueError(f"kinova-usb: batch must be 1..{B.MAX_RS485}, got {batch}")
        self.batch = batch
        self.poll_interval = poll_interval
        self.channel_info = f"kinova-usb arm {self.serial}"
        self._tx = B.RS485Array()
        self._n_tx = 0
        self._rxbuf = B.RS485Array()
        self._rx: collections.deque[can.Message] = collections.deque()
        self.writes = 0  # SDK write calls, for the batching's accounting
        self.reads = 0
        self.read_timeouts = 0
        try:
            self._s = session(sdk_dir)
        except B.LibraryNotFound as e:
            raise can.CanInitializationError(str(e)) from None
        if not self._s.sdk.rs485:
            raise can.CanInitializationError(
                f"kinova-usb: {self._s.sdk.command_path} exports no RS-485 calls under any known name "
                f"({', '.join(p + '*' for p, _ in B.RS485_FLAVOURS)})"
            )
        self._open = False
        try:
            self._s.open()
            self._open = True
            select(self._s, self.serial)
            self._s.sdk.rs485_call("Activate")
        except B.SdkError as e:
            self._release()
            raise can.CanInitializationError(f"kinova-usb arm {self.serial}: {e}") from None
        super().__init__(channel=channel, can_filters=can_filters)

    # ----------------------------------------------------------------- python-can face
    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        try:
            fields = P.rs485_fields(msg)
        except ProtocolError as e:
            raise can.CanOperationError(f"kinova-usb: {e}: cannot cross RS-485; use the CAN FD framing (--fd)") \
                from None
        B.fill_message(self._tx[self._n_tx], *fields)
        self._n_tx += 1
        if self._n_tx >= self.batch:
            self.flush_tx_buffer()

    def flush_tx_buffer(self) -> None:
        """Write the kept messages in one SDK call."""
        n = self._n_tx
        if not n:
            return
        self._n_tx = 0
        self._activate()
        sent = ctypes.c_int(0)
        self.writes += 1
        try:
            self._s.sdk.rs485_call("Write", self._tx, n, ctypes.byref(sent))
        except B.SdkError as e:
            raise can.CanOperationError(f"kinova-usb arm {self.serial}: {e}") from None
        if sent.value != n:
            raise can.CanOperationError(f"kinova-usb arm {self.serial}: the SDK wrote {sent.value} of {n} messages")

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        # the acceptance filters are applied here, to the messages of each read, so a frame the host does not take
        # (ALL_VALUES_2 and _3: two of each joint's three answers) never ends a wait that replies are still behind
        self.flush_tx_buffer()
        deadline = None if timeout is None else time.perf_counter() + timeout
        rx = self._rx
        while True:
            while rx:
                m = rx.popleft()
                if self._matches_filters(m):
                    return m, True
            self._read_once()
            if rx:
                continue
            now = time.perf_counter()
            if deadline is not None and now >= deadline:
                return None, True
            time.sleep(self.poll_interval if deadline is None else min(self.poll_interval, deadline - now))

    def _read_once(self) -> None:
        self._activate()
        got = ctypes.c_int(0)
        self.reads += 1
        try:
            self._s.sdk.rs485_call("Read", self._rxbuf, B.MAX_RS485, ctypes.byref(got))
        except B.SdkTimeout:
            self.read_timeouts += 1  # nothing came: the caller's timeout decides
            return
        except B.SdkError as e:
            raise can.CanOperationError(f"kinova-usb arm {self.serial}: {e}") from None
        now = time.monotonic()
        for i in range(max(0, min(got.value, B.MAX_RS485))):
            frame = P.rs485_frame(*B.message_fields(self._rxbuf[i]), timestamp=now)
            frame.channel = self.serial
            self._rx.append(frame)

    def _activate(self) -> None:
        if self._s.active != self.serial:
            try:
                select(self._s, self.serial)
            except B.SdkError as e:
                raise can.CanOperationError(f"kinova-usb arm {self.serial}: {e}") from None

    def _release(self) -> None:
        if self._open:
            self._open = False
            self._s.close()

    def shutdown(self) -> None:
        try:
            self.flush_tx_buffer()
        except can.CanError:
            pass  # the actuators hold their last targets, at most the driver's lead from the arm
        finally:
            self._release()
            super().shutdown()
