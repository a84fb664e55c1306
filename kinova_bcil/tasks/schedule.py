"""Chains of independent jobs on a local process pool or a Ray cluster, the longest remaining work first.

A chain is a generator: it yields a `Step` (jobs that may run at once), is resumed with their results in job
order, and returns its own result. Chains run side by side with no barrier between them, so one seed's long
training overlaps another seed's closed-loop runs instead of leaving a core idle at the end of a stage. Of the
ready jobs the pool starts the one with the most estimated work after it on its chain (list scheduling by the
critical path), so a chain's first training is not held behind a queue of short runs. Of ready jobs with the same
priority it starts a job of each step in turn (the first job of every step, then the second, ...; steps in the
order they became ready), so no chain's jobs run as one block while another's wait.

A job's own progress lines (its `emit`) reach the caller's `lines` as they are said, from local workers too, each
job's lines before its result; `bcil demo` shows them (one line a recorded episode or a played run) and
`bcil evaluate` passes none, saying one line a finished step.
"""

from __future__ import annotations

import contextlib
import heapq
import itertools
import multiprocessing as mp
import queue
import time
from collections.abc import Callable, Generator, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

from kinova_bcil.errors import BcilError
from kinova_bcil.interrupt import WorkerPool, start_resource_tracker

Emit = Callable[[str], None]
LINE_WAIT = 10  # s a finished job's last progress lines may take to arrive before its result is handed on


@dataclass
class Step:
    """One stage of a chain.

    :param fn: a top-level function (picklable), called as fn(*job) for each job
    :param jobs: the arguments of each job; the chain resumes with [fn(*job) for job in jobs], in this order
    :param what: what the step does, for the progress line ("seed 0: train")
    :param kind: the step's kind, under which its jobs' run times are summed ("train", "play")
    :param cost: estimated seconds of one job on one core (only the order of jobs depends on it)
    :param rest: estimated seconds of the chain's work after this step, on its critical path
    :param stage: the plan's name for the step ("DAgger 1: train"), under which `bcil demo` times it
    """

    fn: Callable[..., Any]
    jobs: Sequence[tuple[Any, ...]]
    what: str
    kind: str
    cost: float = 1.0
    rest: float = 0.0
    stage: str = ""


Chain = Generator[Step, list[Any], Any]


_LOG: Any = None  # a local worker's queue of (token, line) to the parent; None: the job's lines are dropped


def _init_worker(log: Any) -> None:
    global _LOG
    _LOG = log


def _call(fn: Callable[..., Any], job: tuple[Any, ...], emit: Emit | None) -> tuple[float, Any]:
    """fn(*job) (with emit=..., when given) and its own run time (s), which the queue's wait would blur."""
    t0 = time.perf_counter()
    out = fn(*job) if emit is None else fn(*job, emit=emit)
    return time.perf_counter() - t0, out


def _timed(fn: Callable[..., Any], job: tuple[Any, ...], token: int | None = None) -> tuple[float, Any]:
    # in the worker: with a token, the job's lines go to the parent's queue, then a last None to say they are all
    if token is None or _LOG is None:
        return _call(fn, job, None)
    log = _LOG
    try:
        return _call(fn, job, lambda line: log.put((token, line)))
    finally:
        log.put((token, None))  # after the job's lines on the one queue: they all reach the parent first


@dataclass
class _Running:
    chain: Any  # the chain's key
    gen: Chain
    step: Step
    results: list[Any]
    pending: int
    seconds: float = 0.0  # the jobs' run time so far


