"""The Rig: one object for a run's arms, world, gravity models and listeners (tasks/rig.py)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

import kinova_bcil as kb
from kinova_bcil.config import TransportConfig, paper_calibration
from kinova_bcil.drivers.arms import make_arms
from kinova_bcil.drivers.sim import registry
from kinova_bcil.errors import ConfigError
from kinova_bcil.recording.reader import read_episodes
from kinova_bcil.tasks.mopping import build_world
from kinova_bcil.tasks.operator import OperatorConfig
from kinova_bcil.tasks.rig import Rig
from kinova_bcil.tasks.session import ControlSetup, host_gravity, run_teleop
from kinova_bcil.types import CycleSample

SHORT = OperatorConfig(approach_time=0.2, settle_time=0.1, n_strokes=1, stroke_period=0.5, seed=3)


class Log:
    def __init__(self) -> None:
        self.rows: list[np.ndarray] = []

    def __call__(self, s: CycleSample) -> None:
        self.rows.append(np.concatenate([s.master.state.theta, s.slave.state.tau, s.slave.cmd,
                                         [s.extras.get("pad_force", 0.0)]]))


def test_a_simulated_rig_runs_as_the_hand_built_world_did_to_the_bit() -> None:
    """The independent truth is the path the Rig replaced: the world registered by channel, the gravity models
    keyed by the same strings, the world's signals passed in as a callback."""
    setup = ControlSetup.demo(paper_calibration())
    old = Log()
    w = build_world(0.50, SHORT, control_period=setup.loop.control_period)
    try:
        ref = run_teleop(TransportConfig(channel="master"), TransportConfig(channel="slave"),
                         ControlSetup(setup.gains, setup.calibration, setup.loop, setup.arm,
                                      host_gravity("slave", 0.50, "master", setup.calibration)),
                         0.4, listeners=[old], extras=w.pad_force)
    finally:
        w.release()
    new = Log()
    with Rig.simulated(setup, 0.50, SHORT) as rig:
        got = rig.teleop(0.4, listeners=[new])
    assert ref.completed and got.completed and len(old.rows) == len(new.rows) == 400
    np.testing.assert_array_equal(np.array(old.rows), np.array(new.rows))
    assert np.abs(np.array(new.rows)[-1, :6] - np.array(new.rows)[0, :6]).max() > 1e-3  # the operator moved it
    assert setup.gravity is None  # the caller's setup is left as it was


def test_the_rig_releases_its_world_and_its_channels_serve_the_next_one() -> None:
    with Rig.simulated(mop_length=0.48, operator=SHORT) as rig:
        assert rig.world is not None and sorted(registry.channels()) == ["master", "slave"]
        assert set(rig.setup.gravity or {}) == {"master", "slave"}
    assert registry.channels() == [] and rig.world is None
    with pytest.raises(RuntimeError, match="boom"), Rig.simulated(with_master=False) as rig:
        assert registry.channels() == ["slave"]
        raise RuntimeError("boom")
    assert registry.channels() == []


def test_a_gravity_mapping_that_misses_a_channel_is_refused() -> None:
    """Before the Rig, an arm whose channel had no model silently took the bare arm's: the slave then read its
    mop's weight as a force. Now the run refuses, naming the channel, before any arm is opened."""
    setup = ControlSetup.demo(paper_calibration())
    g = host_gravity("slave", 0.48, "master")
    with pytest.raises(ConfigError, match=r"no gravity model for the arm on channel\(s\) 'right'.*'master', 'slave'"):
        make_arms([TransportConfig(channel="master"), TransportConfig(channel="right")], setup.arm, setup.loop,
                  gravity=g)
    assert registry.channels() == []  # nothing was opened (a kinova-sim bus would have made its world)
    assert [a.gravity for a in make_arms([TransportConfig(channel="slave")], setup.arm, setup.loop,
                                         gravity=g)] == [g["slave"]]


def test_the_rig_refuses_what_it_cannot_run() -> None:
    with pytest.raises(ConfigError, match=r"not kinova-sim; use Rig\.real"):
        Rig.simulated(slave=TransportConfig(interface="socketcan", channel="can0"))
    with pytest.raises(ConfigError, match="both kinova-sim channel 'a'"):
        Rig.simulated(slave=TransportConfig(channel="a"), master=TransportConfig(channel="a"))
    assert registry.channels() == []
    with Rig.simulated(with_master=False) as rig, pytest.raises(ConfigError, match="teleoperation needs a master"):
        rig.teleop(1.0)
    with pytest.raises(ConfigError, match="give the run's duration"):
        Rig.real(TransportConfig(interface="socketcan", channel="can1"),
                 TransportConfig(interface="socketcan", channel="can0")).teleop()


@pytest.mark.slow
def test_record_then_replay_on_rigs(tmp_path: Path) -> None:
    """Rig.record appends an episode to a file named by path; Rig.play replays its master open loop on the slave
    alone, and the replayed slave follows the recorded one."""
    out = tmp_path / "demos.h5"
    with Rig.simulated(mop_length=0.50, operator=SHORT) as rig:
        first = rig.record(out, 0.4)
        second = rig.record(out, 0.2)
    (a, b) = read_episodes(out)
    assert (first.name, second.name) == (a.name, b.name) and first.completed and a.attrs["mop_length"] == 0.50
    assert a.attrs["seed"] == SHORT.seed and a.attrs["end_reason"] == "duration reached" and len(b.slave.theta) == 200
    with Rig.simulated(mop_length=0.50, with_master=False) as rig:
        rep = rig.play(replay=(a.master.theta, a.master.dtheta, a.master.tau), duration=0.4, label="replay",
                       blend_in=0.0)
    assert rep.result.completed and rep.trace.n == 400
    moved = np.abs(a.slave.theta[-1] - a.slave.theta[0]).max()
    assert moved > 0.01 and np.abs(rep.trace.theta_s[-1] - a.slave.theta[-1]).max() < 0.2 * moved


def test_only_the_rig_builds_the_world_and_only_the_world_touches_the_registry() -> None:
    """Read from the source (nothing imported): in the package, `build_world` is called from tasks/rig.py alone,
    and the simulator's registry is imported above drivers/ by the world itself, the demo chain's identify stage and
    the one command test_layering lists (`bcil identify`), never by the CLI's run commands or the other tasks."""
    import ast

    root = Path(kb.__file__).resolve().parent
    builds, registry_users = set(), set()
    for path in root.rglob("*.py"):
        rel = path.relative_to(root).as_posix()
        tree = ast.parse(path.read_text(encoding="utf-8"))
        for node in ast.walk(tree):
            if isinstance(node, ast.Call) and getattr(node.func, "id", getattr(node.func, "attr", "")) == "build_world":
                builds.add(rel)
            if isinstance(node, ast.ImportFrom) and node.module == "kinova_bcil.drivers.sim" and any(
                    a.name == "registry" for a in node.names):
                registry_users.add(rel)
    assert builds == {"tasks/rig.py"}
    above = {r for r in registry_users if not r.startswith("drivers/")}
    assert above == {"tasks/mopping.py", "tasks/demo/chain.py", "cli/identify_cmd.py"}
