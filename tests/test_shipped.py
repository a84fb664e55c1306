"""Shipped policies: `bcil play NAME` finds data/policies/NAME, says where it comes from and judges the run against
the demonstrations' figures stored with it; the policy shipped with the package plays and meets what its report
says it met."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest
import torch
from click.testing import CliRunner

from kinova_bcil.cli.main import cli
from kinova_bcil.config import ModelConfig, default_arm
from kinova_bcil.learning import shipped
from kinova_bcil.learning.checkpoint import Checkpoint, save_checkpoint
from kinova_bcil.learning.model import BcilLSTM
from kinova_bcil.learning.normalize import MinMaxNormalizer
from kinova_bcil.tasks.spec import PROFILES, Reference, load_task

QUICK = load_task(quick=True)


def _ship(root: Path, name: str, fingerprint: str) -> Path:
    """A shipped folder holding an untrained tiny network and hand-made references."""
    d = root / name
    d.mkdir(parents=True)
    # a network of zeros predicts the middle of its output range: the arm's home pose, at rest, no torque
    home = np.asarray(default_arm().home)
    mid = np.concatenate([home, np.zeros(12)])
    norm = MinMaxNormalizer(mid - 0.1, mid + 0.1)
    model = BcilLSTM(ModelConfig(hidden_size=4, num_layers=1))
    with torch.no_grad():
        for p in model.parameters():
            p.zero_()
    save_checkpoint(d / shipped.CHECKPOINT, Checkpoint.untrained(model, norm))
    (d / shipped.PROVENANCE).write_text(json.dumps({
        "command": "bcil demo --out report", "recipe": "standard", "seed": 7, "task_version": QUICK.version,
        "task_fingerprint": fingerprint, "meets": {"480 mm": True, "530 mm": False}}))
    ref = Reference(period=6.1, interval=6.2, length=0.123, contacts=(0.9, 0.95), first_strokes=(5.0, 5.5),
                    source="hand-made figures of the test")
    (d / shipped.REFERENCES).write_text(json.dumps({p: dataclasses.asdict(ref) for p in PROFILES}))
    return d


@pytest.fixture
def shelf(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    root = tmp_path / "policies"
    monkeypatch.setattr(shipped, "SHIPPED_DIR", root)
    _ship(root, "tiny", QUICK.fingerprint())
    _ship(root, "other-spec", "0" * 64)
    return root


@pytest.fixture(autouse=True)
def _in_tmp(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.chdir(tmp_path)  # a MODEL is looked for as a path first


def _play(args: list[str], cwd: Path) -> tuple[int, str]:
    r = CliRunner().invoke(cli, ["play", *args, "--duration", "0.5", "--task", str(QUICK.source)])
    return r.exit_code, r.output


def test_a_shipped_name_plays_and_is_judged_by_its_stored_figures(shelf: Path, tmp_path: Path) -> None:
    code, out = _play(["tiny"], tmp_path)
    assert code == 0, out
    assert "shipped policy 'tiny': `bcil demo --out report` (recipe standard, seed 7" in out
    assert "480 mm meets, 530 mm misses" in out
    assert "within 25% of 0.123" in out and "hand-made figures of the test" in out  # the stored length
    # the contact bound is the stored contacts' percentile (0.9, 0.95: 90.5%), not the spec's fallback
    assert "at least 90.5 (10th percentile of 2 demonstrations)" in out and "fallback" not in out


def test_a_shipped_policy_under_another_spec_falls_back_and_says_why(shelf: Path, tmp_path: Path) -> None:
    code, out = _play(["other-spec"], tmp_path)
    assert code == 0, out
    assert "scored under another task spec" in out and "hand-made" not in out


def test_an_unknown_name_is_one_line_listing_the_shipped(shelf: Path, tmp_path: Path) -> None:
    code, out = _play(["nosuch"], tmp_path)
    assert code != 0 and "Traceback" not in out
    assert "'nosuch' is no file or folder, nor a shipped policy's name (shipped: other-spec, tiny)" in out


def test_a_path_of_the_same_name_wins(shelf: Path, tmp_path: Path) -> None:
    Path("tiny").mkdir()  # an empty folder called like the shipped policy: the user's path is what plays
    r = CliRunner().invoke(cli, ["play", "tiny", "--duration", "0.5", "--task", str(QUICK.source)])
    assert r.exit_code != 0 and "shipped policy" not in r.output and "best.pt" in r.output


DEMO = shipped.SHIPPED_DIR / "demo"


@pytest.mark.slow
@pytest.mark.parametrize("label, args", [("480 mm", []), ("530 mm", ["--mop-length", "0.53"])])
def test_the_shipped_demo_policy_plays_as_its_report_says(tmp_path: Path, label: str, args: list[str]) -> None:
    """`bcil play demo`, as a new user runs it (a subprocess, the full 74 s run of the task spec): the policy
    shipped with the package gives its report's verdict, its strokes and their length (the report's runs were
    played in worker processes, so figures may differ in the last digits)."""
    import re
    import subprocess
    import sys

    prov = shipped.provenance(DEMO)
    want = next(p for p in prov["plays"] if p["label"] == f"policy {label}")
    r = subprocess.run([sys.executable, "-m", "kinova_bcil.cli.main", "play", "demo", *args], cwd=tmp_path,
                       capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stdout + r.stderr
    verdict = next(ln for ln in r.stdout.splitlines() if ln.startswith("verdict under the task spec"))
    assert verdict.split("): ", 1)[1].startswith("meets" if prov["meets"][label] else "misses"), verdict
    strokes = re.search(r"strokes in [\d.]+-[\d.]+ s\s+(\d+)", r.stdout)
    length = re.search(r"stroke length mean m\s+([\d.]+)", r.stdout)
    assert strokes and int(strokes.group(1)) == want["strokes"], r.stdout
    assert length and float(length.group(1)) == pytest.approx(want["stroke_length_mean"], rel=0.02), r.stdout