class Pool:
    """Independent jobs on a local process pool (spawned processes, `workers` at a time) or on a Ray cluster.

    Use as a context manager: the local processes live until it exits, so each pays its imports once; they never
    outlive this process (`interrupt.WorkerPool`).

    :param workers: processes of the local pool (ignored with Ray, which places jobs on the cluster's cores)
    :param ray_address: a Ray cluster's address; None runs locally
    :param here: with one worker, run the jobs in this process instead of spawning one (none to start or import)
    :raises BcilError: when Ray is asked for and not installed
    """

    def __init__(self, workers: int, ray_address: str | None = None, here: bool = False) -> None:
        self.ray: Any = None
        self.workers = workers
        self.here = here and workers == 1 and ray_address is None
        self._ex: WorkerPool | None = None
        self._log: Any = None  # the local workers' queue of progress lines
        self._waiting: dict[int, Emit] = {}  # token -> where its lines go, until its last one (None) comes
        self.work: dict[str, float] = {}  # seconds of job run time by step kind, summed over the jobs
        if ray_address is not None:
            try:
                import ray
            except ImportError:
                raise BcilError("--ray needs Ray: pip install 'kinova-bcil[ray]'") from None
            ray.init(address=ray_address, ignore_reinit_error=True)
            self.ray = ray

    def __enter__(self) -> Pool:
        return self

    def __exit__(self, exc_type: object, *exc: object) -> None:
        if self._ex is None:
            return
        ex, self._ex = self._ex, None
        try:
            if exc_type is None:
                ex.shutdown(wait=True)
            else:  # a job failed or the run was interrupted: a training still running elsewhere would hold the
                ex.stop()  # exit for minutes, so the workers are ended (their jobs unwind, closing their files)
        finally:
            if self._log is not None:
                self._log.close()

    def _executor(self) -> WorkerPool:
        if self._ex is None:
            start_resource_tracker()  # before the queue's locks, which need it
            self._log = mp.get_context("spawn").Queue()
            self._ex = WorkerPool(self.workers, _init_worker, (self._log,))
        return self._ex

    def map(self, fn: Callable[..., Any], jobs: Sequence[tuple[Any, ...]], emit: Emit, what: str,
            kind: str = "", lines: Emit | None = None) -> list[Any]:
        """[fn(*job) for job in jobs], run in parallel; one progress line when they are done.

        :param lines: where the jobs' own progress lines go (each job called with emit=...); None: nowhere"""
        def one() -> Chain:
            return (yield Step(fn, jobs, what, kind or what))

        return list(self.run({what: one()}, emit, lines)[what])

    def run(self, chains: Mapping[Any, Chain], emit: Emit, lines: Emit | None = None) -> dict[Any, Any]:
        """Run the chains side by side; each one's return value, by its key.

        :param emit: takes one progress line per finished step
        :param lines: takes the jobs' own progress lines as they come (each job called with emit=...); None: the
            jobs are called without emit and say nothing
        :raises BcilError: when a local worker process dies (killed, or out of memory)
        """
        from concurrent.futures.process import BrokenProcessPool

        try:
            return self._run(chains, emit, lines)
        except BrokenProcessPool:
            raise BcilError("a worker process died (killed, or out of memory)") from None
        finally:
            self._waiting.clear()

    def _run(self, chains: Mapping[Any, Chain], emit: Emit, lines: Emit | None) -> dict[Any, Any]:
        done: dict[Any, Any] = {}
        ready: list[tuple[float, int, int, int, int]] = []  # (-priority, job index, order, running id, job index)
        running: dict[int, _Running] = {}
        inflight: dict[Any, tuple[int, int]] = {}  # future or Ray reference -> (running id, job index)
        order, ids = itertools.count(), itertools.count()
        t_all = time.perf_counter()

        def advance(key: Any, gen: Chain, value: list[Any] | None) -> None:
            while True:
                try:
                    step = next(gen) if value is None else gen.send(value)
                except StopIteration as stop:
                    done[key] = stop.value
                    return
                if step.jobs:
                    break
                value = []  # a step with nothing to do resumes its chain at once
            rid = next(ids)
            running[rid] = _Running(key, gen, step, [None] * len(step.jobs), len(step.jobs))
            for i in range(len(step.jobs)):
                # equal priority: by the job's place in its step first, so the steps' jobs are dealt in turn
                heapq.heappush(ready, (-(step.cost + step.rest), i, next(order), rid, i))

        for key, gen in chains.items():
            advance(key, gen, None)
        cap = float("inf") if self.ray is not None else self.workers
        remote = self.ray.remote(_timed) if self.ray is not None else None
        tokens = itertools.count()
        while ready or inflight:
            while ready and len(inflight) < cap:
                _, _, _, rid, i = heapq.heappop(ready)
                r = running[rid]
                if remote is not None:
                    handle = remote.remote(r.step.fn, r.step.jobs[i])
                elif self.here:
                    handle = _Done(r.step.fn, r.step.jobs[i], lines)
                elif lines is None:
                    handle = self._executor().submit(_timed, r.step.fn, r.step.jobs[i])
                else:
                    token = next(tokens)
                    self._waiting[token] = lines
                    handle = self._executor().submit(_timed, r.step.fn, r.step.jobs[i], token)
                    handle.token = token  # type: ignore[attr-defined]
                inflight[handle] = (rid, i)
            handle, value = self._next(list(inflight))
            rid, i = inflight.pop(handle)
            seconds, result = value
            r = running[rid]
            r.results[i] = result
            r.pending -= 1
            r.seconds += seconds
            self.work[r.step.kind] = self.work.get(r.step.kind, 0.0) + seconds
            if r.pending == 0:
                del running[rid]
                n = len(r.step.jobs)
                emit(f"      {r.step.what}: done, {n} job{'s' if n > 1 else ''} of {r.seconds:.0f} s "
                     f"({time.perf_counter() - t_all:.0f} s in)")
                advance(r.chain, r.gen, r.results)
        return done

    def _next(self, handles: list[Any]) -> tuple[Any, Any]:
        """The first of the handles to finish and its value (raising what the job raised), its job's progress lines
        passed on first."""
        if self.ray is not None:
            (first,), _ = self.ray.wait(handles, num_returns=1)
            return first, self.ray.get(first)
        from concurrent.futures import FIRST_COMPLETED, wait

        for h in handles:
            if isinstance(h, _Done):
                return h, h.result()
        while True:
            finished, _ = wait(handles, timeout=0.2 if self._waiting else None, return_when=FIRST_COMPLETED)
            self._drain()
            for first in finished:
                token = getattr(first, "token", None)
                if first.exception() is not None or token is None:
                    return first, first.result()
                for _ in range(LINE_WAIT):  # its last lines are still on their way
                    if token not in self._waiting:
                        break
                    self._drain(timeout=1.0)
                self._waiting.pop(token, None)
                return first, first.result()

    def _drain(self, timeout: float = 0.0) -> None:
        """Pass on the progress lines the workers have sent (waiting up to `timeout` s for the first)."""
        if self._log is None:
            return
        with contextlib.suppress(queue.Empty):
            token, line = self._log.get(timeout=timeout) if timeout > 0 else self._log.get_nowait()
            while True:
                sink = self._waiting.get(token)
                if line is None:
                    self._waiting.pop(token, None)
                elif sink is not None:
                    sink(line)
                token, line = self._log.get_nowait()


class _Done:
    """A job run in this process at once (`Pool(1, here=True)`), shaped as the finished future of a local worker."""

    def __init__(self, fn: Callable[..., Any], job: tuple[Any, ...], lines: Emit | None) -> None:
        self.value = _call(fn, job, lines)

    def result(self) -> tuple[float, Any]:
        return self.value
