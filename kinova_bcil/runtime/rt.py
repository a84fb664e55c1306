"""Real-time settings of the control thread: SCHED_FIFO, a pinned core, locked memory and the GC out of the loop.

Only the thread that runs the loop gets the real-time policy, set from inside it when the run starts: the other
threads (the recorder's relay, the live view) were started before, at normal priority, and stay there, so none of
them contends at real-time priority for a core or the GIL. The policy carries SCHED_RESET_ON_FORK, so a thread or
process started from the loop does not inherit it. The kernel's real-time throttle (`sched_rt_runtime_us`, 95 % of
each second by default) rules out spinning under SCHED_FIFO: the clock then sleeps to the deadline
(runtime/clock.py). Every setting is a request: a refusal (no CAP_SYS_NICE, RLIMIT_RTPRIO 0, a locked-memory limit)
is one line, and the run goes on at normal priority unless the settings are `required`.
"""

from __future__ import annotations

import contextlib
import contextvars
import ctypes
import ctypes.util
import gc
import os
import sys
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field

from kinova_bcil.errors import BcilError

DEFAULT_PRIORITY = 50  # SCHED_FIFO priority: ros2_control's default, level with the kernel's threaded interrupts
MAX_PRIORITY = 99
_RESET_ON_FORK = getattr(os, "SCHED_RESET_ON_FORK", 0x40000000)
_RT_POLICIES = frozenset(p for p in (getattr(os, "SCHED_FIFO", None), getattr(os, "SCHED_RR", None)) if p is not None)
_MCL_CURRENT, _MCL_FUTURE = 1, 2
_CAP_IPC_LOCK = 14


class RealtimeError(BcilError):
    """A real-time setting was refused and the settings are required, or a setting is invalid (a core not ours)."""


@dataclass(frozen=True, slots=True)
class RtSettings:
    """What the control thread asks for in a real-time run. The default asks for nothing (plain wall-clock pacing).

    :param priority: SCHED_FIFO priority of the control thread, 1-99; 0 keeps normal scheduling.
    :param cpu: the core the control thread is pinned to; None leaves it free to move.
    :param lock_memory: mlockall the process (once, for its life): no page fault or swap-in inside a cycle.
    :param gc_out_of_loop: freeze the heap and disable the automatic collector for the run; the runner collects the
        young generation in a cycle's slack instead.
    :param required: a refused setting is a RealtimeError before the run starts, not one line and a normal run.
    """

    priority: int = 0
    cpu: int | None = None
    lock_memory: bool = False
    gc_out_of_loop: bool = False
    required: bool = False

    @classmethod
    def full(cls, priority: int = DEFAULT_PRIORITY, cpu: int | None = None, required: bool = False) -> RtSettings:
        """Every setting on: what `--realtime` asks for."""
        return cls(priority, cpu, True, True, required)

    @property
    def any(self) -> bool:
        return bool(self.priority or self.cpu is not None or self.lock_memory or self.gc_out_of_loop)


_current: contextvars.ContextVar[RtSettings | None] = contextvars.ContextVar("bcil_rt_settings", default=None)


_said: set[str] = set()  # refusal lines already said in this `using` scope: a record's episodes say it once


def current() -> RtSettings:
    """The settings a real-time Runner takes when it is given none: `using`'s, else none at all."""
    return _current.get() or RtSettings()


@contextlib.contextmanager
def using(settings: RtSettings) -> Iterator[None]:
    """Within the block, real-time Runners in this thread apply `settings` (the CLI wraps a command in it)."""
    token = _current.set(settings)
    _said.clear()
    try:
        yield
    finally:
        _current.reset(token)


def check_cpu(cpu: int) -> int:
    """`cpu` if this process may run on it, else RealtimeError naming the cores it may use."""
    if not hasattr(os, "sched_setaffinity"):
        raise RealtimeError(f"--cpu {cpu}: pinning the control thread to a core is Linux-only here")
    allowed = sorted(os.sched_getaffinity(0))
    if cpu not in allowed:
        raise RealtimeError(f"--cpu {cpu}: this process may run on cores {_ranges(allowed)} only; pick one of them")
    return cpu


def _ranges(cores: list[int]) -> str:
    out: list[str] = []
    for c in cores:
        if out and out[-1].split("-")[-1] == str(c - 1):
            out[-1] = f"{out[-1].split('-')[0]}-{c}"
        else:
            out.append(str(c))
    return ",".join(out)


