"""The driver against the simulated Gen2, through the CAN transport, on the actuators' real RS-485 message set."""

from __future__ import annotations

import math
from pathlib import Path

import can
import cantools
import numpy as np
import pytest
from click.testing import CliRunner

from kinova_bcil.cli.main import cli
from kinova_bcil.config import (
    DATA_DIR,
    LoopConfig,
    TransportConfig,
    default_arm,
    default_loop,
    load_yaml,
    paper_calibration,
    paper_gains,
)
from kinova_bcil.drivers import protocol as P
from kinova_bcil.drivers.kinova_gen2 import LEAD, STOP_TIME, KinovaGen2
from kinova_bcil.drivers.sim import registry
from kinova_bcil.drivers.sim.bus import KinovaSimBus
from kinova_bcil.drivers.sim.config import SimConfig
from kinova_bcil.errors import ReplyTimeout, SafetyError, TransportError
from kinova_bcil.tasks.mopping import build_world
from kinova_bcil.tasks.operator import OperatorConfig
from kinova_bcil.tasks.session import ControlSetup, run_teleop


def _driver(channel: str = "t", fd: bool = True, **kw: object) -> KinovaGen2:
    return KinovaGen2(TransportConfig(interface="kinova-sim", channel=channel, fd=fd, kwargs=dict(kw)))


def _code(m: can.Message) -> int:
    return P.split_id(m.arbitration_id)[0]


@pytest.mark.parametrize("fd", [True, False])
def test_read_matches_the_simulators_ground_truth(fd: bool) -> None:
    arm = registry.create("t", SimConfig(tool="none"))
    with _driver(fd=fd) as d:
        d.enable()
        for _ in range(5):
            s = d.read()
            d.command(np.zeros(6))
        s = d.read()  # the answers to the last command: the state of the instant the world reached
        theta, dtheta, tau_raw, tau = arm.state()
        # float32 on the wire: 1e-5 relative, a few micro-radians
        np.testing.assert_allclose(s.theta, theta, atol=1e-5)
        np.testing.assert_allclose(s.dtheta, dtheta, atol=1e-5)
        np.testing.assert_allclose(s.tau_raw, tau_raw, rtol=1e-6, atol=1e-5)
        # the host removes gravity with its own model; the bare arm's is the simulator's
        np.testing.assert_allclose(s.tau, tau, rtol=1e-5, atol=1e-4)
        assert s.theta.shape == (6,) and s.theta.dtype == np.float64


@pytest.mark.parametrize("mode", ["velocity", "position", "torque"])
def test_classic_can_moves_the_arm_as_can_fd_does(mode: str) -> None:
    # The same command sequence as one 16-byte frame a message (CAN FD) and as two 8-byte halves (classic CAN):
    # the simulated joints must end up in the same state, to float32 wire precision.
    finals = []
    for fd, ch in ((True, "fd"), (False, "classic")):
        arm = registry.create(ch, SimConfig(tool="none"))
        capture: list[can.Message] = []
        with _driver(channel=ch, fd=fd, capture=capture) as d:
            d.enable(mode)
            assert arm.mode == ("torque" if mode == "torque" else "position")
            s = d.read()
            theta0 = s.theta.copy()
            for k in range(300):
                s = d.read()
                w = np.sin(0.01 * k + np.arange(6))
                if mode == "velocity":
                    d.command(0.2 * w)
                elif mode == "position":
                    d.command(theta0 + 0.05 * w)
                else:
                    d.command(s.tau_raw - s.tau + 0.5 * w)  # gravity plus a small torque
            finals.append(arm.qpos)
        sent = {_code(m) for m in capture if not m.is_rx}
        assert P.Command.POSITION_CMD_ALL in sent and sent <= {0x01, 0x14, 0x203}
    np.testing.assert_allclose(finals[0], finals[1], atol=1e-6)
    assert np.abs(finals[0] - theta0).max() > 1e-3  # the commands did move the arm


