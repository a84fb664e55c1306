"""Kinova's SDK path on the fake SDK (a C library of the project's own, compiled here): the binding's structs and
loading, the kinova-usb bus under KinovaGen2, an end-to-end teleoperation against kinova-sim, and the fault hooks."""

from __future__ import annotations

import ctypes
import gc
import struct

import numpy as np
import pytest

from kinova_bcil.config import TransportConfig, default_arm, default_loop, paper_calibration, paper_gains
from kinova_bcil.drivers.kinova_sdk import binding as B
from kinova_bcil.drivers.kinova_sdk.fake import FakeKinova, Fault, build, find_compiler, sdk_dir_of
from kinova_bcil.drivers.sim import registry
from kinova_bcil.drivers.sim.config import SimConfig
from kinova_bcil.errors import SafetyError, TransportError
from kinova_bcil.tasks.mopping import build_world
from kinova_bcil.tasks.operator import OperatorConfig
from kinova_bcil.tasks.session import ControlSetup, host_gravity, run_teleop
from kinova_bcil.types import CycleSample

pytestmark = pytest.mark.skipif(find_compiler() is None, reason="no C compiler (cc, gcc, clang) to build the fake SDK")




def usb(serial: str, fk: FakeKinova, **kw: object) -> TransportConfig:
    return TransportConfig(interface="kinova-usb", channel=serial,
                           kwargs={"sdk_dir": sdk_dir_of(fk), "confirm_rs485": True, **kw})


def test_struct_layouts_match_the_c_compilers() -> None:
    # the fake's _Static_asserts hold the C side's sizes (it compiled); here the bytes of one message as C lays them
    m = B.RS485_Message()
    m.Command, m.SourceAddress, m.DestinationAddress = 0x14, 0x00, 0x12
    m.Data.floats[0], m.Data.words[3] = 12.5, 0xDEADBEEF
    assert bytes(m) == struct.pack("<hBBf8xI", 0x14, 0, 0x12, 12.5, 0xDEADBEEF)
    tp = B.TrajectoryPoint()
    tp.Position.Type, tp.Position.Actuators.Actuator6, tp.LimitationsActive = 8, -3.0, 1
    raw = bytes(tp)
    assert struct.unpack_from("<i", raw, 0)[0] == 8 and struct.unpack_from("<f", raw, 32 + 20)[0] == -3.0
    assert struct.unpack_from("<i", raw, 76)[0] == 1 and len(raw) == 120
    assert {t.__name__: ctypes.sizeof(t) for t in B.SIZES} == {t.__name__: n for t, n in B.SIZES.items()}


def test_return_codes_map_to_typed_errors_with_kinovas_meaning() -> None:
    B.raise_for("InitAPI", 1)  # success is 1, not 0
    with pytest.raises(B.NoDevice, match="1015"):
        B.raise_for("InitAPI", 1015)
    with pytest.raises(B.SdkTimeout):
        B.raise_for("OpenRS485_Read", 1020)
    with pytest.raises(B.Nack):
        B.raise_for("SendAdvanceTrajectory", 9999)
    with pytest.raises(B.SdkError, match=r"2101 .the API is not initialised"):
        B.raise_for("GetAngularPosition", 2101)
    with pytest.raises(B.SdkError, match="error 0 "):
        B.raise_for("X", 0)


@pytest.mark.parametrize("prefix", [p for p, _ in B.RS485_FLAVOURS])
def test_rs485_names_are_probed_across_flavours(prefix: str, tmp_path: object) -> None:
    d = build(tmp_path, prefix)  # type: ignore[arg-type]
    sdk = B.load(d)
    assert sdk.flavour_prefix == prefix and set(sdk.rs485) == {"Activate", "Read", "Write"}
    assert sdk.command_path == str(d / B.COMMAND_LAYERS[0])


def test_library_found_by_setting_then_env_then_loader(fk: FakeKinova, monkeypatch: pytest.MonkeyPatch,
                                                        tmp_path: object) -> None:
    with pytest.raises(B.LibraryNotFound, match="does not exist"):
        B.load("/no/such/sdk")
    with pytest.raises(B.LibraryNotFound, match="no Kinova SDK command layer"):
        B.load(tmp_path)  # type: ignore[arg-type]
    monkeypatch.setenv(B.ENV_DIR, sdk_dir_of(fk))
    assert B.load().command_path == fk.path
    monkeypatch.delenv(B.ENV_DIR)
    monkeypatch.setenv("LD_LIBRARY_PATH", "")
    with pytest.raises(B.LibraryNotFound, match="loader's path"):
        B.load()


