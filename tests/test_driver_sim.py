"""The driver against the simulated arm, through the CAN transport: what a user of `bcil info` relies on."""

from __future__ import annotations

from pathlib import Path

import can
import cantools
import numpy as np
import pytest
from click.testing import CliRunner

from kinova_bcil.cli.main import cli
from kinova_bcil.config import DATA_DIR, TransportConfig, default_arm
from kinova_bcil.drivers import protocol as P
from kinova_bcil.drivers.kinova_gen2 import KinovaGen2
from kinova_bcil.drivers.sim import registry
from kinova_bcil.drivers.sim.bus import KinovaSimBus
from kinova_bcil.drivers.sim.config import SimConfig
from kinova_bcil.errors import ReplyTimeout, SafetyError, TransportError


def _driver(channel: str = "t", fd: bool = True, group: bool = True, **kw: object) -> KinovaGen2:
    return KinovaGen2(
        TransportConfig(interface="kinova-sim", channel=channel, fd=fd, group_commands=group, kwargs=dict(kw))
    )


@pytest.mark.parametrize("fd", [True, False])
def test_read_matches_the_simulators_ground_truth(fd: bool) -> None:
    arm = registry.create("t", SimConfig(tool="none"))
    with _driver(fd=fd) as d:
        d.enable()
        for _ in range(5):
            s = d.read()
            d.command(np.zeros(6))
        theta, dtheta, tau_raw, tau = arm.state()
        # float32 on the wire: 1e-5 relative, a few micro-radians
        np.testing.assert_allclose(s.theta, theta, atol=1e-5)
        np.testing.assert_allclose(s.dtheta, dtheta, atol=1e-5)
        np.testing.assert_allclose(s.tau_raw, tau_raw, rtol=1e-6, atol=1e-5)
        np.testing.assert_allclose(s.tau, tau, rtol=1e-6, atol=1e-5)
        assert s.theta.shape == (6,) and s.theta.dtype == np.float64


@pytest.mark.parametrize("mode", ["velocity", "position", "torque"])
def test_group_commands_on_fd_move_the_arm_as_per_joint_commands_on_classic_can(mode: str) -> None:
    # The same command sequence through one group frame a cycle (CAN FD), six single frames on CAN FD (group
    # commands off) and six on classic CAN: the simulated joints must end up in the same state, to float32 wire
    # precision.
    finals = []
    for fd, group, ch in ((True, True, "fd"), (True, False, "fd-single"), (False, True, "classic")):
        arm = registry.create(ch, SimConfig(tool="none"))
        capture: list[can.Message] = []
        with _driver(channel=ch, fd=fd, group=group, capture=capture) as d:
            d.enable(mode)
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
        kinds = {P.split_id(m.arbitration_id)[0] for m in capture if not m.is_rx}
        single = {"velocity": P.Command.VELOCITY_CMD, "position": P.Command.POSITION_CMD,
                  "torque": P.Command.TORQUE_CMD}[mode]
        grouped = fd and group
        assert (P.GROUP_OF[single] in kinds) == grouped and (single in kinds) == (not grouped)
    np.testing.assert_allclose(finals[0], finals[1], atol=1e-6)
    np.testing.assert_allclose(finals[0], finals[2], atol=1e-6)
    assert np.abs(finals[0] - theta0).max() > 1e-3  # the commands did move the arm


def test_velocity_step_through_the_driver_settles() -> None:
    arm = registry.create("t", SimConfig(tool="none"))
    with _driver() as d:
        d.enable()
        cmd = np.array([0.3, 0, 0, 0, 0, 0])
        for _ in range(600):
            s = d.read()
            d.command(cmd)
        assert abs(s.dtheta[0] - 0.3) < 0.015
    assert arm.mode == "idle"  # leaving the context stopped the arm


def test_commands_are_clamped_and_nan_refused() -> None:
    arm = registry.create("t", SimConfig(tool="none"))
    with _driver() as d:
        d.enable()
        d.read()
        sent = d.command(np.array([5.0, -5.0, 0, 0, 0, 0]))
        np.testing.assert_allclose(sent[:2], [0.6283185, -0.6283185], rtol=1e-6)
        with pytest.raises(SafetyError, match="non-finite"):
            d.command(np.array([np.nan, 0, 0, 0, 0, 0]))
        assert arm.mode == "idle"  # refusing a NaN also stopped the arm
        with pytest.raises(SafetyError, match="shape"):
            d.command(np.zeros(5))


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
        d.read()
        d.command(np.full(6, 0.2))
        assert arm.mode == "velocity"
        raise KeyboardInterrupt
    assert arm.mode == "idle"


def test_watchdog_brakes_a_moving_arm_when_commands_stop() -> None:
    arm = registry.create("t", SimConfig(tool="none"))
    with _driver() as d:
        d.enable()
        for _ in range(300):
            d.read()
            d.command(np.array([0.3, 0.2, 0, 0.3, 0, 0]))
        assert np.abs(arm.qvel).max() > 0.15
        # state requests go on, commands stop: the arm-side watchdog (50 ms) brakes; 100 ms later the arm is at
        # rest. "At rest" is 5e-3 rad/s (0.3 deg/s): joints that were only held creep back to their latched angle
        # at a few mrad/s, the slow pole of the servo's PI with the Coulomb friction's low-speed slope.
        for _ in range(150):
            s = d.read()
        assert arm.watchdog_trips > 0
        assert np.abs(s.dtheta[[0, 1, 3]]).max() < 1e-3  # the joints that were moving
        assert np.abs(s.dtheta).max() < 5e-3