def test_velocity_step_through_the_driver_settles_and_the_arm_holds_on_exit() -> None:
    arm = registry.create("t", SimConfig(tool="none"))
    with _driver() as d:
        d.enable()
        cmd = np.array([0.3, 0, 0, 0, 0, 0])
        for _ in range(600):
            s = d.read()
            d.command(cmd)
        assert abs(s.dtheta[0] - 0.3) < 0.015
    # leaving the context set every target where the arm comes to rest: the actuators hold there
    np.testing.assert_allclose(arm.position_targets, s.theta + s.dtheta * STOP_TIME, atol=1e-6)
    assert arm.mode == "position"


def test_commands_are_clamped_and_nan_refused() -> None:
    registry.create("t", SimConfig(tool="none"))
    with _driver() as d:
        d.enable()
        d.read()
        sent = d.command(np.array([5.0, -5.0, 0, 0, 0, 0]))
        np.testing.assert_allclose(sent[:2], [0.6283185, -0.6283185], rtol=1e-6)
        d.read()
        with pytest.raises(SafetyError, match="non-finite"):
            d.command(np.array([np.nan, 0, 0, 0, 0, 0]))
        assert d.mode == "off"  # refusing a NaN also stopped the arm
        with pytest.raises(SafetyError, match="shape"):
            d.command(np.zeros(5))


def test_the_velocity_target_never_leads_the_arm_by_more_than_the_bound() -> None:
    # The last joint's actuator too weak to follow (0.4 Nm): the host's target may run ahead only `lead`, counted.
    weak = default_arm()
    weak.torque_limit = [40.0, 80.0, 40.0, 20.0, 20.0, 0.4]
    arm = registry.create("t", SimConfig(tool="none", arm=weak))
    with _driver() as d:
        d.enable()
        worst = 0.0
        for _ in range(400):
            s = d.read()
            d.command(np.array([0, 0, 0, 0, 0, -0.8]))
            worst = max(worst, float(np.abs(np.asarray(arm.position_targets) - s.theta).max()))  # the actuators' target
        assert d.stats.lead_clamps > 100
        assert LEAD - 1e-6 < worst <= LEAD + 1e-9
        for _ in range(1500):
            d.read()
            d.command(np.zeros(6))
        lead_clamps = d.stats.lead_clamps
        d.read()
        d.command(np.zeros(6))
        assert d.stats.lead_clamps == lead_clamps  # free again: the target follows without the clamp


@pytest.mark.parametrize("loop_file", ["loop.yaml", "loop_rs485_4ms.yaml"])
def test_the_arm_holds_its_last_target_when_commands_stop(loop_file: str) -> None:
    loop = load_yaml(DATA_DIR / loop_file, LoopConfig)
    T = loop.control_period
    arm = registry.create("t", SimConfig(tool="none", control_period=T, substeps=max(2, round(T / 0.0005))))
    with KinovaGen2(TransportConfig(interface="kinova-sim", channel="t"), loop=loop) as d:
        d.enable()
        for _ in range(round(0.3 / T)):
            s = d.read()
            d.command(np.array([0.3, 0.2, 0, 0.3, 0, 0]))
        assert np.abs(arm.qvel).max() > 0.15
        target = np.array(arm.position_targets)
        assert np.abs(target - s.theta).max() <= LEAD
        # the host goes silent; the world goes on (the actuators' own 1 kHz loops), 1.5 s
        for _ in range(round(1.5 / T)):
            arm.step()
        np.testing.assert_allclose(arm.qpos, target, atol=2e-3)  # at rest on the last target
        assert np.abs(arm.qvel).max() < 1e-3
        np.testing.assert_array_equal(np.array(arm.position_targets), target)


def test_torque_mode_switches_with_0x203_and_falls_back_to_holding_without_commands() -> None:
    arm = registry.create("t", SimConfig(tool="none"))
    capture: list[can.Message] = []
    with _driver(capture=capture) as d:
        d.enable("torque")
        switches = [m for m in capture if _code(m) == P.Command.SWITCH_MODE]
        replies = [m for m in capture if _code(m) == P.Command.SWITCH_MODE_REPLY]
        assert [P.decode(m).values[0] for m in switches] == [1] * 6
        assert [P.decode(m).values[0] for m in replies] == [257] * 6
        assert arm.mode == "torque"
        s = d.read()
        tau = s.tau_raw - s.tau + np.array([0.5, 0, 0, 0, 0, 0])
        d.command(tau)
        np.testing.assert_allclose(arm.drive_torque, tau, atol=1e-5)  # the drive applies 0x14's torque field
        # no torque command for 200 ms: the actuators hold position
        t0 = arm.time
        while arm.time < t0 + 0.25:
            arm.step()
        assert arm.mode == "position" and arm.torque_reverts == 1
    assert [P.decode(m).values[0] for m in capture if _code(m) == P.Command.SWITCH_MODE][6:] == [0] * 6


