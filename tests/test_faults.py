"""Faults and bad input through the whole stack: the fault-injecting simulator against the driver, the runner, the
recorder and the tasks. The simulator's own fault counts are the ground truth (docs/safety.md is the contract)."""

from __future__ import annotations

import math
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import can
import numpy as np
import pytest

from kinova_bcil.config import LoopConfig, TransportConfig, default_arm, paper_calibration, paper_gains
from kinova_bcil.drivers import protocol as P
from kinova_bcil.drivers.kinova_gen2 import LEAD, KinovaGen2
from kinova_bcil.drivers.sim import faults as F
from kinova_bcil.drivers.sim import registry
from kinova_bcil.drivers.sim.arm import SimArm
from kinova_bcil.drivers.sim.config import SimConfig
from kinova_bcil.errors import SafetyError, TransportError
from kinova_bcil.recording.reader import list_episodes, read_episodes
from kinova_bcil.tasks.mopping import build_world
from kinova_bcil.tasks.operator import OperatorConfig
from kinova_bcil.tasks.record import RecordPlan, record_simulated
from kinova_bcil.tasks.session import ControlSetup, run_play, run_teleop
from kinova_bcil.types import CycleSample

T = 0.001
# In lock-step the simulator answers within the send, so any wait for a reply is dead time: a short reply timeout
# keeps a run with thousands of retries fast without changing what is detected.
LOOP = LoopConfig(reply_timeout=2e-4)
LEAD_DEG = math.degrees(LEAD)
_CMD = P.LAYOUTS[P.Command.POSITION_CMD_ALL].struct


@pytest.fixture(autouse=True)
def _no_injectors() -> Iterator[None]:
    F.clear()
    yield
    F.clear()


class FrameCheck:
    """A bus capture that checks every position command on the fly and keeps only counts (a 60 s run sends a
    million frames): each target must be finite and never jump by more than the velocity target's lead."""

    def __init__(self) -> None:
        self.commands = 0
        self.bad: list[str] = []
        self.last: list[float | None] = [None] * 6
        self.last_cmd_time = -1.0  # sim time of the last command (the stop's hold, after a run)
        self.errors: list[tuple[int, int]] = []  # (joint, type) of every REPORT_ERROR a joint sent

    def append(self, msg: can.Message) -> None:
        cmd, src, dst, _ = P.split_id(msg.arbitration_id)
        if cmd == P.Command.REPORT_ERROR and src != P.HOST:
            self.errors.append((src - P.JOINT_BASE, int(P.decode(msg).values[1])))
        if src != P.HOST or cmd != P.Command.POSITION_CMD_ALL:
            return
        j = dst - P.JOINT_BASE
        pos, copy, _tq, _ = _CMD.unpack_from(bytes(msg.data))
        self.commands += 1
        self.last_cmd_time = msg.timestamp
        prev = self.last[j]
        if not math.isfinite(pos) or pos != copy or (prev is not None and abs(pos - prev) > LEAD_DEG * 1.0001):
            self.bad.append(f"joint {j}: target {pos} deg after {prev} at t={msg.timestamp}")
        self.last[j] = pos


def _setup(loop: LoopConfig = LOOP) -> ControlSetup:
    return ControlSetup(paper_gains(), paper_calibration(), loop, default_arm())


def _tc(channel: str, check: FrameCheck, faults: dict[str, Any] | None = None) -> TransportConfig:
    kw: dict[str, Any] = {"capture": check}
    if faults is not None:
        kw["faults"] = faults
    return TransportConfig(channel=channel, kwargs=kw)


class Grab:
    """A listener that keeps the simulated arms (the tasks release them from the registry when they end)."""

    def __init__(self) -> None:
        self.arms: dict[str, SimArm] = {}
        self.n = 0

    def __call__(self, s: CycleSample) -> None:
        if not self.arms:
            for ch in ("master", "slave"):
                a = registry.get(ch)
                if a is not None:
                    self.arms[ch] = a
        self.n += 1


def _settle(arms: dict[str, SimArm], seconds: float) -> None:
    """The world after the host stopped stepping it: the arms run on by themselves (the actuators hold their last
    target). The simulated operator lets go of the master: a hand that keeps pushing would move any held arm."""
    for a in arms.values():
        for h in list(a._hooks):
            a.remove_hook(h)
        a.set_external_force((0.0, 0.0, 0.0))
    for _ in range(round(seconds / T)):
        for a in arms.values():
            a.step()


REST = 0.01  # rad/s (0.6 deg/s): "at rest" in docs/safety.md