def test_the_bus_refuses_without_confirmation_and_names_what_rs485_switches_off(fk: FakeKinova) -> None:
    registry.create("slave", SimConfig())
    fk.add_device("FAKE-S", "slave")
    from kinova_bcil.drivers.kinova_gen2 import KinovaGen2

    cfg = usb("FAKE-S", fk, confirm_rs485=False)
    with pytest.raises(TransportError, match="power-cycled; confirm with --confirm-rs485"):
        KinovaGen2(cfg).connect()
    with pytest.raises(TransportError, match="no arm with serial NOPE; seen: FAKE-S"):
        KinovaGen2(usb("NOPE", fk)).connect()
    classic = usb("FAKE-S", fk).model_copy(update={"fd": False})  # 8-byte halves: no RS485_Message is half a one
    with pytest.raises(TransportError, match="cannot cross RS-485; use the CAN FD framing"):
        KinovaGen2(classic).connect()
    with KinovaGen2(usb("FAKE-S", fk)) as a:  # and the refusals left the arm reachable
        assert len(a.status()) == 6


def test_missing_device_is_kinovas_1015_at_connect(fk: FakeKinova) -> None:
    from kinova_bcil.drivers.kinova_gen2 import KinovaGen2

    with pytest.raises(TransportError, match=r"error 1015 .no Kinova device found"):
        KinovaGen2(usb("FAKE-S", fk)).connect()


class Last:
    def __init__(self) -> None:
        self.samples: list[CycleSample] = []

    def __call__(self, s: CycleSample) -> None:
        self.samples.append(s)


def _setup(master: str = "master", slave: str = "slave") -> ControlSetup:
    """The 1 ms loop, the host's gravity models of the two arms by their transports' channels (a serial on the SDK)."""
    return ControlSetup(paper_gains(), paper_calibration(), default_loop(), default_arm(),
                        host_gravity(slave, 0.50, master))


def _teleop(master: TransportConfig, slave: TransportConfig, duration: float = 3.0) -> tuple[object, Last]:
    op = OperatorConfig(approach_time=1.0, settle_time=0.5, n_strokes=1, stroke_period=1.5)
    w = build_world(0.50, op)
    log = Last()
    try:
        r = run_teleop(master, slave, _setup(master.channel, slave.channel), duration, listeners=[log],
                       extras=w.extras)
    finally:
        w.release()
    return r, log


@pytest.mark.slow
@pytest.mark.parametrize("both", [False, True])
def test_teleop_through_the_fake_sdk_matches_kinova_sim(fk: FakeKinova, both: bool) -> None:
    """The RS-485 layer passes the 16 payload bytes through unchanged and keeps the frames' order, so in lock-step
    the run is the same to the bit: the only tolerance the layer needs is none."""
    ref_r, ref = _teleop(TransportConfig(channel="master"),
                         TransportConfig(channel="slave"))
    fk.add_device("FAKE-M", "master")
    fk.add_device("FAKE-S", "slave")
    # own_process off: both arms in this process, taking turns as the SDK's active device
    master = usb("FAKE-M", fk, own_process=False) if both else TransportConfig(channel="master")
    r, got = _teleop(master, usb("FAKE-S", fk, own_process=False))
    assert r.completed and ref_r.completed, (r.reason, ref_r.reason)  # type: ignore[attr-defined]
    assert len(got.samples) == len(ref.samples) == 3000
    for a, b in zip(ref.samples[::250] + ref.samples[-1:], got.samples[::250] + got.samples[-1:], strict=True):
        for arm_a, arm_b in ((a.master, b.master), (a.slave, b.slave)):
            np.testing.assert_array_equal(arm_a.state.theta, arm_b.state.theta)
            np.testing.assert_array_equal(arm_a.state.tau, arm_b.state.tau)
            np.testing.assert_array_equal(arm_a.cmd, arm_b.cmd)
    assert got.samples[-1].extras["pad_force"] == ref.samples[-1].extras["pad_force"]
    moved = np.abs(got.samples[-1].slave.state.theta - got.samples[0].slave.state.theta).max()
    assert moved > 0.01  # the run moved the arms: the equality above compares motion, not rest
    assert fk.switches > 1000 if both else fk.switches <= 1  # two arms in one process take turns as active device


