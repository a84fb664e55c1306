"""Warnings in the CLI's voice: `warning: <message>` on stderr, once per distinct message, no source path."""

from __future__ import annotations

import warnings
from pathlib import Path

import click
import numpy as np
import pytest
from click.testing import CliRunner

from kinova_bcil.cli.main import cli
from kinova_bcil.errors import BcilError


@click.command("warn-twice")
@click.option("--fail", is_flag=True)
def _warn_twice(fail: bool) -> None:
    """Two warnings of one text from two lines (Python's own filter would show both), and one other."""
    warnings.warn("the pad lost the desk", RuntimeWarning, stacklevel=1)
    warnings.warn("the pad lost the desk", RuntimeWarning, stacklevel=1)
    warnings.warn("a slow loop", UserWarning, stacklevel=1)
    if fail:
        raise BcilError("the run failed")
    click.echo("done")


@pytest.fixture
def group(monkeypatch: pytest.MonkeyPatch) -> click.Group:
    monkeypatch.setitem(cli.commands, "warn-twice", _warn_twice)
    monkeypatch.delenv("BCIL_DEBUG", raising=False)
    return cli


def test_each_distinct_warning_once_without_a_path(group: click.Group) -> None:
    shown_before = warnings.showwarning
    for _ in range(2):  # a second command in the same process shows its warnings again
        r = CliRunner().invoke(group, ["warn-twice"])
        assert r.exit_code == 0, r.output
        assert r.stdout == "done\n"
        assert r.stderr.splitlines() == ["warning: the pad lost the desk", "warning: a slow loop"]
    assert warnings.showwarning is shown_before  # restored once the command is over


def test_warnings_come_before_the_error_line(group: click.Group) -> None:
    r = CliRunner().invoke(group, ["warn-twice", "--fail"])
    assert r.exit_code == 1
    assert r.stderr.splitlines() == ["warning: the pad lost the desk", "warning: a slow loop",
                                     "Error: the run failed"]


def test_debug_leaves_the_warnings_to_python(group: click.Group) -> None:
    """With --debug the warnings go on to Python's machinery (here pytest's recorder), path and line included."""
    with pytest.warns(Warning) as got:
        r = CliRunner().invoke(group, ["--debug", "warn-twice"])
    assert r.exit_code == 0, r.output
    assert "warning: " not in r.stderr
    assert [(w.category, str(w.message)) for w in got] == [(RuntimeWarning, "the pad lost the desk")] * 2 + [
        (UserWarning, "a slow loop")]
    assert {Path(w.filename).name for w in got} == {Path(__file__).name}


def test_play_warns_of_an_input_beyond_the_training_range_in_one_line(group: click.Group, tmp_path: Path) -> None:
    """`bcil play` with a policy trained on another pose: the slave's inputs are beyond the training range."""
    from kinova_bcil.config import DataConfig, ModelConfig, TrainConfig, default_arm
    from kinova_bcil.learning.model import BcilLSTM
    from kinova_bcil.learning.normalize import MinMaxNormalizer
    from kinova_bcil.learning.trainer import Checkpoint, save_checkpoint

    home = np.asarray(default_arm().home)
    around = np.stack([np.concatenate([home + d, np.full(6, d), np.full(6, 10 * d)]) for d in (-0.01, 0.01)])
    model = BcilLSTM(ModelConfig(hidden_size=8, num_layers=1))
    # outputs: the home pose, at rest; inputs: a pose 1 rad away from it on every joint, which the slave never is
    ck = Checkpoint(model=model, x_norm=MinMaxNormalizer.fit(around + 1.0), y_norm=MinMaxNormalizer.fit(around),
                    model_cfg=model.cfg, data_cfg=DataConfig(), train_cfg=TrainConfig(), epoch=1, best_val=0.0,
                    bad_epochs=0, history=[], fingerprint="", files=[])
    save_checkpoint(tmp_path / "best.pt", ck)
    r = CliRunner().invoke(group, ["play", str(tmp_path), "--duration", "0.3"])
    assert r.exit_code == 0, r.output
    lines = [ln for ln in r.stderr.splitlines() if "training range" in ln]
    assert len(lines) == 1 and lines[0].startswith("warning: policy input channel(s) [0, 1, 2, 3, 4, 5"), r.stderr
    assert ".py:" not in r.stderr and "RuntimeWarning" not in r.stderr
