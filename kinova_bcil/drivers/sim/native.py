"""The simulator's optional compiled part (`_native.c`): the actuators' value replies, their target commands and
their position loop built in C.

On first use the source is compiled with the machine's C compiler ($CC, cc, gcc or clang) and CPython's headers
into a cache folder ($KINOVA_BCIL_CACHE, else $XDG_CACHE_HOME/kinova-bcil, else ~/.cache/kinova-bcil), under a
name that carries the source's hash and the interpreter's ABI tag, so a changed source or another Python builds
anew. Without a compiler, without the headers, on a failed build or with KINOVA_BCIL_NATIVE=0, each loader gives
the pure-Python path, which does the same to the bit (the tests run both): `value_frames` builds the frames with
`protocol.fast_frames`, `position_loop` is `position_loop.python_loop`, `target_taker` leaves the frames to the
bus. Nothing is compiled at install time: an install never needs a compiler.
"""

from __future__ import annotations

import hashlib
import importlib.machinery
import importlib.util
import os
import shutil
import subprocess
import sys
import sysconfig
import threading
from collections.abc import Callable, Sequence
from pathlib import Path
from types import ModuleType
from typing import Any

import can

from kinova_bcil.drivers import protocol as P
from kinova_bcil.drivers.sim.position_loop import PositionLoop, python_loop

SOURCE = Path(__file__).with_name("_native.c")
_MODULE = "_native"
_lock = threading.Lock()
_loaded: dict[str, ModuleType | None] = {}
status = "not loaded"  # what the last load did, for `bcil info` and the tests: "compiled: PATH" or why not

ValueFrames = Callable[[float, Any, Any, Any], list[can.Message]]


def find_compiler() -> str | None:
    """$CC, else cc, gcc or clang on the path; None when the machine has none."""
    for c in (os.environ.get("CC"), "cc", "gcc", "clang"):
        if c and shutil.which(c):
            return shutil.which(c)
    return None


def enabled() -> bool:
    """Whether the compiled path may be used: not when KINOVA_BCIL_NATIVE is 0 (or off, false, no)."""
    return os.environ.get("KINOVA_BCIL_NATIVE", "1").strip().lower() not in ("0", "off", "false", "no")


def cache_dir() -> Path:
    base = os.environ.get("KINOVA_BCIL_CACHE")
    if base:
        return Path(base)
    xdg = os.environ.get("XDG_CACHE_HOME")
    return (Path(xdg) if xdg else Path.home() / ".cache") / "kinova-bcil"


def _library_path() -> Path:
    digest = hashlib.sha256(SOURCE.read_bytes()).hexdigest()[:16]
    suffix = importlib.machinery.EXTENSION_SUFFIXES[0]
    return cache_dir() / f"{_MODULE}-{sys.implementation.cache_tag}-{digest}{suffix}"


def build(out: Path, compiler: str | None = None) -> Path:
    """Compile `_native.c` to the extension module `out` (a temporary file, then renamed: never half-written).

    :raises RuntimeError: no C compiler, no Python headers, or the compile failed (its message in it)
    """
    cc = compiler or find_compiler()
    if cc is None:
        raise RuntimeError("no C compiler (cc, gcc or clang)")
    include = sysconfig.get_paths()["include"]
    if not (Path(include) / "Python.h").is_file():
        raise RuntimeError(f"no Python headers in {include}")
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(f"{out.name}.{os.getpid()}.{threading.get_ident()}.tmp")
    # -ffp-contract=off: a product and its float32 rounding exactly as Python does them, never fused
    cmd = [cc, "-shared", "-fPIC", "-O2", "-std=c11", "-Wall", "-Werror", "-ffp-contract=off", f"-I{include}",
           str(SOURCE), "-o", str(tmp)]
    r = subprocess.run(cmd, capture_output=True, text=True, check=False)
    if r.returncode != 0:
        tmp.unlink(missing_ok=True)
        raise RuntimeError(f"compiling {SOURCE.name} failed: {r.stderr.strip()}")
    tmp.replace(out)
    return out


def load() -> ModuleType | None:
    """The compiled module, built on first use; None (and `status` says why) when it cannot be had."""
    global status
    with _lock:
        try:
            path = _library_path()
        except OSError as e:  # the source is not there (a trimmed install): the Python path
            status = f"pure Python ({e})"
            return None
        key = str(path)
        if key in _loaded:
            return _loaded[key]
        module: ModuleType | None = None
        try:
            if not path.is_file():
                build(path)
            spec = importlib.util.spec_from_file_location(_MODULE, path)
            assert spec is not None and spec.loader is not None
            module = importlib.util.module_from_spec(spec)
            spec.loader.exec_module(module)
            status = f"compiled: {path}"
        except (RuntimeError, OSError, ImportError) as e:
            status = f"pure Python ({e})"
        _loaded[key] = module
        return module


def position_loop(native: bool | None = None) -> PositionLoop:
    """One tick of the actuators' position loops (`position_loop.PositionLoop`): the compiled one (`_native.c`),
    else the Python loop, which does the same arithmetic to the bit.

    :param native: True or False to choose; None (default): the compiled one when `enabled()` and it loads
    """
    module = load() if (enabled() if native is None else native) else None
    compiled: PositionLoop | None = None if module is None else module.position_loop
    return python_loop if compiled is None else compiled


def target_taker(actuators: Any, have: list[bool], targets: list[float], first_id: int, rad: float,
                 native: bool | None = None) -> Callable[[Any, can.Message], bool] | None:
    """The compiled `take(bus, msg)` for the 0x14 frames of a period that only set a target (see `_native.c`:
    KinovaSimBus._answer's first branch for them, on the bus's `have` and `_missing` and the `mode` of the arm's
    `actuators`), or None: `_answer` takes them all.

    :param native: True or False to choose; None (default): the compiled one when `enabled()` and it loads
    """
    module = load() if (enabled() if native is None else native) else None
    return None if module is None else module.TargetTaker(actuators, have, targets, first_id, rad).take


def value_frames(command: P.Command, addresses: Sequence[tuple[int, int]], scales: tuple[float, float, float],
                 native: bool | None = None) -> ValueFrames:
    """A function (timestamp, a, b, c) -> one CAN FD frame of `command` per (src, dst) of `addresses`, frame i with
    the words (0.0, a[i] * scales[0], b[i] * scales[1], c[i] * scales[2]); a, b, c float64 (6,) arrays.

    :param native: True or False to choose; None (default): the compiled path when `enabled()` and it loads
    """
    if native is None:
        native = enabled()
    module = load() if native and P.SLOTS_KNOWN else None
    if module is not None:
        ids = tuple(P.make_id(command, src, dst) for src, dst in addresses)
        built: ValueFrames = module.ValueFrames(can.Message, ids, scales)
        return built
    frames = P.fast_frames(command, addresses)
    zeros = [0.0] * len(addresses)
    sa, sb, sc = scales

    def python(timestamp: float, a: Any, b: Any, c: Any) -> list[can.Message]:
        # x 1.0 is exact: the torque column is taken as it is
        return frames(zeros, (a * sa).tolist(), (b * sb).tolist(), c.tolist() if sc == 1.0 else (c * sc).tolist(),
                      timestamp)

    return python
