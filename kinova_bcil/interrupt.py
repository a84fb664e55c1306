"""SIGTERM and SIGHUP end a run as Ctrl-C does, in the main process and in its worker processes, and no worker
outlives the process that started it.

Main process: within `signals_as_interrupts`, the signal raises `Terminated` (a KeyboardInterrupt) in the main
thread, so every `finally` that stops an arm or closes a file runs. Workers (`WorkerPool`): Ctrl-C is left to the
parent, which ends them; SIGTERM or SIGHUP unwinds the job a worker runs (its files closed), then the worker exits;
and a worker gets SIGTERM when its parent dies, however it dies (SIGKILL included). Child processes start with
these signals blocked (`quiet_start`) until their handlers are set (`started`), so that none dies mid-import.
"""

from __future__ import annotations

import contextlib
import ctypes
import multiprocessing as mp
import os
import signal
import sys
import threading
import time
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import Future, ProcessPoolExecutor
from multiprocessing.process import BaseProcess
from types import FrameType
from typing import Any, NoReturn, TypeVar

T = TypeVar("T")

# the signals that ask a run to end (SIGHUP: the terminal closed; POSIX only)
STOP_SIGNALS: tuple[signal.Signals, ...] = tuple(getattr(signal, n) for n in ("SIGTERM", "SIGHUP")
                                                 if hasattr(signal, n))
STOP_GRACE = 2.0  # s a worker gets to unwind its job (close its files) before it is killed
WATCH_PERIOD = 0.5  # s between two looks at the parent, where prctl(PR_SET_PDEATHSIG) does not exist
_PR_SET_PDEATHSIG = 1  # linux/prctl.h


class Terminated(KeyboardInterrupt):
    """SIGTERM or SIGHUP, raised in the main thread so that every `finally` that stops an arm runs, as for Ctrl-C."""

    def __init__(self, signum: int) -> None:
        super().__init__(signum)
        self.signum = signum


def stop_line(signum: int, arms: bool) -> str:
    """The one line a command ends with on SIGTERM or SIGHUP (its exit code is 128 + signum)."""
    return f"{signal.Signals(signum).name}: {'arms stopped' if arms else 'stopped'}, files closed"


def _absorb(signum: int, frame: FrameType | None) -> None:
    """A stop signal after the first: it must not cut short the stop the first one started."""


def _ignore_stop_signals() -> None:
    # a Python handler, not SIG_IGN: a second signal already pending would otherwise be reported on stderr
    # ("Signal 15 ignored due to race condition") when a terminal's SIGHUP and the parent's SIGTERM meet
    for s in STOP_SIGNALS:
        signal.signal(s, _absorb)


def _raise_terminated(signum: int, frame: FrameType | None) -> None:
    _ignore_stop_signals()
    raise Terminated(signum)


@contextlib.contextmanager
def signals_as_interrupts() -> Iterator[None]:
    """Within: SIGTERM and SIGHUP raise Terminated in the main thread (nested uses are one).

    A signal already ignored stays ignored: `nohup` keeps a run going after its terminal closes. Outside the main
    thread (a test runner's worker) nothing changes: only the main thread may set handlers.
    """
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    old = {s: signal.getsignal(s) for s in STOP_SIGNALS}
    mine = [s for s, h in old.items() if h not in (signal.SIG_IGN, _raise_terminated, _absorb)]
    for s in mine:
        signal.signal(s, _raise_terminated)
    try:
        yield
    finally:
        for s in mine:
            h = old[s]
            signal.signal(s, h if h is not None else signal.SIG_DFL)  # None: a handler set outside Python


# ---- child processes --------------------------------------------------------------------------------------------

def start_resource_tracker() -> None:
    """Start multiprocessing's resource tracker (if not running) with SIGHUP blocked, a mask it keeps: it already
    ignores SIGINT and SIGTERM, and so also outlives a terminal's hangup to unlink what the workers leave.

    Call before the first spawn context object that needs it (a Queue, a Lock, a pool): one already running
    would die of the hangup, and the next use would relaunch it with warnings and tracebacks on stderr.
    """
    from multiprocessing import resource_tracker

    hup = getattr(signal, "SIGHUP", None)
    if hup is None or not hasattr(signal, "pthread_sigmask"):
        resource_tracker.ensure_running()
        return
    old = signal.pthread_sigmask(signal.SIG_BLOCK, {hup})  # blocked, not ignored: a hangup now is delivered after
    try:
        resource_tracker.ensure_running()
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, old)