def _one_arm_run(fk: FakeKinova, fault: Fault, after: int, count: int, cycles: int = 400,
                 on_bus: object = None):
    from kinova_bcil.drivers.kinova_gen2 import KinovaGen2
    from kinova_bcil.runtime.loop import Runner

    registry.create("slave", SimConfig(tool="none"))
    fk.add_device("FAKE-S", "slave")

    class Hold:
        def reset(self, states):  # type: ignore[no-untyped-def]
            self.k = 0

        def compute(self, tick, states):  # type: ignore[no-untyped-def]
            return [np.full(6, 0.05)]

        def sample(self, tick, states, sent):  # type: ignore[no-untyped-def]
            return CycleSample(tick.k, tick.t, None, None, {})  # type: ignore[arg-type]

    arm = KinovaGen2(usb("FAKE-S", fk), default_arm(), default_loop())
    arm.connect()
    arm.enable()
    if callable(on_bus):
        on_bus(arm.transport.bus)
    fk.set_fault(fault, after, count)
    runner = Runner([arm], Hold(), default_loop())
    try:
        return runner.run(max_cycles=cycles), arm
    finally:
        arm.close()


@pytest.mark.parametrize("fault", [Fault.TIMEOUT, Fault.SHORT_READ])
def test_a_timeout_or_short_read_is_ridden_through(fk: FakeKinova, fault: Fault) -> None:
    # one transaction fails mid-run: a read's 1020 is "no reply", a short read loses one reply; the driver's retry
    # of the missing joints recovers within the cycle or the runner holds one cycle
    bus = []
    r, arm = _one_arm_run(fk, fault, after=300, count=30, on_bus=bus.append)
    assert r.completed and r.cycles == 400, r.reason
    assert arm.stats.retries + r.missed >= 1  # the driver saw replies missing
    if fault is Fault.TIMEOUT:
        assert bus[0].read_timeouts >= 1


def test_a_nack_on_write_stops_the_run_with_kinovas_code(fk: FakeKinova) -> None:
    with pytest.raises(TransportError, match=r"9999 .NACK"):
        _one_arm_run(fk, Fault.NACK, after=301, count=-1)


def test_an_arm_unplugged_mid_run_stops_the_run_and_the_arm_rests_within_the_lead(fk: FakeKinova) -> None:
    from kinova_bcil.drivers.kinova_gen2 import LEAD

    with pytest.raises(TransportError, match="1015"):
        _one_arm_run(fk, Fault.UNPLUG, after=200, count=-1)
    arm = registry.get("slave")
    assert arm is not None
    q_lost = arm.qpos
    # the host could not reach it to stop it: the actuators hold their last target, at most LEAD ahead of the arm
    arm.run(300)
    assert arm.mode == "position" and np.abs(arm.qvel).max() < 0.05 / 10  # commanded 0.05 rad/s
    assert 0 < np.abs(arm.qpos - q_lost).max() <= LEAD
    with pytest.raises(B.NoDevice):  # and it stays gone until it is plugged in again
        B.load(sdk_dir_of(fk)).call("InitAPI")


# ------------------------------------------------------------------------------------------ the high-level API


def api(serial: str, fk: FakeKinova, **kw: object) -> TransportConfig:
    return TransportConfig(interface="kinova-api", channel=serial, kwargs={"sdk_dir": sdk_dir_of(fk), **kw})


def _setup10(mop_length: float | None = None, master: str = "master", slave: str = "slave") -> ControlSetup:
    """The 10 ms loop; with `mop_length`, the host's gravity models of the two arms by their transports' channels."""
    from kinova_bcil.config import LoopConfig, default_path, load_yaml

    gravity = None if mop_length is None else host_gravity(slave, mop_length, master)
    return ControlSetup(paper_gains(), paper_calibration(), load_yaml(default_path("loop_api_10ms.yaml"), LoopConfig),
                        default_arm(), gravity)


def _teleop10(master: TransportConfig, slave: TransportConfig, duration: float = 6.0) -> tuple[object, Last]:
    op = OperatorConfig(approach_time=2.0, settle_time=0.5, n_strokes=1, stroke_period=3.0)
    w = build_world(0.50, op, control_period=0.01)
    log = Last()
    try:
        r = run_teleop(master, slave, _setup10(0.50, master.channel, slave.channel), duration, listeners=[log],
                       extras=w.extras)
    finally:
        w.release()
    return r, log


