"""ctypes binding of Kinova's Gen2 SDK (USB command and communication layers): structs, calls, return codes.

The declarations are the project's own, written from the public facts on the SDK (docs/hardware.md names the
sources): C linkage, C++ references passed as pointers, natural 4-byte alignment on x86-64. Every struct's size is
checked when this module is imported, so a layout mistake fails at once rather than as a corrupted reading.

Loading: the libraries are looked for in the folder given by `sdk_dir` (the CLI's --sdk-dir), else in
$KINOVA_SDK_DIR, else by bare name through the system loader (LD_LIBRARY_PATH, ld.so.cache). Kinova's command
layer opens its comm layer by a bare name, so that folder must also be on LD_LIBRARY_PATH when the process starts;
`load()` says so when the command layer loads but cannot find its partner.

The RS-485 pass-through is exported under different names by different builds; `load()` probes the flavours in
`RS485_FLAVOURS` in both libraries and reports which one it found.
"""

from __future__ import annotations

import ctypes
import os
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from kinova_bcil.errors import TransportError

ENV_DIR = "KINOVA_SDK_DIR"
SUCCESS = 1  # NO_ERROR_KINOVA: the SDK's success code (not 0)
MAX_DEVICES = 20
MAX_RS485 = 50  # messages one OpenRS485_Read / Write call takes
ANGULAR_VELOCITY = 8  # UserPosition.Type of a joint velocity point (deg/s)
ANGULAR_POSITION = 2
COMMAND_SIZE = 70  # floats in SendAngularTorqueCommand's array
API_VERSION_COUNT = 3
JOINT_ADDRESSES = (0x10, 0x11, 0x12, 0x13, 0x14, 0x15)

# --------------------------------------------------------------------------------------------- structs


class AngularInfo(ctypes.Structure):
    _fields_ = [(f"Actuator{i}", ctypes.c_float) for i in range(1, 8)]


class AngularPosition(ctypes.Structure):
    _fields_ = [("Actuators", AngularInfo), ("Finger1", ctypes.c_float), ("Finger2", ctypes.c_float),
                ("Finger3", ctypes.c_float)]


class CartesianInfo(ctypes.Structure):
    _fields_ = [(n, ctypes.c_float) for n in ("X", "Y", "Z", "ThetaX", "ThetaY", "ThetaZ")]


class FingersPosition(ctypes.Structure):
    _fields_ = [("Finger1", ctypes.c_float), ("Finger2", ctypes.c_float), ("Finger3", ctypes.c_float)]


class Limitation(ctypes.Structure):
    _fields_ = [(n, ctypes.c_float) for n in (
        "speedParameter1", "speedParameter2", "speedParameter3", "forceParameter1", "forceParameter2",
        "forceParameter3", "accelerationParameter1", "accelerationParameter2", "accelerationParameter3")]


class UserPosition(ctypes.Structure):
    _fields_ = [("Type", ctypes.c_int), ("Delay", ctypes.c_float), ("CartesianPosition", CartesianInfo),
                ("Actuators", AngularInfo), ("HandMode", ctypes.c_int), ("Fingers", FingersPosition)]


class TrajectoryPoint(ctypes.Structure):
    _fields_ = [("Position", UserPosition), ("LimitationsActive", ctypes.c_int), ("SynchroType", ctypes.c_int),
                ("Limitations", Limitation)]


class KinovaDevice(ctypes.Structure):
    _fields_ = [("SerialNumber", ctypes.c_char * 20), ("Model", ctypes.c_char * 20),
                ("VersionMajor", ctypes.c_int), ("VersionMinor", ctypes.c_int), ("VersionRelease", ctypes.c_int),
                ("DeviceType", ctypes.c_int), ("DeviceID", ctypes.c_int)]


class _RS485Data(ctypes.Union):
    _fields_ = [("bytes", ctypes.c_uint8 * 16), ("floats", ctypes.c_float * 4), ("words", ctypes.c_uint32 * 4)]


class RS485_Message(ctypes.Structure):  # noqa: N801 - the SDK's name
    _fields_ = [("Command", ctypes.c_int16), ("SourceAddress", ctypes.c_uint8),
                ("DestinationAddress", ctypes.c_uint8), ("Data", _RS485Data)]