# what a process started under quiet_start has blocked until it has set its own handling (`started`)
_START_SIGNALS: frozenset[int] = frozenset({signal.SIGINT, *STOP_SIGNALS})


@contextlib.contextmanager
def quiet_start() -> Iterator[None]:
    """Processes started within inherit SIGINT, SIGTERM and SIGHUP blocked until they set their own handling
    (`started`): a signal during their start-up (a terminal's Ctrl-C or hangup reaches the whole group, and a
    pool stops its workers with SIGTERM) then waits for it instead of killing them mid-import, where a helper
    they started (glfw's version probe, which `import mujoco` runs) would print a traceback on finding its pipe
    closed. This thread gets its own signals when the block ends."""
    if not hasattr(signal, "pthread_sigmask"):
        yield
        return
    start_resource_tracker()  # a spawn starts it if not running, and unblocks SIGINT and SIGTERM on the way (3.11)
    old = signal.pthread_sigmask(signal.SIG_BLOCK, _START_SIGNALS)
    try:
        yield
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, old)


def started(ignore: Iterable[int] = ()) -> None:
    """In a process started under `quiet_start`, once its handlers are set: ignore the signals `ignore`, then
    unblock the start-up signals (one pending since the start is handled now, or dropped if ignored)."""
    for s in ignore:
        signal.signal(s, signal.SIG_IGN)
    if hasattr(signal, "pthread_sigmask"):
        signal.pthread_sigmask(signal.SIG_UNBLOCK, _START_SIGNALS)


_job_running = False  # in a worker: whether a job is on its stack (a stop signal then unwinds it)


def _children(pid: int | None = None) -> list[int]:
    """The child processes of `pid` (None: this process), from /proc (Linux); elsewhere none are known."""
    me, out = os.getpid() if pid is None else pid, []
    try:
        names = os.listdir("/proc")
    except OSError:
        return []
    for name in names:
        if not name.isdigit():
            continue
        try:
            with open(f"/proc/{name}/stat", "rb") as f:
                ppid = int(f.read().rsplit(b")", 1)[1].split()[1])
        except (OSError, IndexError, ValueError):
            continue
        if ppid == me:
            out.append(int(name))
    return out


def end_stragglers() -> None:
    """SIGTERM the child processes still running as a stopped run ends: a library's helper cut off mid-way (glfw's
    version probe, which `import mujoco` starts) would otherwise print a traceback after the command's last line.
    The resource tracker is spared: it unlinks what the run left, then ends by itself."""
    from multiprocessing import resource_tracker

    spare = getattr(resource_tracker._resource_tracker, "_pid", None)
    for pid in _children():
        if pid != spare:
            with contextlib.suppress(OSError):
                os.kill(pid, signal.SIGTERM)


def _exit_now(code: int) -> NoReturn:
    """End this worker without returning into the pool's loop, which would wait for its next job."""
    end_stragglers()
    for f in (sys.stdout, sys.stderr):
        with contextlib.suppress(Exception):
            f.flush()
    os._exit(code)


def _stop_worker(signum: int, frame: FrameType | None) -> None:
    _ignore_stop_signals()
    if _job_running:
        raise Terminated(signum)
    _exit_now(128 + signum)  # between jobs: nothing to close


def _run_job(fn: Callable[..., T], *args: Any, **kwargs: Any) -> T:
    global _job_running
    try:
        _job_running = True
        return fn(*args, **kwargs)
    except Terminated as e:  # the job's `finally`s have run: its files are closed
        _exit_now(128 + e.signum)
    finally:
        _job_running = False


def _set_pdeathsig(sig: int) -> bool:
    """prctl(PR_SET_PDEATHSIG): the kernel sends `sig` to this process when its parent ends (Linux)."""
    if not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        return int(libc.prctl(_PR_SET_PDEATHSIG, sig, 0, 0, 0)) == 0
    except (OSError, AttributeError):
        return False