def test_teleop_through_the_api_face_matches_kinova_sim_at_10ms(fk: FakeKinova) -> None:
    """On kinova-sim the host integrates velocity into the actuators' targets (KinovaGen2); on the API the base
    does the same from ANGULAR_VELOCITY points, which carry float32 deg/s, and its gravity-free torque is rounded to
    float32 after gravity is taken off. So the two runs start equal to float32 rounding (readings: theta, dtheta and
    tau_raw to the bit, tau within 2e-6 Nm); a target one float32 step (0.13 urad) apart then costs Kd / T of torque
    (about 1e-3 Nm at 10 ms), which the force loop carries on. The whole run stays within what that explains."""
    ref_r, ref = _teleop10(TransportConfig(channel="master"), TransportConfig(channel="slave"))
    fk.add_device("FAKE-M", "master")
    fk.add_device("FAKE-S", "slave")
    # every getter every cycle, as kinova-sim reads them (a real arm's 10 ms affords two: default_calls_per_cycle)
    r, got = _teleop10(api("FAKE-M", fk, own_process=False, calls_per_cycle=4),
                       api("FAKE-S", fk, own_process=False, calls_per_cycle=4))
    assert r.completed and ref_r.completed  # type: ignore[attr-defined]
    assert len(got.samples) == len(ref.samples) == 600
    a0, b0 = ref.samples[0], got.samples[0]
    for arm_a, arm_b in ((a0.master, b0.master), (a0.slave, b0.slave)):
        np.testing.assert_array_equal(arm_a.state.theta, arm_b.state.theta)
        np.testing.assert_array_equal(arm_a.state.dtheta, arm_b.state.dtheta)
        np.testing.assert_array_equal(arm_a.state.tau_raw, arm_b.state.tau_raw)
        np.testing.assert_allclose(arm_a.state.tau, arm_b.state.tau, rtol=0, atol=2e-6)
    for a, b in zip(ref.samples, got.samples, strict=True):
        for arm_a, arm_b in ((a.master, b.master), (a.slave, b.slave)):
            np.testing.assert_allclose(arm_a.state.theta, arm_b.state.theta, rtol=0, atol=1e-4)
            np.testing.assert_allclose(arm_a.state.tau, arm_b.state.tau, rtol=0, atol=0.5)
            np.testing.assert_allclose(arm_a.cmd, arm_b.cmd, rtol=0, atol=5e-3)
    assert got.samples[-1].extras["pad_force"] == pytest.approx(ref.samples[-1].extras["pad_force"], abs=0.05)
    assert got.samples[-1].extras["pad_force"] > 3.0  # the run pressed the pad on the desk: it compares contact
    assert np.abs(got.samples[-1].slave.state.theta - got.samples[0].slave.state.theta).max() > 0.01
    assert fk.devices[0].trajectory_points >= 600  # one ANGULAR_VELOCITY point a cycle (and the stop's)


def test_a_trajectory_point_moves_the_targets_as_the_driver_would(fk: FakeKinova) -> None:
    """The fake base's velocity mode is KinovaGen2's: each target moves by v T (v as its float32 word) within LEAD
    of the angle, the actuators get it as float32 degrees, and the world advances one period per point."""
    from kinova_bcil.drivers.kinova_gen2 import LEAD
    from kinova_bcil.drivers.kinova_sdk.api_arm import KinovaApiArm

    sim = registry.create("slave", SimConfig(tool="none", control_period=0.01, substeps=20))
    fk.add_device("FAKE-S", "slave")
    a = KinovaApiArm(api("FAKE-S", fk), default_arm(), _setup10().loop)
    a.connect()
    a.enable()
    try:
        target = a.read().theta.copy()
        v = np.array([0.1, -0.2, 0.05, 0.3, -0.3, 0.4])
        for _ in range(5):
            k0 = sim.step_count
            theta = a.read().theta
            sent_v = a.command(v)  # clamped to the speed limits
            assert sim.step_count == k0 + 1
            v32 = np.float32(sent_v * np.degrees(1.0)).astype(np.float64) * np.radians(1.0)
            target = np.clip(target + v32 * 0.01, theta - LEAD, theta + LEAD)
            sent = np.float32(np.degrees(target)).astype(np.float64) * np.radians(1.0)
            np.testing.assert_array_equal(np.array(sim.position_targets), sent)
    finally:
        a.close()


def _api_jog_run(fk: FakeKinova, factor: float, calls: int = 4, cycles: int = 300, delta: float = 0.5):
    from kinova_bcil.drivers.kinova_sdk.api_arm import KinovaApiArm
    from kinova_bcil.runtime.loop import Runner
    from kinova_bcil.tasks.hw import JogCycle

    registry.create("slave", SimConfig(tool="none", control_period=0.01, substeps=20))
    fk.add_device("FAKE-S", "slave", velocity_factor=factor)
    setup = _setup10()
    a = KinovaApiArm(api("FAKE-S", fk, calls_per_cycle=calls), default_arm(), setup.loop)
    a.connect()
    a.enable()
    try:
        return Runner([a], JogCycle(1, delta, 0.3), setup.loop).run(max_cycles=cycles), a
    finally:
        a.close()


