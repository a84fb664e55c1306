"""`--threads` of train, demo and evaluate reaches the training's config, and a bad count is one usage line."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest
from click.testing import CliRunner

from kinova_bcil.cli.main import cli


class Stop(Exception):
    """Raised by a stand-in for the work: the command got as far as starting it (and says so in its one line)."""


def test_demo_and_evaluate_train_at_the_asked_thread_count(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    import kinova_bcil.tasks.demo as demo
    import kinova_bcil.tasks.evaluate as evaluate

    seen: dict[str, Any] = {}

    def run_demo(out: Path, cfg: Any, **_kw: Any) -> Any:
        seen["demo"] = cfg.train.threads
        raise Stop

    def run_evaluate(out: Path, cfg: Any, *_a: Any, **_kw: Any) -> Any:
        seen["evaluate"] = cfg.demo.train.threads
        raise Stop

    monkeypatch.setattr(demo, "run_demo", run_demo)
    monkeypatch.setattr(evaluate, "run_evaluate", run_evaluate)
    for cmd in ("demo", "evaluate"):
        r = CliRunner().invoke(cli, [cmd, "--quick", "--threads", "3", "--out", str(tmp_path / cmd)])
        assert "unexpected Stop" in r.output and seen[cmd] == 3, r.output
        r = CliRunner().invoke(cli, [cmd, "--quick", "--out", str(tmp_path / f"{cmd}2")])
        assert "unexpected Stop" in r.output and seen[cmd] is None, r.output  # unasked: torch's own count


def test_train_takes_the_thread_count_and_refuses_zero(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    import kinova_bcil.learning.trainer as trainer

    seen: list[Any] = []

    def train(_eps: Any, _out: Any, _m: Any, _d: Any, tcfg: Any, **_kw: Any) -> Any:
        seen.append(tcfg.threads)
        raise Stop

    monkeypatch.setattr(trainer, "train", train)
    rec = tmp_path / "rec.h5"  # two short episodes on the simulator
    r = CliRunner().invoke(cli, ["record", "--out", str(rec), "--episodes", "2", "--duration", "1", "--quiet"],
                           input="tester\n\n\n")
    assert r.exit_code == 0, r.output
    r = CliRunner().invoke(cli, ["train", str(rec), "--out", str(tmp_path / "m"), "--threads", "2", "--quiet"])
    assert "unexpected Stop" in r.output and seen == [2], r.output
    for cmd in (["train", str(rec), "--out", str(tmp_path / "m0")], ["demo", "--quick"], ["evaluate", "--quick"]):
        r = CliRunner().invoke(cli, [*cmd, "--threads", "0"])
        assert r.exit_code == 2 and "Traceback" not in r.output and "--threads" in r.output, r.output
