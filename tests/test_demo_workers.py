"""The demo's work on its pool: results back in item order, and a job's error as one line naming its step."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import pytest

from kinova_bcil.config import default_arm, default_loop, paper_calibration, paper_gains
from kinova_bcil.errors import BcilError
from kinova_bcil.tasks.demo.chain import run_step
from kinova_bcil.tasks.demo.workers import PlayJob, PlayRun, deal, gather, play_job, where
from kinova_bcil.tasks.schedule import Pool, Step
from kinova_bcil.tasks.session import ControlSetup
from kinova_bcil.tasks.spec import load_task


def test_deal_and_gather_give_the_items_back_in_order() -> None:
    shares = deal(7, [Path("a.h5"), Path("b.h5"), Path("c.h5")])
    assert [s.indices for s in shares] == [[0, 3, 6], [1, 4], [2, 5]]
    items = list("abcdefg")
    done = [[items[i].upper() for i in s.indices] for s in shares]  # what each process returned, in its order
    assert gather(shares, done) == list("ABCDEFG")
    assert where(shares, 4) == (Path("b.h5"), 1) and where(shares, 6) == (Path("a.h5"), 2)


@pytest.mark.slow
def test_a_failing_job_is_one_line_naming_its_step(tmp_path: Path) -> None:
    """Two spawned workers, each asked to play a checkpoint that is not there: the policy refuses to load."""
    setup = ControlSetup(paper_gains(), paper_calibration(), default_loop(), default_arm())
    jobs = [(PlayJob(None, [PlayRun(f"run {w}", "policy", 0.5, None, checkpoint=tmp_path / f"missing_{w}.pt")],
                     setup, 0, load_task(quick=True)),) for w in range(2)]
    with pytest.raises(BcilError, match=r"^play: \S*missing_[01]\.pt: no such checkpoint$"), Pool(2) as pool:
        run_step(Step(play_job, jobs, "play", "play"), pool, lambda _line: None)


def test_the_pools_jobs_say_their_lines_before_their_results() -> None:
    """A job's progress lines reach the caller from a spawned worker, all of them before its result is handed on."""
    lines: list[str] = []
    with Pool(2) as pool:
        got = pool.map(_say_twice, [(n,) for n in range(6)], lambda _s: None, "say", lines=lines.append)
        quiet = pool.map(_say_twice, [(7,)], lambda _s: None, "quiet")
    assert got == [n * n for n in range(6)] and quiet == [49]
    assert sorted(lines) == sorted(f"{n}: {k}" for n in range(6) for k in ("one", "two"))
    for n in range(6):
        assert lines.index(f"{n}: one") < lines.index(f"{n}: two")


def _say_twice(n: int, emit: Callable[[str], None] = lambda _s: None) -> int:
    emit(f"{n}: one")
    emit(f"{n}: two")
    return n * n
