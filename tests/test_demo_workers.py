"""The demo's process map: results back in item order, and a worker's error as one line naming the worker."""

from __future__ import annotations

from pathlib import Path

import pytest

from kinova_bcil.config import default_arm, default_loop, paper_calibration, paper_gains
from kinova_bcil.errors import BcilError
from kinova_bcil.tasks.demo.workers import PlayJob, PlayRun, deal, gather, map_in_processes, play_job, where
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
def test_a_failing_worker_is_one_line_naming_it(tmp_path: Path) -> None:
    """Two spawned workers, each asked to play a checkpoint that is not there: the policy refuses to load."""
    setup = ControlSetup(paper_gains(), paper_calibration(), default_loop(), default_arm())
    jobs = [PlayJob(None, [PlayRun(f"run {w}", "policy", 0.5, None, checkpoint=tmp_path / f"missing_{w}.pt")],
                    setup, 0, load_task(quick=True)) for w in range(2)]
    with pytest.raises(BcilError, match=r"^demo worker [01]: LearningError: .*no such checkpoint$"):
        map_in_processes(play_job, jobs, lambda _line: None, "runs")
