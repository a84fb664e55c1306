"""Chains of independent jobs on a local process pool or a Ray cluster, the longest remaining work first.

A chain is a generator: it yields a `Step` (jobs that may run at once), is resumed with their results in job
order, and returns its own result. Chains run side by side with no barrier between them, so one seed's long
training overlaps another seed's closed-loop runs instead of leaving a core idle at the end of a stage. Of the
ready jobs the pool starts the one with the most estimated work after it on its chain (list scheduling by the
critical path), so a chain's first training is not held behind a queue of short runs. Of ready jobs with the same
priority it starts a job of each step in turn (the first job of every step, then the second, ...; steps in the
order they became ready), so no chain's jobs run as one block while another's wait.
"""

from __future__ import annotations

import heapq
import itertools
import time
from collections.abc import Callable, Generator, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

from kinova_bcil.errors import BcilError
from kinova_bcil.interrupt import WorkerPool

Emit = Callable[[str], None]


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


def _timed(fn: Callable[..., Any], job: tuple[Any, ...]) -> tuple[float, Any]:
    # in the worker: the job's own run time, which the queue's wait would blur
    t0 = time.perf_counter()
    out = fn(*job)
    return time.perf_counter() - t0, out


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
    :raises BcilError: when Ray is asked for and not installed
    """

    def __init__(self, workers: int, ray_address: str | None = None) -> None:
        self.ray: Any = None
        self.workers = workers
        self._ex: WorkerPool | None = None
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
        if exc_type is None:
            ex.shutdown(wait=True)
        else:  # a job failed or the run was interrupted: a training still running elsewhere would hold the exit
            ex.stop()  # for minutes, so the workers are ended (their jobs unwind, closing their files)

    def _executor(self) -> WorkerPool:
        if self._ex is None:
            self._ex = WorkerPool(self.workers)
        return self._ex

    def map(self, fn: Callable[..., Any], jobs: Sequence[tuple[Any, ...]], emit: Emit, what: str,
            kind: str = "") -> list[Any]:
        """[fn(*job) for job in jobs], run in parallel; one progress line when they are done."""
        def one() -> Chain:
            return (yield Step(fn, jobs, what, kind or what))

        return list(self.run({what: one()}, emit)[what])

    def run(self, chains: Mapping[Any, Chain], emit: Emit) -> dict[Any, Any]:
        """Run the chains side by side; each one's return value, by its key.

        :param emit: takes one progress line per finished step
        :raises BcilError: when a local worker process dies (killed, or out of memory)
        """
        from concurrent.futures.process import BrokenProcessPool

        try:
            return self._run(chains, emit)
        except BrokenProcessPool:
            raise BcilError("a worker process died (killed, or out of memory)") from None

    def _run(self, chains: Mapping[Any, Chain], emit: Emit) -> dict[Any, Any]:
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
        while ready or inflight:
            while ready and len(inflight) < cap:
                _, _, _, rid, i = heapq.heappop(ready)
                r = running[rid]
                if remote is not None:
                    handle = remote.remote(r.step.fn, r.step.jobs[i])
                else:
                    handle = self._executor().submit(_timed, r.step.fn, r.step.jobs[i])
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
        """The first of the handles to finish and its value (raising what the job raised)."""
        if self.ray is not None:
            (first,), _ = self.ray.wait(handles, num_returns=1)
            return first, self.ray.get(first)
        from concurrent.futures import FIRST_COMPLETED, wait

        finished, _ = wait(handles, return_when=FIRST_COMPLETED)
        first = next(iter(finished))
        return first, first.result()
