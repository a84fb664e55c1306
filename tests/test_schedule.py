"""tasks.schedule: chains of jobs side by side, against results computed in the test's own process."""

from __future__ import annotations

import math
import operator
import os
import sys
import time
import types
from typing import Any

import pytest

from kinova_bcil.errors import BcilError
from kinova_bcil.tasks.schedule import Chain, Pool, Step


def _square_then_sum(xs: list[int]) -> Chain:
    squares = yield Step(pow, [(x, 2) for x in xs], "square", "square", cost=1.0, rest=1.0)
    (total,) = yield Step(operator.add, [(sum(squares[:-1]), squares[-1])], "sum", "sum", cost=1.0)
    return squares, total


def test_chains_get_their_own_results_in_job_order() -> None:
    lines: list[str] = []
    with Pool(2) as pool:
        got = pool.run({"a": _square_then_sum([3, 1, 4]), "b": _square_then_sum([1, 5, 9, 2, 6])}, lines.append)
        again = pool.map(math.factorial, [(n,) for n in range(8)], lines.append, "factorials")
    assert got == {"a": ([9, 1, 16], 26), "b": ([1, 25, 81, 4, 36], 147)}
    assert again == [math.factorial(n) for n in range(8)]
    assert sum("done" in ln for ln in lines) == 5  # one line per finished step
    assert set(pool.work) == {"square", "sum", "factorials"} and all(v >= 0 for v in pool.work.values())


def test_a_step_without_jobs_resumes_its_chain() -> None:
    def chain() -> Chain:
        nothing = yield Step(abs, [], "nothing", "none")
        (x,) = yield Step(abs, [(-7,)], "abs", "abs")
        return nothing, x

    with Pool(1) as pool:
        assert pool.run({0: chain()}, lambda _s: None) == {0: ([], 7)}


def test_the_job_with_the_most_work_after_it_starts_first() -> None:
    # one worker: the order in which jobs run is the order they were chosen; time.monotonic tells it
    def chain(cost: float, rest: float) -> Chain:
        (t,) = yield Step(time.monotonic, [()], "clock", "clock", cost=cost, rest=rest)
        return t

    with Pool(1) as pool:
        got = pool.run({"short": chain(1.0, 0.0), "long": chain(1.0, 500.0), "middle": chain(50.0, 0.0)},
                       lambda _s: None)
    assert got["long"] < got["middle"] < got["short"]


def test_a_failing_job_raises_in_the_caller() -> None:
    def chain() -> Chain:
        yield Step(math.sqrt, [(4.0,), (-1.0,)], "roots", "roots")

    with pytest.raises(ValueError, match="math domain"), Pool(2) as pool:
        pool.run({0: chain()}, lambda _s: None)


def test_a_dead_worker_is_one_clear_error() -> None:
    def chain() -> Chain:
        yield Step(os._exit, [(3,)], "exit", "exit")

    with pytest.raises(BcilError, match="worker process died"), Pool(1) as pool:
        pool.run({0: chain()}, lambda _s: None)


class _FakeRay(types.ModuleType):
    """Ray's four calls the pool uses, in this process; jobs finish last-submitted first."""

    def __init__(self) -> None:
        super().__init__("ray")
        self.address: str | None = None
        self.submitted: list[tuple[object, Any]] = []
        self.max_pending = 0

    def init(self, address: str, ignore_reinit_error: bool) -> None:
        self.address = address

    def remote(self, fn: Any) -> Any:
        ray = self

        class _Remote:
            def remote(self, *args: Any) -> object:
                ref = object()
                ray.submitted.append((ref, fn(*args)))
                ray.max_pending = max(ray.max_pending, len(ray.submitted))
                return ref

        return _Remote()

    def wait(self, refs: list[object], num_returns: int) -> tuple[list[object], list[object]]:
        last = [r for r, _ in self.submitted if r in refs][-1]
        return [last], [r for r in refs if r is not last]

    def get(self, ref: object) -> Any:
        (i,) = [k for k, (r, _) in enumerate(self.submitted) if r is ref]
        return self.submitted.pop(i)[1]


def test_on_ray_every_ready_job_is_submitted_and_results_keep_their_order(monkeypatch: pytest.MonkeyPatch) -> None:
    fake = _FakeRay()
    monkeypatch.setitem(sys.modules, "ray", fake)
    with Pool(1, ray_address="10.0.0.1:6379") as pool:
        got = pool.run({"a": _square_then_sum([3, 1, 4]), "b": _square_then_sum([2, 7])}, lambda _s: None)
    assert fake.address == "10.0.0.1:6379"
    assert got == {"a": ([9, 1, 16], 26), "b": ([4, 49], 53)}
    assert fake.max_pending == 5  # both chains' first steps at once, not one worker's share


def test_ray_missing_says_how_to_get_it(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(sys.modules, "ray", None)  # an import of it raises ImportError
    with pytest.raises(BcilError, match=r"pip install 'kinova-bcil\[ray\]'"):
        Pool(1, ray_address="10.0.0.1:6379")