def test_the_velocity_factor_is_checked_against_the_positions(fk: FakeKinova) -> None:
    r, a = _api_jog_run(fk, factor=0.5)  # the common firmware: half the speed; x 2 fits
    assert r.completed and a.stats.velocity_ratio == pytest.approx(1.0, abs=0.05)
    fk.reset()
    with pytest.raises(SafetyError, match="needs velocity_factor 1"):  # a firmware that reports the true speed
        _api_jog_run(fk, factor=1.0)


def test_the_getters_spread_over_cycles_within_the_budget(fk: FakeKinova) -> None:
    r, a = _api_jog_run(fk, factor=0.5, calls=2, cycles=500, delta=1.0)
    assert r.completed
    # each cycle: the position and one more getter, and one trajectory point; connect and stop add a few
    per_cycle = a.stats.sdk_calls / r.cycles
    assert 3.0 <= per_cycle < 3.1, per_cycle
    assert a.stats.velocity_ratio == pytest.approx(1.0, abs=0.1)  # checked on the cycles that read the speed


def test_an_api_timeout_is_a_missed_reply_and_a_nack_stops(fk: FakeKinova) -> None:
    from kinova_bcil.drivers.kinova_sdk.api_arm import KinovaApiArm
    from kinova_bcil.runtime.loop import Runner
    from kinova_bcil.tasks.hw import JogCycle

    registry.create("slave", SimConfig(tool="none", control_period=0.01, substeps=20))
    fk.add_device("FAKE-S", "slave")
    setup = _setup10()
    a = KinovaApiArm(api("FAKE-S", fk, calls_per_cycle=4), default_arm(), setup.loop)  # transaction 100: a getter
    a.connect()
    a.enable()
    fk.set_fault(Fault.TIMEOUT, after=100, count=1)
    r = Runner([a], JogCycle(1, 0.3, 0.3), setup.loop).run(max_cycles=100)
    assert r.completed and r.missed == 1 and a.stats.timeouts == 1
    a.enable()  # the run's end stopped it
    fk.set_fault(Fault.NACK, after=50, count=-1)
    with pytest.raises(TransportError, match="9999"):
        Runner([a], JogCycle(1, 0.3, 0.3), setup.loop).run(max_cycles=100)
    a.close()


# ------------------------------------------------------------------------------------------ bcil hw, the CLI


def test_hw_probe_lists_the_fake_device_with_its_angles(fk: FakeKinova) -> None:
    from click.testing import CliRunner

    from kinova_bcil.cli.main import cli

    arm = registry.create("slave", SimConfig(tool="none"))
    fk.add_device("PJ00900006", "slave", model="JACO2 6DOF fake", firmware=(6, 2, 5))
    r = CliRunner().invoke(cli, ["hw", "probe", "--sdk-dir", sdk_dir_of(fk)])
    assert r.exit_code == 0, r.output
    assert "RS-485 calls: USB (OpenRS485_*)" in r.output and "API version: 5.2.0" in r.output
    row = next(line for line in r.output.splitlines() if "PJ00900006" in line)
    assert "JACO2 6DOF fake" in row and "6.2.5" in row
    shown = [float(x) for x in row.split("6.2.5")[1].split()]
    np.testing.assert_allclose(shown, np.degrees(arm.qpos), atol=0.06)  # printed to 0.1 deg


def test_hw_probe_without_an_arm_is_one_line_with_1015(fk: FakeKinova) -> None:
    import subprocess
    import sys

    bcil = [sys.executable, "-c", "from kinova_bcil.cli.main import cli; cli()"]
    p = subprocess.run([*bcil, "hw", "probe", "--sdk-dir", sdk_dir_of(fk)],
                       capture_output=True, text=True, check=False, timeout=120)
    assert p.returncode != 0
    lines = p.stderr.strip().splitlines()
    assert len(lines) == 1 and "1015" in lines[0] and "no Kinova arm found" in lines[0], p.stderr
    bad = subprocess.run([*bcil, "hw", "probe", "--sdk-dir", "/no/sdk"],
                         capture_output=True, text=True, check=False, timeout=120)
    assert bad.returncode != 0 and "Traceback" not in bad.stderr and "does not exist" in bad.stderr