def _held(arm: SimArm) -> bool:
    """The stop reached the arm: its actuators hold position targets where it comes to rest (speed x STOP_TIME
    from its angle at the stop, 21 mrad at the fastest)."""
    return arm.mode == "position" and float(np.max(np.abs(np.asarray(arm.position_targets) - arm.qpos))) < 0.025


def _at_rest(arm: SimArm) -> bool:
    return float(np.max(np.abs(arm.qvel))) < REST


SHORT_OP = OperatorConfig(approach_time=0.8, settle_time=0.2, n_strokes=1, stroke_period=1.0)


# --------------------------------------------------------------------------------------------------- drops, 60 s
@pytest.mark.slow
def test_one_percent_drops_on_both_arms_for_60_s() -> None:
    build_world(0.48, OperatorConfig(seed=1))
    cm, cs = FrameCheck(), FrameCheck()
    drops = {"drop_rate": 0.01, "start": 0.005}
    r = run_teleop(_tc("master", cm, {**drops, "seed": 1}), _tc("slave", cs, {**drops, "seed": 2}), _setup(), 60.0)
    assert r.completed and r.cycles == 60000, r.reason
    im, is_ = F.injector("master"), F.injector("slave")
    assert im is not None and is_ is not None
    im.finish()
    is_.finish()
    gm, gs = im.counts, is_.counts
    f = r.faults
    # a lost command or reply costs a GET_POSITION retry in its cycle, never a cycle: nothing was ridden through
    for i, g in ((0, gm), (1, gs)):
        lost = g.dropped_commands + g.dropped_replies
        assert 0.9 * lost <= f[f"arm{i}.retries"] <= lost  # two losses in one cycle share a retry
        assert f[f"arm{i}.timeouts"] == 0
    assert r.missed == f["missed_cycles"] == 0
    assert gm.dropped_commands > 6 * 450 and gs.dropped_commands > 6 * 450  # 1% of 6 x 60000 frames
    assert f["arm0.protocol_errors"] == f["arm1.protocol_errors"] == 0
    assert not cm.bad and not cs.bad and cm.commands > 6 * 59000
    print(f"\n60 s at 1% drops: master {gm.as_dict()}\nslave {gs.as_dict()}\nrunner/driver {f}")


# ----------------------------------------------------------------------------------- corrupted frames and spikes
def test_nan_frames_are_counted_and_never_reach_the_state() -> None:
    registry.create("t", SimConfig(tool="none"))
    chk = FrameCheck()
    d = KinovaGen2(_tc("t", chk, {"corrupt_rate": 0.05, "seed": 4, "start": 0.002}), default_arm(), LOOP)
    with d:
        d.enable()
        for _ in range(2000):
            s = d.read()  # a corrupted reply's joint is asked again with GET_POSITION, which is never corrupted
            assert np.all(np.isfinite(s.theta)) and np.all(np.isfinite(s.tau)) and np.all(np.isfinite(s.dtheta))
            d.command(0.05 * np.ones(6))
    inj = F.injector("t")
    assert inj is not None and inj.counts.corrupted_replies > 400
    inj.finish()
    # every NaN frame was counted and dropped (the retry answered), none was used
    assert d.stats.protocol_errors == inj.counts.corrupted_replies
    assert d.stats.retries == inj.counts.first_incomplete and not chk.bad
    assert d.stats.timeouts == 0


def test_a_torque_spike_is_refused_counted_and_ridden_through() -> None:
    build_world(0.48, SHORT_OP)
    cm, cs = FrameCheck(), FrameCheck()
    r = run_teleop(_tc("master", cm), _tc("slave", cs, {"spike_rate": 0.002, "spike": 500.0, "start": 0.01}),
                   _setup(), 1.0)
    inj = F.injector("slave")
    assert inj is not None and inj.counts.spiked_replies > 3
    assert r.completed, r.reason
    # a spiked reply makes the whole reading refused (one spike per cycle at most here: rate 0.2%)
    assert r.faults["arm1.refused_readings"] == r.faults["refused_cycles"] == r.missed <= inj.counts.spiked_replies
    assert not cm.bad and not cs.bad


