"""The model folder a training writes: its name checked, its lock held, an occupied one refused, and --force's
new model staged inside it until complete, then swapped in for the earlier model's files (OWN_FILES, epoch_*.pt).
"""

from __future__ import annotations

import contextlib
import errno
import fcntl
import os
import shutil
import signal
import tempfile
import threading
from collections.abc import Iterator
from pathlib import Path

from kinova_bcil.errors import LearningError
from kinova_bcil.interrupt import STOP_SIGNALS

OWN_FILES = ("best.pt", "last.pt", "metrics.csv", "tb")
OWN_PATTERNS = (*OWN_FILES, "epoch_*.pt")  # every name a training writes in its model folder
STAGING = ".training-"  # a --force training's folder inside the model folder until the new model is complete
REPLACED = ".replaced-"  # the earlier model's files for the moment of the swap


def model_folder_error(out_dir: Path | str) -> str | None:
    """Why `out_dir` cannot be a model folder, checked without creating anything."""
    if isinstance(out_dir, str) and not out_dir.strip():
        return "--out is empty: name a model folder"
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        return f"--out {out}: exists and is not a folder"
    return None


def occupied_error(out: Path, resume: bool, force: bool) -> str | None:
    """Why training into `out` would replace another model (None: it would not, or resume/force allow it)."""
    others = sorted(p.name for p in out.iterdir() if not p.name.startswith(".")) if out.is_dir() else []
    if not others or resume or force:
        return None
    return (f"{out} is not empty ({', '.join(others[:3])}{', ...' if len(others) > 3 else ''}): "
            "--resume continues its training, --force replaces its model, or choose another --out")


def _own(name: str) -> bool:
    """Whether a name in a model folder is a training's own file (what --force replaces)."""
    return name in OWN_FILES or (name.startswith("epoch_") and name.endswith(".pt"))


def holds_model(out: Path) -> bool:
    """Whether `out` holds a training's files: those a --force training replaces only once it is complete."""
    return out.is_dir() and any(_own(p.name) for p in out.iterdir())


@contextlib.contextmanager
def model_folder(out: Path, resume: bool, force: bool) -> Iterator[Path]:
    """Create `out` (with parents), hold its lock for the block, refuse a folder that holds another model, and
    yield the folder the training writes into.

    That is `out` itself, except with force (not resume) over a model already there: then a hidden folder inside
    it, whose files replace the model's own (OWN_FILES, epoch_*.pt) only when the block ends without an error. A
    training interrupted or failed leaves the earlier model as it was; files of other names are never touched.

    The lock is an flock on the folder itself (no lock file): a second training into the same folder is refused
    while the first runs, and the lock goes with the process however it ends.

    :raises LearningError: the folder cannot be created or locked, or it is occupied (without resume or force)
    """
    try:
        out.mkdir(parents=True, exist_ok=True)
        fd = os.open(out, os.O_RDONLY | os.O_DIRECTORY)
    except OSError as e:
        raise LearningError(f"cannot create model folder {out}: {e.strerror or e}") from None
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as e:
            if e.errno in (errno.EAGAIN, errno.EACCES):
                raise LearningError(f"{out}: another training is writing to this folder; wait for it or "
                                    "choose another --out") from None
            raise LearningError(f"{out}: cannot lock the folder: {e.strerror or e}") from None
        if (why := occupied_error(out, resume, force)) is not None:  # again, now that the folder is ours
            raise LearningError(why)
        for stale in [*out.glob(f"{STAGING}*"), *out.glob(f"{REPLACED}*")]:  # a killed run's; the lock is ours
            shutil.rmtree(stale, ignore_errors=True)
        if resume or not force or not holds_model(out):
            yield out
            return
        try:
            stage = Path(tempfile.mkdtemp(prefix=STAGING, dir=out))
        except OSError as e:
            raise LearningError(f"cannot write in model folder {out}: {e.strerror or e}") from None
        try:
            yield stage
            _swap(out, stage)
        finally:
            shutil.rmtree(stage, ignore_errors=True)
    finally:
        os.close(fd)


def _swap(out: Path, stage: Path) -> None:
    """The complete new model of `stage` in place of the model in `out`: the old files moved aside, the new ones
    in, the old deleted. A Ctrl-C waits for the renames (microseconds): between two it would leave half of each."""
    try:
        trash = Path(tempfile.mkdtemp(prefix=REPLACED, dir=out))
        with _interrupts_deferred():
            for p in out.iterdir():
                if _own(p.name):
                    os.replace(p, trash / p.name)
            for p in stage.iterdir():
                os.replace(p, out / p.name)
    except OSError as e:
        raise LearningError(f"{out}: cannot put the new model in place: {e.strerror or e}") from None
    shutil.rmtree(trash, ignore_errors=True)


@contextlib.contextmanager
def _interrupts_deferred() -> Iterator[None]:
    """Hold Ctrl-C, SIGTERM and SIGHUP back for the block (the renames that swap a model in: cut between two, the
    folder would hold half of each model), then act on the first as the handler before would have."""
    if threading.current_thread() is not threading.main_thread():
        yield  # not ours to change: another thread's
        return
    # a handler Python did not install (None) cannot be restored: leave that signal alone
    wanted = [s for s in (signal.SIGINT, *STOP_SIGNALS) if signal.getsignal(s) is not None]
    got: list[int] = []
    before = {s: signal.signal(s, lambda signum, _frame: got.append(signum)) for s in wanted}
    try:
        yield
    finally:
        for s, handler in before.items():
            signal.signal(s, handler)
        if got:
            signum = got[0]
            handler = before[signal.Signals(signum)]
            if callable(handler):
                handler(signum, None)
            elif handler == signal.SIG_DFL:
                if signum == signal.SIGINT:
                    raise KeyboardInterrupt
                os.kill(os.getpid(), signum)  # the default action (the process ends), now that the swap is whole