def test_hw_zero_torque_only_in_the_candle_pose_and_after_confirmation(fk: FakeKinova) -> None:
    from click.testing import CliRunner

    from kinova_bcil.cli.main import cli

    registry.create("slave", SimConfig(tool="none"))  # the home pose: joints 2, 3, 4, 5 far from 180 deg
    fk.add_device("FAKE-S", "slave")
    args = ["hw", "zero-torque", "--sdk-dir", sdk_dir_of(fk), "--serial", "FAKE-S"]
    r = CliRunner().invoke(cli, [*args, "--yes"])
    assert r.exit_code != 0 and "not in the candle pose" in r.output and "joint 2" in r.output
    assert fk.devices[0].zeroed == []
    fk.reset()
    registry.create("slave", SimConfig(tool="none", initial_pose=[np.pi] * 6))
    fk.add_device("FAKE-S", "slave")
    r = CliRunner().invoke(cli, args, input="n\n")
    assert r.exit_code != 0 and fk.devices[0].zeroed == []  # declined
    r = CliRunner().invoke(cli, args, input="y\n")
    assert r.exit_code == 0, r.output
    assert fk.devices[0].zeroed == list(B.JOINT_ADDRESSES)


def test_hw_jog_moves_one_joint_by_the_angle_asked(fk: FakeKinova) -> None:
    from click.testing import CliRunner

    from kinova_bcil.cli.main import cli

    arm = registry.create("slave", SimConfig(tool="none", control_period=0.01, substeps=20))
    fk.add_device("FAKE-S", "slave")
    q0 = arm.qpos.copy()
    args = ["hw", "jog", "--sdk-dir", sdk_dir_of(fk), "--serial", "FAKE-S", "--joint", "3", "--angle", "-4",
            "--speed", "5", "--lockstep"]
    r = CliRunner().invoke(cli, [*args, "--yes"])
    assert r.exit_code == 0, r.output
    moved = np.degrees(arm.qpos - q0)
    assert moved[2] == pytest.approx(-4.0, abs=0.15) and np.abs(np.delete(moved, 2)).max() < 0.2, moved
    # stopped: a zero velocity point, then erase; the base holds the actuators' position loops where it came to rest
    assert np.abs(arm.qvel).max() < 0.01 and arm.mode == "position"
    too_far = CliRunner().invoke(cli, [*args[:-5], "--angle", "40", "--yes"])
    assert too_far.exit_code != 0 and "at most 15 deg" in too_far.output


def test_teleop_cli_with_a_kinova_usb_slave_needs_the_confirmation(fk: FakeKinova) -> None:
    from click.testing import CliRunner

    from kinova_bcil.cli.main import cli

    registry.create("master", SimConfig(tool="none"))
    registry.create("slave", SimConfig(tool="mop"))
    fk.add_device("FAKE-S", "slave")
    args = ["teleop", "--slave-interface", "kinova-usb", "--slave-channel", "FAKE-S", "--sdk-dir", sdk_dir_of(fk),
            "--duration", "0.5", "--quiet"]
    r = CliRunner().invoke(cli, args)
    assert r.exit_code != 0 and "power-cycled" in r.output and "Traceback" not in r.output
    r = CliRunner().invoke(cli, [*args, "--confirm-rs485"])
    assert r.exit_code == 0, r.output
    assert "500 cycles" in r.output and "faults: none" in r.output



# ------------------------------------------------------------------------------------------ two arms, two processes