SIZES: dict[type[ctypes.Structure], int] = {
    AngularInfo: 28, AngularPosition: 40, CartesianInfo: 24, Limitation: 36, UserPosition: 76,
    TrajectoryPoint: 120, KinovaDevice: 60, RS485_Message: 20,
}
for _t, _n in SIZES.items():
    if ctypes.sizeof(_t) != _n:  # pragma: no cover - an ABI this binding does not know
        raise ImportError(f"kinova_sdk: {_t.__name__} is {ctypes.sizeof(_t)} bytes here, the SDK's is {_n}")
# the offsets the SDK's trajectory point relies on (the rest follows from the sizes)
assert UserPosition.Actuators.offset == 32 and UserPosition.HandMode.offset == 60
assert TrajectoryPoint.LimitationsActive.offset == 76 and TrajectoryPoint.Limitations.offset == 84

RS485Array = RS485_Message * MAX_RS485


def fill_message(m: RS485_Message, command: int, src: int, dst: int, data: bytes) -> None:
    """Write one message's four fields into `m` (`data`: its 16 bytes)."""
    m.Command, m.SourceAddress, m.DestinationAddress = command, src, dst
    ctypes.memmove(m.Data.bytes, data, 16)


def message_fields(m: RS485_Message) -> tuple[int, int, int, bytes]:
    """(command, source, destination, the 16 data bytes) of `m`; the command as the 12-bit code."""
    return m.Command & 0xFFF, m.SourceAddress, m.DestinationAddress, bytes(m.Data.bytes)
DeviceArray = KinovaDevice * MAX_DEVICES

# --------------------------------------------------------------------------------------------- return codes

_MEANINGS: dict[int, str] = {
    666: "unknown error",
    1015: "no Kinova device found (is the arm powered, its USB cable in, and the udev rule installed?)",
    1017: "RS-485 error", 1018: "RS-485 error", 1019: "RS-485 error",
    1020: "RS-485 timeout: the actuators did not answer",
    1021: "device not accessible (another process holds it?)",
    1022: "communication timeout",
    2001: "error while initialising the API",
    2002: "error while loading the communication layer (is the SDK's folder on LD_LIBRARY_PATH?)",
    2003: "NACK on the first packet", 2004: "communication failed", 2005: "NACK",
    2006: "cannot initialise the communication layer",
    2100: "a parameter is not valid", 2101: "the API is not initialised",
    9999: "NACK: the arm refused the command",
}


def meaning(code: int) -> str:
    """Kinova's meaning of a return code, in words."""
    if code in _MEANINGS:
        return _MEANINGS[code]
    if 1001 <= code <= 1016:
        return "USB or library error"
    if 2007 <= code <= 2015 or code == 2102:
        return "a function is missing from the communication layer"
    return "unlisted code"


class SdkError(TransportError):
    """A call of Kinova's SDK returned something else than success (1). `code` is Kinova's number."""

    def __init__(self, call: str, code: int) -> None:
        self.call, self.code = call, code
        super().__init__(f"Kinova SDK {call}: error {code} ({meaning(code)})")


class NoDevice(SdkError):
    """1015: no arm on the bus, or not the one asked for."""


class SdkTimeout(SdkError):
    """1020 or 1022: the arm or its actuators did not answer in time."""


class Nack(SdkError):
    """9999 or 2003/2005: the arm refused the command."""


class LibraryNotFound(TransportError):
    """The SDK's libraries are not where the settings say."""


def raise_for(call: str, code: int) -> None:
    """Raise the typed error of a return code; success (1) returns."""
    if code == SUCCESS:
        return
    cls: type[SdkError] = SdkError
    if code == 1015:
        cls = NoDevice
    elif code in (1020, 1022):
        cls = SdkTimeout
    elif code in (9999, 2003, 2005):
        cls = Nack
    raise cls(call, code)


# --------------------------------------------------------------------------------------------- loading

COMMAND_LAYERS = ("Kinova.API.USBCommandLayerUbuntu.so", "USBCommandLayerUbuntu.so")
COMM_LAYERS = ("Kinova.API.CommLayerUbuntu.so", "USBCommLayerUbuntu.so")
# (prefix of the RS-485 calls, what to call the build in a report)
RS485_FLAVOURS = (
    ("OpenRS485_", "USB (OpenRS485_*)"),
    ("RS485_", "USB (RS485_*)"),
    ("Communication_OpenRS485_", "USB comm layer (Communication_OpenRS485_*)"),
    ("Ethernet_Communication_OpenRS485_", "Ethernet (Ethernet_Communication_OpenRS485_*)"),
    ("Ethernet_OpenRS485_", "Ethernet (Ethernet_OpenRS485_*)"),
)