def _watch_parent(parent: int) -> None:
    while os.getppid() == parent:  # an orphan is adopted: its parent's pid changes
        time.sleep(WATCH_PERIOD)
    os.kill(os.getpid(), signal.SIGTERM)  # handled in the main thread, as the kernel's signal would be


def die_with_parent(parent: int) -> None:
    """SIGTERM to this process when `parent`, the pid of the process that started it, ends in any way.

    prctl's signal comes when the parent *thread* that started this process ends: the pools here are started
    and driven from the main thread, which lives as long as the process.
    """
    if not _set_pdeathsig(signal.SIGTERM):
        threading.Thread(target=_watch_parent, args=(parent,), name="bcil-parent-watch", daemon=True).start()
    if os.getppid() != parent:  # it ended before the watch was set
        os.kill(os.getpid(), signal.SIGTERM)


def _worker_init(parent: int, init: Callable[..., None] | None, args: tuple[Any, ...]) -> None:
    for s in STOP_SIGNALS:
        if signal.getsignal(s) is not signal.SIG_IGN:  # inherited from a `nohup` parent: stays so
            signal.signal(s, _stop_worker)
    die_with_parent(parent)
    started(ignore=[signal.SIGINT])  # a terminal's Ctrl-C reaches the whole process group: the parent ends us
    if init is not None:
        init(*args)


def end_processes(procs: Iterable[BaseProcess], grace: float = STOP_GRACE) -> None:
    """SIGTERM each live process; after `grace` s, SIGKILL those still alive with every process below them; wait
    for them all."""
    live = [p for p in procs if p.is_alive()]
    for p in live:
        p.terminate()
    deadline = time.monotonic() + grace
    for p in live:
        p.join(max(0.0, deadline - time.monotonic()))
    for p in live:
        if p.is_alive() and p.pid is not None:
            _kill_tree(p.pid)
            p.join()


def _kill_tree(pid: int) -> None:
    """SIGKILL a process and every process below it, each frozen first (SIGSTOP) so that none starts another."""
    stop = getattr(signal, "SIGSTOP", signal.SIGTERM)
    tree, todo = [], [pid]
    while todo:
        q = todo.pop()
        with contextlib.suppress(OSError):
            os.kill(q, stop)
        tree.append(q)
        todo += _children(q)
    for q in reversed(tree):
        with contextlib.suppress(OSError):
            os.kill(q, signal.SIGKILL)


class WorkerPool(ProcessPoolExecutor):
    """A process pool whose workers never outlive this process.

    The workers are spawned (each simulator process starts with a fresh registry and no inherited locks). SIGTERM
    or SIGHUP unwinds a worker's job and ends it; it gets SIGTERM if this process dies. Leaving the pool's `with`
    block on an exception (a failed job, Ctrl-C, SIGTERM) ends the workers at once (`stop`) instead of waiting for
    their jobs, which could take minutes (a training).

    :param initializer: called as initializer(*initargs) in each worker once it is set up
    """

    def __init__(self, workers: int, initializer: Callable[..., None] | None = None,
                 initargs: tuple[Any, ...] = ()) -> None:
        start_resource_tracker()
        super().__init__(workers, mp_context=mp.get_context("spawn"), initializer=_worker_init,
                         initargs=(os.getpid(), initializer, tuple(initargs)))

    def submit(self, fn: Callable[..., T], /, *args: Any, **kwargs: Any) -> Future[T]:
        with quiet_start():  # a submit may start a worker
            return super().submit(_run_job, fn, *args, **kwargs)

    def stop(self, grace: float = STOP_GRACE) -> None:
        """Cancel the jobs not started, end the workers (`end_processes`) and the pool's manager thread."""
        # the executor has no public call for its processes before Python 3.14 (terminate_workers)
        procs = list((getattr(self, "_processes", None) or {}).values())
        manager = getattr(self, "_executor_manager_thread", None)
        self.shutdown(wait=False, cancel_futures=True)
        end_processes(procs, grace)
        if manager is not None:
            manager.join(grace)  # it sees its processes gone and ends

    def __exit__(self, exc_type: Any, exc_val: Any, exc_tb: Any) -> None:
        if exc_type is None:
            self.shutdown(wait=True)
        else:
            self.stop()