@pytest.mark.slow
@pytest.mark.parametrize("interface", ["kinova-api", "kinova-usb"])
def test_two_sdk_arms_run_one_process_each_and_match_one_process_on_kinova_sim(fk: FakeKinova,
                                                                                 interface: str) -> None:
    """The SDK holds one active device per process, so `bcil teleop` with two SDK arms runs each in a process of
    its own exchanging state through shared memory. Here each child loads the fake SDK and simulates its arm; the
    run must equal the same free-motion teleoperation in one process on kinova-sim: to the bit over RS-485, to the
    float32 rounding of the API's words (test_teleop_through_the_api_face_matches_kinova_sim_at_10ms) on the API."""
    from kinova_bcil.config import LoopConfig, default_path, load_yaml
    from kinova_bcil.drivers.kinova_sdk.fake import child_world
    from kinova_bcil.tasks.mopping import sim_timing

    T = 0.01 if interface == "kinova-api" else 0.004
    loop = load_yaml(default_path("loop_api_10ms.yaml" if T == 0.01 else "loop_rs485_4ms.yaml"), LoopConfig)
    setup = ControlSetup(paper_gains(), paper_calibration(), loop, default_arm(), host_gravity("slave", 0.48, "master"))
    home = np.array(default_arm().home)
    sims = {"master": dict(tool="none", initial_pose=(home + 0.02).tolist(), **sim_timing(T)),
            "slave": dict(tool="mop", **sim_timing(T))}
    ref = Last()
    for ch, cfg in sims.items():
        registry.create(ch, SimConfig(**cfg))
    r_ref = run_teleop(TransportConfig(channel="master"),
                       TransportConfig(channel="slave"), setup, 4.0, listeners=[ref])
    d = sdk_dir_of(fk)

    def t(serial: str, ch: str) -> TransportConfig:
        kw: dict[str, object] = {"sdk_dir": d, "process_init": (child_world, (d, serial, ch, sims[ch]))}
        if interface == "kinova-usb":
            kw["confirm_rs485"] = True
        else:
            kw["calls_per_cycle"] = 4  # every getter every cycle, as kinova-sim reads them
        return TransportConfig(interface=interface, channel=serial, kwargs=kw)

    got = Last()
    setup.gravity = host_gravity("FAKE-S", 0.48, "FAKE-M")  # the same models, by the SDK arms' serials
    # The arm processes stop their arms after 0.25 s without a request (the host watchdog, a safety bound that
    # stays as it is); a full collection of this test worker's heap (hundreds of tests' leftovers) on a loaded
    # machine once took longer than that mid-run: collect first, and keep the collector out of the run.
    gc.collect()
    gc.disable()
    try:
        r = run_teleop(t("FAKE-M", "master"), t("FAKE-S", "slave"), setup, 4.0, listeners=[got])
    finally:
        gc.enable()
    assert r.completed and r_ref.completed and r.cycles == round(4.0 / T)
    assert fk.switches == 0  # nothing went through this process's SDK
    exact = interface == "kinova-usb"
    for a, b in zip(ref.samples, got.samples, strict=True):
        for x, y in ((a.master.state.theta, b.master.state.theta), (a.slave.state.theta, b.slave.state.theta)):
            np.testing.assert_allclose(x, y, rtol=0, atol=0 if exact else 1e-4)
        np.testing.assert_allclose(a.slave.cmd, b.slave.cmd, rtol=0, atol=0 if exact else 5e-3)
    err = got.samples[-1].master.state.theta - got.samples[-1].slave.state.theta
    assert np.abs(err).max() < 0.5 * 0.02  # the coupling pulled the 0.02 rad offset in


def test_an_arm_process_that_cannot_open_its_arm_fails_cleanly(fk: FakeKinova) -> None:
    from kinova_bcil.drivers.kinova_sdk.fake import child_world

    d = sdk_dir_of(fk)
    bad = TransportConfig(interface="kinova-api", channel="NOPE", kwargs={
        "sdk_dir": d, "process_init": (child_world, (d, "FAKE-M", "master", {"tool": "none"}))})
    good = TransportConfig(interface="kinova-api", channel="FAKE-S", kwargs={
        "sdk_dir": d, "process_init": (child_world, (d, "FAKE-S", "slave", {"tool": "none"}))})
    with pytest.raises(TransportError, match="no arm with serial NOPE"):
        run_teleop(good, bad, _setup10(), 1.0)


def test_an_arm_process_stops_its_arm_when_requests_pause_and_a_dead_one_is_a_transport_error(
        fk: FakeKinova) -> None:
    import time

    from kinova_bcil.drivers.kinova_sdk.fake import child_world
    from kinova_bcil.drivers.kinova_sdk.pair import RemoteArm

    d = sdk_dir_of(fk)
    t = TransportConfig(interface="kinova-api", channel="FAKE-S", kwargs={"sdk_dir": d})
    a = RemoteArm(t, default_arm(), _setup10().loop, init=(child_world, (d, "FAKE-S", "slave", {"tool": "none"})),
                  idle_stop=0.2)
    try:
        a.enable()
        a.read()
        np.testing.assert_allclose(a.command(np.full(6, 0.05)), 0.05)
        time.sleep(0.6)  # no request: the child stops its arm on its own
        with pytest.raises(SafetyError, match=r"command after a stop \(no request from the host for 0.2 s\)"):
            a.command(np.full(6, 0.05))
        a.enable()
        a.read()
        a.command(np.zeros(6))
        a._proc.kill()  # the arm's process dies
        a._proc.join(5)
        with pytest.raises(TransportError, match="died"):
            a.read()
    finally:
        a.close()