_c_int_p = ctypes.POINTER(ctypes.c_int)
_ap_p = ctypes.POINTER(AngularPosition)
_rs_p = ctypes.POINTER(RS485_Message)
# name -> (argtypes, restype): every call this project makes, declared once
_API: dict[str, tuple[list[Any], Any]] = {
    "InitAPI": ([], ctypes.c_int),
    "CloseAPI": ([], ctypes.c_int),
    "RefresDevicesList": ([], ctypes.c_int),
    "GetDevices": ([ctypes.POINTER(KinovaDevice), _c_int_p], ctypes.c_int),
    "SetActiveDevice": ([KinovaDevice], ctypes.c_int),
    "GetAPIVersion": ([_c_int_p], ctypes.c_int),
    "StartControlAPI": ([], ctypes.c_int),
    "StopControlAPI": ([], ctypes.c_int),
    "SetAngularControl": ([], ctypes.c_int),
    "EraseAllTrajectories": ([], ctypes.c_int),
    "SendAdvanceTrajectory": ([TrajectoryPoint], ctypes.c_int),
    "SendBasicTrajectory": ([TrajectoryPoint], ctypes.c_int),
    "GetAngularPosition": ([_ap_p], ctypes.c_int),
    "GetAngularVelocity": ([_ap_p], ctypes.c_int),
    "GetAngularForce": ([_ap_p], ctypes.c_int),
    "GetAngularForceGravityFree": ([_ap_p], ctypes.c_int),
    "SetTorqueZero": ([ctypes.c_int], ctypes.c_int),
    "SetTorqueSafetyFactor": ([ctypes.c_float], ctypes.c_int),
    "SwitchTrajectoryTorque": ([ctypes.c_int], ctypes.c_int),
    "SendAngularTorqueCommand": ([ctypes.POINTER(ctypes.c_float)], ctypes.c_int),
}
_COMM: dict[str, tuple[list[Any], Any]] = {
    "InitCommunication": ([], ctypes.c_int),
    "CloseCommunication": ([], ctypes.c_int),
}
_RS485: dict[str, tuple[list[Any], Any]] = {
    "Activate": ([], ctypes.c_int),
    "Read": ([_rs_p, ctypes.c_int, _c_int_p], ctypes.c_int),
    "Write": ([_rs_p, ctypes.c_int, _c_int_p], ctypes.c_int),
}
REQUIRED_API = ("InitAPI", "CloseAPI", "GetDevices", "SetActiveDevice")


def _declare(lib: ctypes.CDLL, name: str, sig: tuple[list[Any], Any]) -> Callable[..., int] | None:
    try:
        fn = getattr(lib, name)
    except AttributeError:
        return None
    fn.argtypes, fn.restype = sig
    return fn


def _search_dirs(sdk_dir: str | os.PathLike[str] | None) -> tuple[list[Path], str]:
    if sdk_dir:
        return [Path(sdk_dir)], f"--sdk-dir {sdk_dir}"
    env = os.environ.get(ENV_DIR)
    if env:
        return [Path(env)], f"${ENV_DIR}={env}"
    return [], "the system loader's path (set --sdk-dir or $KINOVA_SDK_DIR to choose a folder)"


def _open(names: Sequence[str], dirs: list[Path]) -> tuple[ctypes.CDLL | None, str, str]:
    """The first library of `names` that loads; (lib, path, last error)."""
    err = ""
    for n in names:
        candidates = [str(d / n) for d in dirs] if dirs else [n]
        for c in candidates:
            if dirs and not Path(c).exists():
                continue
            try:
                # RTLD_GLOBAL as Kinova's own examples open it: the command layer resolves comm-layer symbols
                return ctypes.CDLL(c, mode=ctypes.RTLD_GLOBAL), c, ""
            except OSError as e:
                err = str(e)
    return None, "", err