def preflight(settings: RtSettings) -> None:
    """For `required` settings, before any arm is connected: RealtimeError (one line) when a setting would be
    refused. Memory is locked now (it stays locked for the process's life); SCHED_FIFO is tried on a thread of its
    own that then ends, so the caller's policy is untouched."""
    if not settings.required:
        return
    refused: list[str] = []
    if settings.cpu is not None:
        check_cpu(settings.cpu)
    if settings.lock_memory and (why := lock_memory()) is not None:
        refused.append(why)
    if settings.priority:
        import threading

        errors: list[str] = []

        def probe() -> None:
            try:
                os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(settings.priority))
            except OSError as e:
                errors.append(_fifo_refusal(settings.priority, e))

        t = threading.Thread(target=probe, name="bcil-rt-probe")
        t.start()
        t.join()
        refused.extend(errors)
    if refused:
        raise RealtimeError(_required_line(refused))


def _fifo_refusal(priority: int, e: OSError) -> str:
    return (f"SCHED_FIFO {priority} refused ({e.strerror}; it needs CAP_SYS_NICE or an RLIMIT_RTPRIO of {priority}: "
            f"ulimit -r {priority})")


def _required_line(refused: list[str]) -> str:
    return "real-time: " + "; ".join(refused) + "; --require-rt: the run does not start"


_libc: ctypes.CDLL | None = None
_memory_locked = False


def libc() -> ctypes.CDLL:
    global _libc
    if _libc is None:
        _libc = ctypes.CDLL(ctypes.util.find_library("c") or None, use_errno=True)
    return _libc


def _may_lock_unlimited() -> bool:
    """True when future allocations cannot hit the locked-memory limit (unlimited, or CAP_IPC_LOCK)."""
    import resource  # Unix-only: imported here, not by everything that imports the runner

    if resource.getrlimit(resource.RLIMIT_MEMLOCK)[0] == resource.RLIM_INFINITY:
        return True
    try:
        with open("/proc/self/status") as f:
            caps = next(line for line in f if line.startswith("CapEff:"))
        return bool(int(caps.split()[1], 16) >> _CAP_IPC_LOCK & 1)
    except (OSError, StopIteration, ValueError):
        return False


def lock_memory() -> str | None:
    """mlockall for the process's life (idempotent). None when locked, else why not (one line's text).

    MCL_FUTURE (every later allocation locked too) only when no limit can make a later allocation fail inside the
    loop; under a finite RLIMIT_MEMLOCK the memory mapped now is locked and later growth is not."""
    global _memory_locked
    if _memory_locked:
        return None
    if not sys.platform.startswith("linux"):
        return "memory locking is Linux-only here"
    flags = _MCL_CURRENT | (_MCL_FUTURE if _may_lock_unlimited() else 0)
    if libc().mlockall(flags) != 0:
        import resource

        err = ctypes.get_errno()
        limit = resource.getrlimit(resource.RLIMIT_MEMLOCK)[0]
        shown = "unlimited" if limit == resource.RLIM_INFINITY else f"{limit / 2**20:.0f} MiB"
        return f"mlockall refused ({os.strerror(err)}; locked-memory limit {shown}, raise it: ulimit -l unlimited)"
    _memory_locked = True
    return None


def _policy(tid: int) -> int | None:
    try:
        return os.sched_getscheduler(tid) & ~_RESET_ON_FORK
    except (OSError, AttributeError):  # the thread ended meanwhile, or no sched_getscheduler here (macOS)
        return None


def demote_other_threads() -> int:
    """Set every other thread of this process that has a real-time policy (inherited from `chrt`) to normal
    scheduling, so that none contends with the control thread at its priority; returns how many were."""
    me = _native_id()
    n = 0
    with contextlib.suppress(OSError):
        for name in os.listdir("/proc/self/task"):
            tid = int(name)
            if tid != me and _policy(tid) in _RT_POLICIES:
                with contextlib.suppress(OSError):
                    os.sched_setscheduler(tid, os.SCHED_OTHER, os.sched_param(0))
                    n += 1
    return n


def normal_priority() -> bool:
    """Set the calling thread to normal scheduling if it has a real-time policy (inherited from `chrt`); returns
    whether it had one. For the threads and processes that must never compete with the control thread."""
    if _policy(0) not in _RT_POLICIES:
        return False
    with contextlib.suppress(OSError):
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    return True


