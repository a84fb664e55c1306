"""examples/ as a user runs them: each script in a subprocess, with tiny durations and a tiny model."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import kinova_bcil as kb
from kinova_bcil.drivers.kinova_sdk.fake import build, find_compiler

REPO = Path(__file__).resolve().parents[1]
EXAMPLES = REPO / "examples"
needs_cc = pytest.mark.skipif(find_compiler() is None, reason="no C compiler to build the fake SDK")


def _run(args: list[str], cwd: Path) -> subprocess.CompletedProcess[str]:
    """A script run as a user runs it, with this tree's package first (a script's own folder is its sys.path[0])."""
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(REPO), os.environ.get("PYTHONPATH", "")])}
    return subprocess.run([sys.executable, *args], cwd=cwd, capture_output=True, text=True, timeout=300,
                          check=False, env=env)


def _one_line_error(p: subprocess.CompletedProcess[str], *words: str) -> None:
    lines = p.stderr.strip().splitlines()
    assert p.returncode != 0 and len(lines) == 1 and "Traceback" not in p.stderr, p.stderr
    assert all(w in lines[0] for w in words), lines[0]


@pytest.fixture(scope="module")
def demos(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Two 0.3 s demonstrations recorded by examples/teleop_and_record.py."""
    d = tmp_path_factory.mktemp("examples")
    p = _run([str(EXAMPLES / "teleop_and_record.py"), "--out", "demos.h5", "--episodes", "2", "--duration", "0.3",
              "--mop-length", "0.47", "0.53"], d)
    assert p.returncode == 0, p.stderr
    return d / "demos.h5"


@pytest.mark.slow
def test_teleop_and_record_writes_the_episodes_it_says(demos: Path) -> None:
    eps = kb.read_episodes(demos)
    assert [e.attrs["mop_length"] for e in eps] == [0.47, 0.53]
    assert [len(e.slave.theta) for e in eps] == [300, 300] and all(e.completed for e in eps)
    # the operators differ by seed, so the two demonstrations are two motions
    assert [e.attrs["seed"] for e in eps] == [0, 1]
    assert not np.array_equal(eps[0].master.theta, eps[1].master.theta)
    bad = _run([str(EXAMPLES / "teleop_and_record.py"), "--episodes", "0"], demos.parent)
    assert bad.returncode == 2 and "at least 1" in bad.stderr and "Traceback" not in bad.stderr


@pytest.mark.slow
def test_train_and_play_trains_a_tiny_model_and_plays_it(demos: Path) -> None:
    d = demos.parent
    p = _run([str(EXAMPLES / "train_and_play.py"), str(demos), "--model", "model", "--epochs", "1", "--hidden", "4",
              "--layers", "1", "--window", "5", "--duration", "0.3"], d)
    assert p.returncode == 0, p.stderr
    assert (d / "model" / "best.pt").is_file()
    assert "trained: best validation MSE" in p.stdout and "play: 300 cycles, duration reached" in p.stdout


def test_probe_without_an_sdk_is_one_line(tmp_path: Path) -> None:
    _one_line_error(_run([str(EXAMPLES / "probe_arm.py"), "--sdk-dir", str(tmp_path / "no-sdk")], tmp_path),
                    "does not exist")


@needs_cc
def test_probe_on_the_fake_sdk_without_an_arm_and_with_one(tmp_path: Path) -> None:
    sdk = build(tmp_path / "sdk")
    none = _run([str(EXAMPLES / "probe_arm.py"), "--sdk-dir", str(sdk)], tmp_path)
    _one_line_error(none, "no Kinova arm found", "1015")
    assert none.returncode == 2
    # the fake SDK answers from a simulated arm of the same process: set it up, then run the example as __main__
    code = ("import runpy, sys\n"
            "from kinova_bcil.drivers.sim import registry\n"
            "from kinova_bcil.drivers.sim.config import SimConfig\n"
            "from kinova_bcil.drivers.kinova_sdk.fake import fake_sdk\n"
            "registry.create('slave', SimConfig(tool='none'))\n"
            f"fake_sdk({str(sdk)!r}).add_device('FAKE-S', 'slave')\n"
            f"sys.argv = ['probe_arm.py', '--sdk-dir', {str(sdk)!r}]\n"
            f"runpy.run_path({str(EXAMPLES / 'probe_arm.py')!r}, run_name='__main__')\n")
    p = _run(["-c", code], tmp_path)
    assert p.returncode == 0, p.stderr
    (line,) = [x for x in p.stdout.splitlines() if x.startswith("arm ")]
    from kinova_bcil.config import default_arm

    home = np.degrees(default_arm().home)  # the simulated arm starts at the home pose
    shown = [float(x) for x in line.split("joint angles (deg)")[1].split()]
    assert line.startswith("arm FAKE-S:") and np.allclose(shown, home, atol=0.06)