def test_a_joint_at_its_margin_may_leave_it_but_never_go_further() -> None:
    arm_cfg = default_arm()
    lo = arm_cfg.arr("joint_lower") + arm_cfg.joint_margin
    pose = np.array(SimConfig().initial_pose)
    pose[1] = lo[1] + 0.004  # 4 mrad inside the margin of joint 1
    arm = registry.create("t", SimConfig(tool="none", initial_pose=pose.tolist()))
    with KinovaGen2(TransportConfig(channel="t"), arm_cfg) as d:
        d.enable()
        push = np.zeros(6)
        push[1] = -0.2  # towards the lower limit
        lowest = np.inf
        for _ in range(400):
            s = d.read()
            lowest = min(lowest, s.theta[1])
            sent = d.command(push)
        assert d.stats.limit_blocks > 0 and sent[1] == 0.0  # blocked once at the margin
        assert lowest > lo[1] - 0.003  # the servo stops it within a few mrad of the margin (ground truth below)
        assert arm.qpos[1] > lo[1] - 0.003
        away = -push
        for _ in range(200):
            d.read()
            sent = d.command(away)
        assert sent[1] == pytest.approx(0.2)  # moving away from the limit is allowed
        assert arm.qpos[1] > lo[1] + 0.01


def test_ctrl_c_inside_the_session_stops_the_arm() -> None:
    arm = registry.create("t", SimConfig(tool="none"))
    with pytest.raises(KeyboardInterrupt), _driver() as d:
        d.enable()
        for _ in range(50):
            s = d.read()
            d.command(np.full(6, 0.2))
        raise KeyboardInterrupt
    # the stop set every target where the arm comes to rest, from the last reading
    np.testing.assert_allclose(arm.position_targets, s.theta + s.dtheta * STOP_TIME, atol=1e-6)


def test_a_joint_that_does_not_answer_raises_a_typed_error() -> None:
    registry.create("t", SimConfig(tool="none"))
    d = _driver(fd=False, faults={"silent": [{"joint": 3, "start": 0.0, "duration": 10.0}]})
    with pytest.raises(ReplyTimeout, match=r"joint\(s\) 3"):
        d.connect()
    d.close()


def _nan_reply(joint: int) -> can.Message:
    """An ALL_VALUES_1 reply of `joint` whose angle is NaN (P.encode refuses to build one)."""
    return P.rs485_frame(P.Command.ALL_VALUES_1, P.JOINT_BASE + joint, P.HOST,
                         P.LAYOUTS[P.Command.ALL_VALUES_1].struct.pack(0.0, float("nan"), 0.0, 0.0))


