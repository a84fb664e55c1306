"""Fault injection for subprocess tests: a disk that another process fills while one HDF5 file is being written.

Put this folder first on PYTHONPATH and set BCIL_FAULT_DISK=PATH:FREE:FILL_AT:LEFT (bytes). Every process of the run
(the CLI and the recorder's writer process, which inherits the environment) then sees PATH's disk as holding FREE
bytes of free space, less what PATH itself holds; once PATH passes FILL_AT bytes, another process takes all but
LEFT bytes of what is free. shutil.disk_usage reports that free space, and PATH, when h5py opens it for writing, is
written through a file object whose writes fail with ENOSPC ("No space left on device") once they would need more
than is free, as write(2) on a full disk does. Nothing past that reaches the disk; everything before it does.

BCIL_FAULT_STALL=MODULE:FUNCTION:MARKER stands in for a long input (a large dataset): the first call of that function
creates the file MARKER, then waits STALL_SECONDS before it runs, so that a test can signal a command mid-way.
"""

from __future__ import annotations

import errno
import io
import os
import shutil
import sys

_SPEC = os.environ.get("BCIL_FAULT_DISK")


if _SPEC:
    import h5py

    _path, _free0, _fill_at, _left = _SPEC.rsplit(":", 3)
    _target = os.path.realpath(_path)
    FREE0, FILL_AT, LEFT = int(_free0), int(_fill_at), int(_left)
    _state = {"filled": False}

    def _size() -> int:
        try:
            return os.path.getsize(_target)
        except OSError:
            return 0

    def free_bytes(size: int) -> int:
        """Free space of the simulated disk when PATH holds `size` bytes."""
        if size > FILL_AT:
            _state["filled"] = True
        if _state["filled"]:
            return max(0, min(FREE0 - size, LEFT - max(0, size - FILL_AT)))
        return FREE0 - size

    class QuotaFile(io.FileIO):
        """PATH: a write, or an extension, that needs more than the free space raises ENOSPC."""

        def _need(self, end: int) -> None:
            grow = end - max(_size(), self.tell() if end < 0 else 0)
            if grow > 0 and grow > free_bytes(_size()):
                raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

        def write(self, b: bytes) -> int:  # type: ignore[override]
            self._need(self.tell() + len(memoryview(b)))
            return super().write(b)

        def truncate(self, size: int | None = None) -> int:
            if size is not None:
                self._need(size)
            return super().truncate(size)

    _orig_file = h5py.File
    _orig_usage = shutil.disk_usage

    def _file(name: object, mode: str = "r", *args: object, **kwargs: object) -> object:
        if isinstance(name, str | os.PathLike) and mode in ("w", "w-", "x", "r+", "a"):
            p = os.path.realpath(os.fspath(name))  # type: ignore[arg-type]
            if p == _target:
                if mode in ("w-", "x") and os.path.exists(p):
                    raise FileExistsError(errno.EEXIST, "file exists", p)
                fobj = QuotaFile(p, "r+" if os.path.exists(p) else "w+")
                return _orig_file(fobj, "r+" if mode in ("r+", "a") else "w", *args, **kwargs)
        return _orig_file(name, mode, *args, **kwargs)

    def _usage(path: str | os.PathLike[str]) -> object:
        real = _orig_usage(path)
        if os.path.realpath(os.fspath(path)) == os.path.dirname(_target):
            return type(real)(real.total, real.total - free_bytes(_size()), free_bytes(_size()))
        return real

    def _quiet(u: object) -> None:
        # h5py's file-object driver reports a failed write once more from a destructor; sec2 (a real file) does not
        exc = getattr(u, "exc_value", None)
        if not (isinstance(exc, OSError) and exc.errno == errno.ENOSPC):
            sys.__unraisablehook__(u)  # type: ignore[arg-type]

    h5py.File = _file  # type: ignore[misc,assignment]
    shutil.disk_usage = _usage  # type: ignore[assignment]
    sys.unraisablehook = _quiet  # type: ignore[assignment]


_STALL = os.environ.get("BCIL_FAULT_STALL")
STALL_SECONDS = 60.0

if _STALL:
    import functools
    import importlib.abc
    import importlib.machinery
    import pathlib
    import time
    import types
    from collections.abc import Sequence
    from typing import Any

    _mod_name, _fn_name, _marker = _STALL.split(":", 2)

    def _stall(module: types.ModuleType) -> None:
        orig = getattr(module, _fn_name)

        @functools.wraps(orig)
        def stalled(*a: Any, **k: Any) -> Any:
            marker = pathlib.Path(_marker)
            if not marker.exists():
                marker.touch()
                time.sleep(STALL_SECONDS)
            return orig(*a, **k)

        setattr(module, _fn_name, stalled)

    class _StallOnImport(importlib.abc.MetaPathFinder):
        """Patches the module when the run imports it, never before: every Python process started with this
        environment runs this file (a helper `import mujoco` starts among them), and importing the module here
        would start that helper again in each."""

        def find_spec(self, name: str, path: Sequence[str] | None, target: types.ModuleType | None = None
                      ) -> importlib.machinery.ModuleSpec | None:
            if name != _mod_name:
                return None
            spec = importlib.machinery.PathFinder.find_spec(name, path)
            if spec is None or spec.loader is None:
                return None
            run = spec.loader.exec_module  # type: ignore[union-attr]

            def exec_module(module: types.ModuleType) -> None:
                run(module)
                _stall(module)

            spec.loader.exec_module = exec_module  # type: ignore[method-assign,union-attr]
            return spec

    sys.meta_path.insert(0, _StallOnImport())