# ------------------------------------------------------------------------------- a joint that stops answering
def test_silent_joint_stops_both_arms_in_time_and_the_recorder_has_everything(tmp_path: Path) -> None:
    out = tmp_path / "silent.h5"
    cm, cs = FrameCheck(), FrameCheck()
    grab = Grab()
    t_silent = 1.0
    with pytest.raises(SafetyError, match="did not answer"):
        record_simulated(
            RecordPlan(out, 1, [0.48], 2.0, 0, False, False, SHORT_OP), _setup(),
            _tc("master", cm), _tc("slave", cs, {"silent": [{"joint": 2, "start": t_silent, "duration": 5.0}]}),
            listeners=[grab],
        )
    bound = LOOP.max_missed_cycles * T
    for chk in (cm, cs):
        # the stop (every target at the measured angle) reached each arm within 10 ms of the bound
        assert 0 < chk.last_cmd_time - t_silent <= bound + 0.010 + 1e-9
        assert not chk.bad
    assert _held(grab.arms["master"]) and _held(grab.arms["slave"])
    _settle(grab.arms, 0.1)
    assert all(_at_rest(a) for a in grab.arms.values()), {k: a.qvel for k, a in grab.arms.items()}
    # the recorder flushed every cycle up to the stop, which reached the arm at world time n T
    (info,) = list_episodes(out)
    assert not info.completed and info.n_samples == grab.n == round(cs.last_cmd_time / T)
    (ep,) = read_episodes(out, include_incomplete=True)
    stale = ep.extras["stale"]
    assert np.all(stale[-LOOP.max_missed_cycles:] == 1.0) and np.all(stale[: -LOOP.max_missed_cycles] == 0.0)
    assert ep.attrs["faults"]["arm1.timeouts"] == LOOP.max_missed_cycles + 1
    assert "did not answer" in ep.attrs["end_reason"]


# ----------------------------------------------------------------------------------------- an actuator's error
def test_an_actuators_error_report_reaches_the_runner_and_stops_both_arms() -> None:
    world = build_world(0.48, SHORT_OP)
    cm, cs = FrameCheck(), FrameCheck()
    err = {"errors": [{"joint": 2, "start": 0.5, "duration": 1.0, "error_type": int(P.ErrorType.CURRENT)}]}
    with pytest.raises(SafetyError, match=r"joint 2 reported error 8 \(CURRENT\)"):
        run_teleop(_tc("master", cm), _tc("slave", cs, err), _setup(), 2.0)
    # the REPORT_ERROR frame (0x30, type in u[1]) crossed the bus as a real actuator sends it, once
    assert cs.errors == [(2, 8)] and not cm.errors
    assert world.master is not None and _held(world.master) and _held(world.slave)
    assert 0.5 <= cs.last_cmd_time <= 0.5 + 0.003 and not cm.bad and not cs.bad


# ------------------------------------------------------------------------------------------------------ bus-off
def test_bus_off_during_recording_stops_safely_and_marks_the_episode_incomplete(tmp_path: Path) -> None:
    out = tmp_path / "busoff.h5"
    cm, cs = FrameCheck(), FrameCheck()
    grab = Grab()
    with pytest.raises(TransportError, match="bus-off"):
        record_simulated(
            RecordPlan(out, 1, [0.48], 2.0, 0, False, False, SHORT_OP), _setup(),
            _tc("master", cm), _tc("slave", cs, {"bus_off": [{"start": 1.0, "duration": 0.5}]}), listeners=[grab],
        )
    assert _held(grab.arms["master"])  # the reachable arm got its stop at once
    _settle(grab.arms, 0.1)  # the unreachable one holds its last target, at most the lead from where it was
    assert all(_at_rest(a) for a in grab.arms.values())
    (info,) = list_episodes(out)
    assert not info.completed and 990 <= info.n_samples <= 1001
    (ep,) = read_episodes(out, include_incomplete=True)
    inj = F.injector("slave")
    assert inj is not None
    # the failed command, then stop()'s hold (best effort, refused at its first frame too)
    assert ep.attrs["faults"]["arm1.tx_errors"] == inj.counts.bus_off_sends == 2
    assert "bus-off" in ep.attrs["end_reason"]
    assert not cm.bad and not cs.bad


def test_error_passive_frames_are_counted_and_harmless() -> None:
    registry.create("t", SimConfig(tool="none"))
    d = KinovaGen2(_tc("t", FrameCheck(), {"error_passive": [{"start": 0.1, "duration": 0.2}]}), default_arm(), LOOP)
    with d:
        d.enable()
        for _ in range(500):
            d.read()
            d.command(np.zeros(6))
        inj = F.injector("t")
        assert inj is not None and 199 <= inj.counts.error_frames <= 201  # 0.2 s of 1 ms cycles
        assert d.fault_counts()["error_frames"] == inj.counts.error_frames and d.stats.timeouts == 0


# ------------------------------------------------------------------------------------------------------- Ctrl-C
class CtrlC:
    def __init__(self, at: int) -> None:
        self.at = at
        self.n = 0

    def __call__(self, s: CycleSample) -> None:
        self.n += 1
        if self.n == self.at:
            raise KeyboardInterrupt