@pytest.mark.parametrize("where", ["before", "after", "only"])
def test_a_nan_reply_is_dropped_and_counted_whatever_its_place_among_the_six(
    where: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    # A NaN reply must be dropped and counted once, and its joint's good reply used, whether the bad one comes
    # before it, after it (a joint answering twice), or alone (then the driver asks that joint once more with
    # GET_POSITION, and the retry's answer is used).
    arm = registry.create("t", SimConfig(tool="none"))
    orig = KinovaSimBus._replies

    def replies_with_a_nan(self: KinovaSimBus) -> list[can.Message]:
        rx = orig(self)
        own = next(i for i, f in enumerate(rx) if f.arbitration_id == _nan_reply(2).arbitration_id)
        if where == "before":
            rx.insert(0, _nan_reply(2))
        elif where == "after":
            rx.insert(own + 1, _nan_reply(2))  # right behind joint 2's own reply
        else:
            rx[own] = _nan_reply(2)
        return rx

    with _driver() as d:
        d.enable()
        d.read()
        monkeypatch.setattr(KinovaSimBus, "_replies", replies_with_a_nan)
        d.command(np.zeros(6))
        s = d.read()
        np.testing.assert_allclose(s.theta, arm.state()[0], atol=1e-5)
        assert np.all(np.isfinite(s.theta))
        assert d.stats.protocol_errors == 1
        assert d.stats.retries == (1 if where == "only" else 0)


def test_a_second_connection_to_a_channel_in_use_is_refused() -> None:
    registry.create("t", SimConfig(tool="none"))
    with _driver() as d:
        d.enable()
        with pytest.raises(TransportError, match="already connected"):
            _driver().connect()
    with _driver() as again:  # closed: the channel is free again
        again.enable()


def test_unknown_interface_lists_the_available_ones() -> None:
    with pytest.raises(TransportError, match=r"available: .*kinova-sim"):
        KinovaGen2(TransportConfig(interface="no-such-can")).connect()


def test_cantools_decodes_a_live_capture_to_the_drivers_values() -> None:
    registry.create("cap", SimConfig(tool="mop"))
    capture: list[can.Message] = []
    db = cantools.database.load_file(str(DATA_DIR / "kinova_gen2.dbc"))
    readings = []
    with KinovaGen2(TransportConfig(channel="cap", kwargs={"capture": capture})) as d:
        d.enable()
        d.read()
        for k in range(20):
            d.command(np.full(6, 0.01 * k))
            readings.append(d.read())
    values = [m for m in capture if _code(m) == P.Command.ALL_VALUES_1]
    assert len(values) == 6 * 21  # twenty commands and the stop's hold
    targets = [m for m in capture if _code(m) == P.Command.POSITION_CMD_ALL]
    for i, r in enumerate(readings):
        for j in range(6):
            f = values[6 * i + j]
            assert db.get_message_by_frame_id(f.arbitration_id).name == f"ALL_VALUES_1_J{j}_HOST"
            dec = db.decode_message(f.arbitration_id, bytes(f.data))
            assert math.radians(dec["position"]) == pytest.approx(r.theta[j], abs=1e-9)
            assert dec["torque"] == pytest.approx(r.tau_raw[j], abs=1e-12)  # gravity in it, as on a real arm
            cmd = db.decode_message(targets[6 * i + j].arbitration_id, bytes(targets[6 * i + j].data))
            assert cmd["position"] == cmd["position_copy"] and cmd["torque"] == 0.0


def test_a_teleoperation_capture_holds_only_real_gen2_codes() -> None:
    build_world(0.48, OperatorConfig(seed=1))
    capture: list[can.Message] = []
    setup = ControlSetup(paper_gains(), paper_calibration(), default_loop(), default_arm())
    r = run_teleop(TransportConfig(channel="master", kwargs={"capture": capture}),
                   TransportConfig(channel="slave", kwargs={"capture": capture}), setup, 0.3)
    assert r.completed
    db = cantools.database.load_file(str(DATA_DIR / "kinova_gen2.dbc"))
    codes = {_code(m) for m in capture}
    assert codes == {0x01, 0x02, 0x14, 0x15, 0x16, 0x17, 0x203, 0x204}
    for m in capture:
        assert db.get_message_by_frame_id(m.arbitration_id).length == len(m.data) == 16
        P.decode(m)  # every frame is a valid message of the real set


def test_bcil_info_as_a_user_runs_it(tmp_path: Path) -> None:
    r = CliRunner().invoke(cli, ["info", "--interface", "kinova-sim", "--channel", "slave"])
    assert r.exit_code == 0, r.output
    assert "interface 'kinova-sim', channel 'slave'" in r.output and "6 joints answered" in r.output
    assert len([ln for ln in r.output.splitlines() if ln.strip()[:1].isdigit()]) == 6
    bad = CliRunner().invoke(cli, ["info", "--interface", "nope"])
    assert bad.exit_code != 0 and "unknown CAN interface 'nope'" in bad.output and "Traceback" not in bad.output
    arm = tmp_path / "arm.yaml"
    arm.write_text("torque_limit: [1, 2, 3]\n")
    r = CliRunner().invoke(cli, ["info", "--arm", str(arm)])
    assert r.exit_code != 0 and "field 'torque_limit'" in r.output and len(r.output.strip().splitlines()) == 1