def _native_id() -> int:
    import threading

    return threading.get_native_id()


@dataclass
class Applied:
    """What a ControlThread obtained, for the run's one-line report and the clock's choice of pacer."""

    fifo: bool = False  # the control thread runs under SCHED_FIFO: the clock sleeps instead of spinning
    priority: int = 0
    cpu: int | None = None
    memory_locked: bool = False
    gc_out: bool = False
    demoted: int = 0
    refused: list[str] = field(default_factory=list)

    def line(self) -> str:
        parts = [f"SCHED_FIFO {self.priority}" if self.fifo else "normal scheduling"]
        if self.cpu is not None:
            parts.append(f"core {self.cpu}")
        if self.memory_locked:
            parts.append("memory locked")
        if self.gc_out:
            parts.append("gc out of the loop")
        if self.demoted:
            parts.append(f"{self.demoted} inherited real-time thread(s) set to normal")
        return "real-time: control thread " + ", ".join(parts)


class ControlThread:
    """Applies RtSettings to the calling thread for a `with` block and restores its policy, core and the GC after.

    Enter it from the control thread, after the other threads have started. The refusals are passed to `emit` as
    one line (then the run goes on at normal priority), or raised as one RealtimeError when `required`.
    """

    def __init__(self, settings: RtSettings, emit: Callable[[str], None] | None = None) -> None:
        self.settings = settings
        self.emit = emit or (lambda text: print(text, file=sys.stderr))
        self.applied = Applied()
        self._old_policy: tuple[int, os.sched_param] | None = None
        self._old_cpus: set[int] | None = None
        self._gc_was_enabled = False
        self._gc_frozen = False

    def _refuse(self, text: str) -> None:
        self.applied.refused.append(text)

    def _report_refusals(self) -> None:
        """All refusals in one line: raised when the settings are required, else said once per `using` scope."""
        refused = self.applied.refused
        if not refused:
            return
        if self.settings.required:
            raise RealtimeError(_required_line(refused))
        line = "real-time: " + "; ".join(refused) + "; the run goes on without"
        if line not in _said:
            _said.add(line)
            self.emit(line)

    def __enter__(self) -> Applied:
        s, a = self.settings, self.applied
        try:
            if s.cpu is not None:
                check_cpu(s.cpu)
            if s.lock_memory:
                why = lock_memory()
                a.memory_locked = why is None
                if why is not None:
                    self._refuse(why)
            if s.priority:
                self._set_fifo(s.priority)
            if s.cpu is not None:
                self._old_cpus = os.sched_getaffinity(0)
                os.sched_setaffinity(0, {s.cpu})  # pid 0: the calling thread only, on Linux
                a.cpu = s.cpu
            if s.gc_out_of_loop:
                self._gc_was_enabled = gc.isenabled()
                gc.collect()  # the full collection now, outside any deadline
                gc.freeze()  # what exists now is never scanned again during the run
                gc.disable()
                self._gc_frozen = a.gc_out = True
            self._report_refusals()
        except BaseException:
            self._restore()
            raise
        return a

    def _set_fifo(self, priority: int) -> None:
        a = self.applied
        if not hasattr(os, "sched_setscheduler"):
            self._refuse("SCHED_FIFO is not available on this system")
            return
        if not 1 <= priority <= MAX_PRIORITY:
            raise RealtimeError(f"real-time priority {priority}: give 1 to {MAX_PRIORITY} (0: normal scheduling)")
        self._old_policy = (os.sched_getscheduler(0), os.sched_getparam(0))
        a.demoted = demote_other_threads()
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO | _RESET_ON_FORK, os.sched_param(priority))
        except OSError as e:
            self._old_policy = None
            self._refuse(_fifo_refusal(priority, e))
            return
        a.fifo, a.priority = True, priority

    def _restore(self) -> None:
        if self._gc_frozen:
            gc.unfreeze()
            if self._gc_was_enabled:
                gc.enable()
            self._gc_frozen = False
        if self._old_cpus is not None:
            with contextlib.suppress(OSError):
                os.sched_setaffinity(0, self._old_cpus)
            self._old_cpus = None
        if self._old_policy is not None:
            with contextlib.suppress(OSError):  # back to what the thread had (SCHED_OTHER, or chrt's policy)
                os.sched_setscheduler(0, self._old_policy[0], self._old_policy[1])
            self._old_policy = None

    def __exit__(self, *exc: object) -> None:
        self._restore()