def test_identify_through_the_api_face_finds_the_simulated_inertia(fk: FakeKinova, tmp_path: object) -> None:
    import yaml
    from click.testing import CliRunner

    from kinova_bcil.cli.main import cli
    from kinova_bcil.config import default_path
    from kinova_bcil.drivers.sim.config import TABLE_I_INERTIA

    registry.create("slave", SimConfig(tool="none", control_period=0.01, substeps=20))
    fk.add_device("FAKE-S", "slave")
    out = f"{tmp_path}/cal.yaml"
    r = CliRunner().invoke(cli, ["identify", "--interface", "kinova-api", "--channel", "FAKE-S", "--sdk-dir",
                                 sdk_dir_of(fk), "--joints", "5", "--loop", str(default_path("loop_api_10ms.yaml")),
                                 "--out", out, "--duration", "10", "--quiet", "--yes"])
    assert r.exit_code == 0, r.output
    with open(out) as f:
        cal = yaml.safe_load(f)
    assert cal["inertia"][5] == pytest.approx(TABLE_I_INERTIA[5], rel=0.02)  # the simulator's ground truth


# ------------------------------------------------------------------------------------------ recorded and played tau_s


def test_recorded_and_played_tau_s_agree_on_a_real_slave_holding_its_mop(fk: FakeKinova, tmp_path: object) -> None:
    """`bcil record` on real arms (here the slave a kinova-usb arm of the fake SDK, holding a 0.50 m mop) and
    `bcil play` on the same arm take off the same gravity model, the mop's: at the same pose and tool the slave's
    recorded and played tau_s agree. Recording with the bare arm's model (as real recording once did) would leave
    the mop's weight in tau_s (0.6 Nm on the shoulder at the home pose), which the policy would meet nowhere in play."""
    from pathlib import Path

    from click.testing import CliRunner

    from kinova_bcil.cli.main import cli
    from kinova_bcil.config import default_path
    from kinova_bcil.drivers.gravity import ArmGravity
    from kinova_bcil.recording.reader import read_episodes
    from kinova_bcil.tasks.mopping import sim_timing

    T, length = 0.004, 0.50
    tmp = Path(str(tmp_path))

    def arms() -> None:  # both arms fresh at the home pose: the same pose for both runs
        fk.reset()
        registry.create("master", SimConfig(tool="none", **sim_timing(T)))
        registry.create("slave", SimConfig(tool="mop", mop_length=length, **sim_timing(T)))
        fk.add_device("FAKE-S", "slave")

    slave = ["--slave-interface", "kinova-usb", "--slave-channel", "FAKE-S", "--sdk-dir", sdk_dir_of(fk),
             "--confirm-rs485", "--loop", str(default_path("loop_rs485_4ms.yaml")), "--mop-length", f"{length}"]
    arms()
    rec = tmp / "rec.h5"
    r = CliRunner().invoke(cli, ["record", *slave, "--out", str(rec), "--episodes", "2", "--duration", "0.2",
                                 "--realtime", "--quiet"], input="tester\n\nq\n")  # one episode, then quit
    assert r.exit_code == 0, r.output
    arms()
    played = tmp / "play.h5"
    r = CliRunner().invoke(cli, ["play", *slave, "--replay", str(rec), "--duration", "0.2", "--realtime",
                                 "--record", str(played)])
    assert r.exit_code == 0, r.output
    (a,) = read_episodes(rec, include_incomplete=True)
    (b,) = read_episodes(played, include_incomplete=True)
    assert a.attrs["operator"] == "tester" and a.attrs["end_reason"] == "duration reached" and b.attrs["kind"] == "play"
    np.testing.assert_allclose(a.slave.theta[0], b.slave.theta[0], atol=1e-6)  # the same pose
    mop = ArmGravity.from_calibration(paper_calibration(), "mop", length)(a.slave.theta[0])
    bare = ArmGravity.from_calibration(paper_calibration(), "none")(a.slave.theta[0])
    assert np.abs(mop - bare).max() > 0.5  # the mop's weight: what a wrong model would leave in tau_s
    np.testing.assert_allclose(a.slave.tau[0], b.slave.tau[0], rtol=0, atol=1e-3)
    # and the model taken off is the mop's: tau_s is the raw torque less it
    np.testing.assert_allclose(a.slave.tau[0], a.slave.tau_raw[0] - mop, rtol=0, atol=1e-4)