def _no_temp_files(d: Path) -> None:
    left = [p.name for p in d.rglob("*") if p.name.startswith(".") or p.suffix in (".tmp", ".part")]
    assert not left, left


def test_ctrl_c_in_teleop_and_play_leaves_the_arms_at_rest() -> None:
    world = build_world(0.48, SHORT_OP)
    cm, cs = FrameCheck(), FrameCheck()
    with pytest.raises(KeyboardInterrupt):
        run_teleop(_tc("master", cm), _tc("slave", cs), _setup(), 2.0, listeners=[CtrlC(900)])
    arms = {"master": world.master, "slave": world.slave}
    assert all(a is not None and _held(a) for a in arms.values())
    _settle(arms, 0.1)  # type: ignore[arg-type]
    assert all(_at_rest(a) for a in arms.values() if a is not None)
    world.release()
    world = build_world(0.48, with_master=False)
    n = 1500
    th = np.tile(world.slave.qpos, (n, 1)) + np.linspace(0, 0.1, n)[:, None]
    with pytest.raises(KeyboardInterrupt):
        run_play(_tc("slave", cs), _setup(), 1.5, replay=(th, np.gradient(th, T, axis=0), np.zeros((n, 6))),
                 listeners=[CtrlC(700)])
    assert _held(world.slave)
    _settle({"slave": world.slave}, 0.1)
    assert _at_rest(world.slave) and not cm.bad and not cs.bad


def test_ctrl_c_while_recording_keeps_earlier_episodes_and_leaves_no_half_file(tmp_path: Path) -> None:
    out = tmp_path / "rec.h5"
    grab = Grab()
    calls = {"n": 0}

    def second_episode_ctrl_c(s: CycleSample) -> None:
        calls["n"] += 1
        if calls["n"] == 1500 + 400:  # 400 cycles into the second 1.5 s episode
            raise KeyboardInterrupt

    def new_ep(i: int, _length: float) -> None:
        grab.arms.clear()

    with pytest.raises(KeyboardInterrupt):
        record_simulated(RecordPlan(out, 2, [0.48, 0.5], 1.5, 0, False, False, SHORT_OP), _setup(),
                         TransportConfig(channel="master"), TransportConfig(channel="slave"),
                         listeners=[grab, second_episode_ctrl_c], on_episode=new_ep)
    assert all(_held(a) for a in grab.arms.values())
    _settle(grab.arms, 0.1)
    assert all(_at_rest(a) for a in grab.arms.values())
    infos = list_episodes(out)
    assert [i.completed for i in infos] == [True, False]
    assert infos[0].n_samples == 1500 and infos[1].n_samples == 400  # the recorder listens first
    assert read_episodes(out)[0].attrs["faults"]["missed_cycles"] == 0
    assert sorted(p.name for p in tmp_path.iterdir()) == ["rec.h5"]


def test_ctrl_c_in_identify_leaves_the_arm_at_rest() -> None:
    from kinova_bcil.calibration.excitation import ExcitationSpec
    from kinova_bcil.calibration.session import run_excitation

    arm = registry.create("id", SimConfig(tool="none"))
    seen = {"n": 0}

    def progress(joint: int, k: int, n: int) -> None:
        seen["n"] += 1
        if k >= 1000:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        run_excitation(TransportConfig(channel="id"), [0, 1], ExcitationSpec(duration=3.0), loop=LOOP,
                       progress=progress)
    assert _held(arm) and seen["n"] >= 4
    _settle({"id": arm}, 0.1)
    assert _at_rest(arm)


@pytest.mark.slow
def test_ctrl_c_in_train_leaves_the_last_complete_checkpoint(tmp_path: Path) -> None:
    from test_learning import DCFG, synthetic_episodes

    from kinova_bcil.config import ModelConfig, TrainConfig
    from kinova_bcil.learning.trainer import load_checkpoint, train

    eps = synthetic_episodes(4, 2.0)
    out = tmp_path / "model"
    epochs = {"n": 0}

    def progress(msg: str) -> None:
        if msg.startswith("epoch"):
            epochs["n"] += 1
            if epochs["n"] == 2:
                raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        train(eps, out, ModelConfig(hidden_size=8, num_layers=1), DCFG, TrainConfig(max_epochs=5), progress=progress)
    ck = load_checkpoint(out / "last.pt")  # complete and loadable: the epoch before or the one interrupted
    assert ck is not None
    _no_temp_files(out)