def test_a_joint_that_does_not_answer_raises_a_typed_error(monkeypatch: pytest.MonkeyPatch) -> None:
    registry.create("t", SimConfig(tool="none"))
    orig = KinovaSimBus._reply

    def drop_joint_3(self: KinovaSimBus, command: P.Command, joint: int, values: tuple, notify: bool = True) -> None:
        if joint != 3:
            orig(self, command, joint, values, notify)

    monkeypatch.setattr(KinovaSimBus, "_reply", drop_joint_3)
    d = KinovaGen2(TransportConfig(channel="t", fd=False))  # classic CAN takes the generic reply path
    with pytest.raises(ReplyTimeout, match=r"joint\(s\) 3"):
        d.connect()
    d.close()


def _nan_reply(joint: int) -> can.Message:
    """A JOINT_STATE reply of `joint` whose angle is NaN (P.encode refuses to build one)."""
    return can.Message(
        arbitration_id=P.make_id(P.Command.JOINT_STATE, P.JOINT_BASE + joint, P.HOST),
        is_extended_id=True,
        is_fd=True,
        data=P.LAYOUTS[P.Command.JOINT_STATE].struct.pack(float("nan"), 0.0, 0.0, 0.0),
    )


@pytest.mark.parametrize("where", ["before", "after", "only"])
def test_a_nan_reply_is_dropped_and_counted_whatever_its_place_among_the_six(
    where: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    # The six replies are checked together once complete: a NaN reply must still be dropped and counted once, and
    # its joint's good reply used, whether the bad one comes before it, after it (a joint answering twice), or alone
    # (then the driver asks that joint once more, and the retry's answer is used).
    arm = registry.create("t", SimConfig(tool="none"))
    orig = KinovaSimBus._advance

    def advance_with_a_nan_reply(self: KinovaSimBus) -> None:
        orig(self)
        rx = list(self._rx)
        self._rx.clear()
        if where == "before":
            rx.insert(0, _nan_reply(2))
        elif where == "after":
            rx.insert(3, _nan_reply(2))  # joint 2's own reply is the third
        else:
            rx[2] = _nan_reply(2)
        self._rx.extend(rx)

    with _driver() as d:
        d.enable()
        monkeypatch.setattr(KinovaSimBus, "_advance", advance_with_a_nan_reply)
        s = d.read()
        theta = arm.state()[0]
        np.testing.assert_allclose(s.theta, theta, atol=1e-5)
        assert np.all(np.isfinite(s.theta))
        assert d.stats.protocol_errors == 1
        assert d.stats.retries == (1 if where == "only" else 0)


def test_set_velocity_commands_sets_each_joint_as_set_velocity_command_does() -> None:
    a = registry.create("t", SimConfig(tool="none"))
    b = registry.create("u", SimConfig(tool="none"))
    for arm in (a, b):
        arm.set_mode("velocity")
    values = (0.1, -9.0, float("nan"), 9.0, -0.0, 0.3)
    a.set_velocity_commands(values, 0.5)
    for j, v in enumerate(values):
        b.set_velocity_command(j, v * 0.5)
    assert a._cmd == b._cmd and a._fresh == b._fresh and a._last_cmd == b._last_cmd and a._braking == b._braking
    a.set_velocity_commands(np.array(values))  # any array-like takes the one-joint path
    for j, v in enumerate(values):
        b.set_velocity_command(j, v)
    assert a._cmd == b._cmd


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
        for k in range(20):
            readings.append(d.read())
            d.command(np.full(6, 0.01 * k))
    states = [m for m in capture if P.split_id(m.arbitration_id)[0] == P.Command.JOINT_STATE]
    assert len(states) == 6 * 20
    cmds = [m for m in capture if P.split_id(m.arbitration_id)[0] == P.Command.GROUP_VELOCITY_CMD]
    assert len(cmds) == 20 + 1  # one group frame a cycle on CAN FD, and the stop's zero command
    for i, r in enumerate(readings):
        for j in range(6):
            dec = db.decode_message(states[6 * i + j].arbitration_id, bytes(states[6 * i + j].data))
            assert db.get_message_by_frame_id(states[6 * i + j].arbitration_id).name == f"JOINT_STATE_J{j}_HOST"
            assert np.deg2rad(dec["position"]) == pytest.approx(r.theta[j], abs=1e-9)
            assert dec["torque_gf"] == pytest.approx(r.tau[j], abs=1e-12)
    for k, frame in enumerate(cmds):
        dec = db.decode_message(frame.arbitration_id, bytes(frame.data))
        sent = 0.0 if k == 20 else 0.01 * k
        for j in range(6):
            assert np.deg2rad(dec[f"velocity_{j}"]) == pytest.approx(sent, rel=1e-6, abs=1e-12)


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