@dataclass
class Sdk:
    """The loaded libraries and their declared calls. Build it with `load()`."""

    command_path: str
    comm_path: str
    flavour: str  # the report name of the RS-485 flavour found, or "none"
    api: dict[str, Callable[..., int]] = field(default_factory=dict)
    comm: dict[str, Callable[..., int]] = field(default_factory=dict)
    rs485: dict[str, Callable[..., int]] = field(default_factory=dict)
    libs: list[ctypes.CDLL] = field(default_factory=list)

    def call(self, name: str, *args: Any) -> int:
        """Call an API function by name and raise its typed error unless it returns success."""
        fn = self.api.get(name) or self.comm.get(name)
        if fn is None:
            raise LibraryNotFound(f"{self.command_path} has no function {name}")
        code = int(fn(*args))
        raise_for(name, code)
        return code

    def has(self, name: str) -> bool:
        return name in self.api or name in self.comm

    def rs485_call(self, name: str, *args: Any) -> None:
        fn = self.rs485.get(name)
        if fn is None:
            raise SdkError(f"RS485 {name}", 2015)
        raise_for(f"{self.flavour_prefix}{name}", int(fn(*args)))

    @property
    def flavour_prefix(self) -> str:
        return next((p for p, n in RS485_FLAVOURS if n == self.flavour), "")

    # ----------------------------------------------------------------- the calls with their marshalling
    def devices(self) -> list[KinovaDevice]:
        """The arms the SDK sees (RefresDevicesList first when the build has it). Raises NoDevice for none."""
        if "RefresDevicesList" in self.api:
            self.api["RefresDevicesList"]()
        arr = DeviceArray()
        result = ctypes.c_int(0)
        n = int(self.api["GetDevices"](arr, ctypes.byref(result)))
        raise_for("GetDevices", result.value)
        if n <= 0:
            raise NoDevice("GetDevices", 1015)
        return [arr[i] for i in range(min(n, MAX_DEVICES))]

    def api_version(self) -> tuple[int, int, int]:
        v = (ctypes.c_int * API_VERSION_COUNT)()
        self.call("GetAPIVersion", v)
        return (int(v[0]), int(v[1]), int(v[2]))

    def angular(self, getter: str) -> list[float]:
        """The six joints' values of one Get* call returning an AngularPosition."""
        ap = AngularPosition()
        self.call(getter, ctypes.byref(ap))
        a = ap.Actuators
        return [a.Actuator1, a.Actuator2, a.Actuator3, a.Actuator4, a.Actuator5, a.Actuator6]


def load(sdk_dir: str | os.PathLike[str] | None = None) -> Sdk:
    """Load Kinova's libraries from `sdk_dir`, $KINOVA_SDK_DIR or the loader path, and declare every call.

    :param sdk_dir: folder holding the SDK's .so files (None: $KINOVA_SDK_DIR, then the loader's path)
    :returns: the loaded SDK
    :raises LibraryNotFound: no command layer, or one without the calls every build has
    """
    dirs, where = _search_dirs(sdk_dir)
    if dirs and not dirs[0].is_dir():
        raise LibraryNotFound(f"Kinova SDK folder {dirs[0]} does not exist (from {where})")
    cmd, cmd_path, err = _open(COMMAND_LAYERS, dirs)
    if cmd is None:
        hint = f": {err}" if err else ""
        if "CommLayer" in err:
            hint += f"; the command layer opens its comm layer by name, so put {dirs[0] if dirs else 'its folder'} " \
                    "on LD_LIBRARY_PATH before starting"
        raise LibraryNotFound(f"no Kinova SDK command layer ({' or '.join(COMMAND_LAYERS)}) in {where}{hint}")
    comm, comm_path, _ = _open(COMM_LAYERS, dirs)
    libs = [cmd] + ([comm] if comm is not None else [])
    sdk = Sdk(cmd_path, comm_path, "none", libs=libs)
    for name, sig in _API.items():
        fn = _declare(cmd, name, sig)
        if fn is not None:
            sdk.api[name] = fn
    missing = [n for n in REQUIRED_API if n not in sdk.api]
    if missing:
        eth = _declare(cmd, "Ethernet_InitAPI", ([], ctypes.c_int)) is not None
        extra = " (an Ethernet build: its Ethernet_* API is not supported, use the USB libraries)" if eth else ""
        raise LibraryNotFound(f"{cmd_path} lacks {', '.join(missing)}{extra}")
    for lib in libs[::-1]:  # the comm layer's own calls take precedence over the command layer's wrappers
        for name, sig in _COMM.items():
            fn = _declare(lib, name, sig)
            if fn is not None:
                sdk.comm[name] = fn
    for prefix, report in RS485_FLAVOURS:
        for lib in libs[::-1]:
            found = {k: _declare(lib, prefix + k, sig) for k, sig in _RS485.items()}
            if all(found.values()):
                sdk.rs485 = {k: f for k, f in found.items() if f is not None}
                sdk.flavour = report
                return sdk
    return sdk
