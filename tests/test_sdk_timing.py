"""The fake SDK's Gen2 timing model (fake/timing.py) checked against its own figures: the calls' latency, the base's
10 ms tick and 2000-deep FIFO, torque mode's revert, the torque offsets' drift and zeroing, the velocity noise, and
RS-485's reply delay; each through the SDK's calls as the drivers make them."""

from __future__ import annotations

import ctypes
import math
import time

import numpy as np
import pytest

from kinova_bcil.config import TransportConfig, default_arm, default_loop
from kinova_bcil.drivers.kinova_sdk import binding as B
from kinova_bcil.drivers.kinova_sdk.fake import FakeKinova, TimedBase, find_compiler, sdk_dir_of
from kinova_bcil.drivers.kinova_sdk.fake.timing import KINOVA_ROS_CALLS_PER_CYCLE, Gen2Timing, Latency, gen2
from kinova_bcil.drivers.sim import registry
from kinova_bcil.drivers.sim.config import SimConfig

pytestmark = pytest.mark.skipif(find_compiler() is None, reason="no C compiler (cc, gcc, clang) to build the fake SDK")

FAST = Latency(kind="fixed", minimum=0.0, mean=1e-4, maximum=1e-3)  # calls that barely block: the base's clock alone




def _sdk(fk: FakeKinova, timing: Gen2Timing, sim: SimConfig | None = None) -> tuple[B.Sdk, object]:
    """The SDK in API mode on one timed device ("FAKE-S" on the simulated arm "slave"), its control API started."""
    arm = registry.create("slave", sim or SimConfig(tool="none", control_period=0.01, substeps=20))
    fk.set_timing(timing)
    fk.add_device("FAKE-S", "slave")
    sdk = B.load(sdk_dir_of(fk))
    sdk.call("InitAPI")
    sdk.call("SetActiveDevice", sdk.devices()[0])
    sdk.call("StartControlAPI")
    return sdk, arm


def _point(v_deg: list[float]) -> B.TrajectoryPoint:
    p = B.TrajectoryPoint()
    p.Position.Type = B.ANGULAR_VELOCITY
    a = p.Position.Actuators
    a.Actuator1, a.Actuator2, a.Actuator3, a.Actuator4, a.Actuator5, a.Actuator6 = v_deg
    return p


def test_the_default_latency_gives_kinova_ros_status_cycle_about_40_hz(fk: FakeKinova) -> None:
    sdk, _ = _sdk(fk, gen2())
    getters = ["GetAngularPosition", "GetAngularVelocity", "GetAngularForce", "GetAngularForceGravityFree"]
    n = 12
    b0 = fk.blocked
    t0 = time.perf_counter()
    for _ in range(n):  # kinova-ros's statusTimer: 9 calls a cycle (its angle, velocity and force getters)
        for k in range(KINOVA_ROS_CALLS_PER_CYCLE):
            sdk.angular(getters[k % 4])
    wall = time.perf_counter() - t0
    drawn = fk.blocked - b0
    assert 36.0 <= n / drawn <= 44.0, n / drawn  # the model's latencies: about 40 Hz, as reported (#281)
    assert wall >= 0.99 * drawn  # and the calls really block that long (a loaded machine only adds to it)
    assert n / wall >= 25.0, n / wall


def test_points_faster_than_the_tick_pile_up_and_the_arm_moves_on_after_the_host_stops(fk: FakeKinova) -> None:
    sdk, arm = _sdk(fk, Gen2Timing(api_latency=FAST, offset_drift=0, velocity_noise=0))
    q0 = arm.qpos.copy()  # type: ignore[attr-defined]
    v = 6.0  # deg/s on joint 6
    n = 60  # 0.6 s of points, sent within a few ms
    for _ in range(n):
        sdk.call("SendAdvanceTrajectory", _point([0, 0, 0, 0, 0, v]))
    sent = time.perf_counter()
    base = fk.devices[0].base
    assert isinstance(base, TimedBase) and len(base.fifo) >= n - 3  # queued, not applied
    time.sleep(0.3)
    sdk.angular("GetAngularPosition")  # a call: the base's ticks catch up
    elapsed = time.perf_counter() - sent
    assert len(base.fifo) + base.applied == n and base.dropped == 0  # every point kept
    assert abs(base.applied - elapsed / 0.01) <= 3, (base.applied, elapsed)  # one point a 10 ms tick
    if elapsed < 0.5:  # (a machine that stalled this test longer has drained the FIFO by now)
        assert arm.qvel[5] > 0.5 * math.radians(v)  # type: ignore[attr-defined]  # the host stopped; the arm not
    while time.perf_counter() - sent < 1.0:
        time.sleep(0.05)
    sdk.angular("GetAngularPosition")
    assert not base.fifo and abs(arm.qvel[5]) < 0.05 * math.radians(v)  # type: ignore[attr-defined]
    moved = math.degrees(arm.qpos[5] - q0[5])  # type: ignore[attr-defined]
    assert moved == pytest.approx(v * n * 0.01, rel=0.1)  # every point applied for one tick, none lost


def test_points_slower_than_the_tick_leave_the_speed_unreached(fk: FakeKinova) -> None:
    sdk, arm = _sdk(fk, Gen2Timing(api_latency=FAST, offset_drift=0, velocity_noise=0))
    q0 = arm.qpos.copy()  # type: ignore[attr-defined]
    v, period, n = 6.0, 0.02, 40  # 50 Hz for 0.8 s
    t0 = time.perf_counter()
    for k in range(n):
        sdk.call("SendAdvanceTrajectory", _point([0, 0, 0, 0, 0, v]))
        while time.perf_counter() < t0 + (k + 1) * period:
            time.sleep(0.001)
    sdk.angular("GetAngularPosition")
    base = fk.devices[0].base
    assert isinstance(base, TimedBase)
    moved = math.degrees(arm.qpos[5] - q0[5])  # type: ignore[attr-defined]
    assert moved == pytest.approx(v * n * 0.01, rel=0.15)  # each point one tick: half the asked 6 deg/s x 0.8 s
    assert moved < 0.6 * v * n * period
    assert base.empty_ticks >= 0.4 * n


def test_torque_mode_reverts_after_250_ms_without_a_command(fk: FakeKinova) -> None:
    sdk, arm = _sdk(fk, Gen2Timing(api_latency=FAST, offset_drift=0, velocity_noise=0))
    sdk.call("SwitchTrajectoryTorque", 1)
    cmd = (ctypes.c_float * B.COMMAND_SIZE)()
    t0 = time.perf_counter()
    while time.perf_counter() - t0 < 0.5:  # a command every 50 ms: torque mode holds
        sdk.call("SendAngularTorqueCommand", cmd)
        time.sleep(0.05)
        sdk.angular("GetAngularPosition")
        assert arm.mode == "torque"  # type: ignore[attr-defined]
    sdk.call("SendAngularTorqueCommand", cmd)
    last = time.perf_counter()
    time.sleep(0.18)
    sdk.angular("GetAngularPosition")
    assert arm.mode == "torque"  # type: ignore[attr-defined]  # 180 ms: not yet
    time.sleep(max(0.0, last + 0.3 - time.perf_counter()))
    sdk.angular("GetAngularPosition")
    assert arm.mode == "position"  # type: ignore[attr-defined]  # past 250 ms: reverted


def test_torque_offsets_drift_show_in_the_readings_and_zeroing_clears_them(fk: FakeKinova) -> None:
    off0 = (0.3, -0.2, 0.1, 0.0, 0.05, -0.4)
    sdk, arm = _sdk(fk, Gen2Timing(api_latency=FAST, initial_offset=off0, offset_drift=0.0, velocity_noise=0))
    # each reading against the simulated sensor at once: a call runs the base's ticks since the last one
    raw = np.array(sdk.angular("GetAngularForce"))
    tau_raw = arm.state()[2]  # type: ignore[attr-defined]
    np.testing.assert_allclose(raw - tau_raw, off0, atol=1e-5)  # float32 words
    gf = np.array(sdk.angular("GetAngularForceGravityFree"))
    tau = arm.state()[3]  # type: ignore[attr-defined]
    np.testing.assert_allclose(gf - tau, off0, atol=1e-5)  # the base takes its gravity off the offset reading
    for address in B.JOINT_ADDRESSES:
        sdk.call("SetTorqueZero", address)
    np.testing.assert_allclose(sdk.angular("GetAngularForce"), 0.0, atol=5e-3)  # the present reading is zero
    fk.reset()
    sdk, arm = _sdk(fk, Gen2Timing(api_latency=FAST, offset_drift=0.05, velocity_noise=0))
    a = np.array(fk.torque_offsets(0))
    time.sleep(0.3)
    sdk.angular("GetAngularForce")
    step = np.array(fk.torque_offsets(0)) - a  # a random walk: 0.05 Nm / sqrt(s) x sqrt(0.3 s) = 0.027 Nm each
    assert 0.005 < np.abs(step).max() < 0.2, step


def test_the_velocity_reading_has_the_firmware_factor_and_the_noise(fk: FakeKinova) -> None:
    sdk, arm = _sdk(fk, Gen2Timing(api_latency=FAST, offset_drift=0, velocity_noise=0.3))
    x = np.array([sdk.angular("GetAngularVelocity") for _ in range(200)])  # at rest
    assert np.abs(x.mean(axis=0)).max() < 0.1
    assert x.std() == pytest.approx(0.3, rel=0.15)
    for _ in range(30):  # 30 points queued: the arm moves at 6 deg/s for 0.3 s
        sdk.call("SendAdvanceTrajectory", _point([0, 0, 0, 0, 0, 6.0]))
    time.sleep(0.2)
    r = np.array([sdk.angular("GetAngularVelocity")[5] for _ in range(20)])
    true = math.degrees(arm.qvel[5])  # type: ignore[attr-defined]
    assert true > 4.0 and r.mean() == pytest.approx(0.5 * true, abs=0.5)  # the common firmware's half


def _rs485_cycle(fk: FakeKinova, timing: Gen2Timing | None, n: int = 200) -> tuple[float, int, int, float]:
    """(s a cycle, cycles the world advanced, cycles missed, SDK reads a cycle) of KinovaGen2 jogging one joint over
    kinova-usb."""
    from kinova_bcil.drivers.kinova_gen2 import KinovaGen2
    from kinova_bcil.runtime.loop import Runner
    from kinova_bcil.tasks.hw import JogCycle

    fk.reset()
    sim = registry.create("slave", SimConfig(tool="none"))
    fk.set_timing(timing)
    fk.add_device("FAKE-S", "slave")
    arm = KinovaGen2(TransportConfig(interface="kinova-usb", channel="FAKE-S",
                                     kwargs={"sdk_dir": sdk_dir_of(fk), "confirm_rs485": True}),
                     default_arm(), default_loop())
    arm.connect()
    arm.enable()
    bus = arm.transport.bus
    try:
        k0, r0 = sim.step_count, bus.reads
        t0 = time.perf_counter()
        r = Runner([arm], JogCycle(5, 0.2, 0.3), default_loop()).run(max_cycles=n)
        per_cycle = (time.perf_counter() - t0) / n
        reads = (bus.reads - r0) / n
    finally:
        arm.close()
    assert r.completed, r.reason
    return per_cycle, sim.step_count - k0, r.missed, reads


def test_rs485_replies_come_after_the_reply_delay_and_the_usb_time_fits_a_4ms_cycle(fk: FakeKinova) -> None:
    t = gen2()
    _, _, _, reads0 = _rs485_cycle(fk, None)
    timed, steps, missed, reads = _rs485_cycle(fk, t)
    assert steps >= 200 and missed <= 2  # lock-step, a period a cycle; the replies within the reply timeout
    assert reads0 == pytest.approx(1.0, abs=0.05) and reads >= 1.8  # the first read after a write finds nothing
    # a write, the reply delay (reads polling meanwhile, each a blocking call), the read that gets the replies
    assert timed >= t.rs485_latency.minimum + t.rs485_reply_delay
    usb = fk.blocked / 200  # the model's time a cycle (connect and stop add a few calls)
    assert 2 * t.rs485_latency.minimum <= usb < 3.0e-3, usb  # 300-500 Hz, as RS-485 users report (#229, #423)


# ------------------------------------------------------------------------------------------ checks before a run


def _hw_check(fk: FakeKinova, *extra: str) -> object:
    from click.testing import CliRunner

    from kinova_bcil.cli.main import cli

    return CliRunner().invoke(cli, ["hw", "check", "--sdk-dir", sdk_dir_of(fk), "--serial", "FAKE-S", *extra])


def _timed_arm(fk: FakeKinova, offsets: tuple[float, ...] = (0.0,) * 6, **sim: object) -> object:
    cfg: dict[str, object] = {"tool": "none", "control_period": 0.01, "substeps": 20, **sim}
    arm = registry.create("slave", SimConfig(**cfg))  # type: ignore[arg-type]
    fk.set_timing(Gen2Timing(initial_offset=offsets))  # type: ignore[arg-type]
    fk.add_device("FAKE-S", "slave")
    return arm


def _residuals(output: str) -> np.ndarray:
    rows = [line.split() for line in output.splitlines() if line.split() and line.split()[0] in "123456"
            and len(line.split()) == 5]
    return np.array([float(r[4]) for r in rows])


def test_hw_check_passes_a_clean_arm_at_its_start_pose(fk: FakeKinova) -> None:
    from kinova_bcil.drivers.gravity import ArmGravity

    arm = _timed_arm(fk)
    r = _hw_check(fk)
    assert r.exit_code == 0, r.output  # type: ignore[attr-defined]
    assert "ok: offsets and the gravity model within bounds" in r.output  # type: ignore[attr-defined]
    assert "joint(s) 1, 4, 5, 6" in r.output  # type: ignore[attr-defined]  # the joints gravity hardly loads at home
    # the residuals printed are the truth's: the simulated arm's gravity less the nominal model's, plus no offset
    q = arm.qpos  # type: ignore[attr-defined]
    truth = arm.gravity_torque() - ArmGravity("none")(q)  # type: ignore[attr-defined]
    np.testing.assert_allclose(_residuals(r.output), truth, atol=0.03)  # type: ignore[attr-defined]


def test_hw_check_catches_a_drifted_offset_and_zeroing_in_the_candle_pose_clears_it(fk: FakeKinova) -> None:
    from click.testing import CliRunner

    from kinova_bcil.cli.main import cli

    _timed_arm(fk, offsets=(0.0, 0.0, 0.0, 0.0, 0.0, -0.45))  # joint 6 drifted by -0.45 Nm since its zeroing
    r = _hw_check(fk)
    assert r.exit_code == 1, r.output  # type: ignore[attr-defined]
    problems = [line for line in r.output.splitlines() if "Nm" in line and ";" in line]  # type: ignore[attr-defined]
    assert len(problems) == 1, r.output  # type: ignore[attr-defined]  # one line, saying what to do
    assert "joint 6" in problems[0] and "run `bcil hw zero-torque` in the candle pose" in problems[0]
    assert _residuals(r.output)[5] == pytest.approx(fk.torque_offsets(0)[5], abs=0.02)  # type: ignore[attr-defined]
    # in the candle pose gravity loads no joint: an offset on joint 2 shows there, and zeroing clears it
    fk.reset()
    _timed_arm(fk, offsets=(0.0, 0.6, 0.0, 0.0, 0.0, 0.0), initial_pose=[math.pi] * 6)
    r = _hw_check(fk)
    assert r.exit_code == 1 and "joint 2 reads +0.60" in r.output, r.output  # type: ignore[attr-defined]
    z = CliRunner().invoke(cli, ["hw", "zero-torque", "--sdk-dir", sdk_dir_of(fk), "--serial", "FAKE-S", "--yes"])
    assert z.exit_code == 0, z.output
    r = _hw_check(fk)
    assert r.exit_code == 0, r.output  # type: ignore[attr-defined]
    assert np.abs(_residuals(r.output)).max() < 0.05  # type: ignore[attr-defined]


def test_hw_check_names_the_gravity_models_residual_at_the_start_pose(fk: FakeKinova) -> None:
    from kinova_bcil.drivers.gravity import ArmGravity
    from kinova_bcil.tasks.hw import RestBounds

    arm = _timed_arm(fk, link_mass_scale=[1.0, 1.8, 1.8, 1.0, 1.0, 1.0])  # heavier links than the nominal model's
    r = _hw_check(fk)
    q = arm.qpos  # type: ignore[attr-defined]
    model = ArmGravity("none")(q)
    truth = arm.gravity_torque() - model  # type: ignore[attr-defined]
    b = RestBounds()
    allowed = b.gravity_abs + b.gravity_rel * np.abs(model)
    j = int(np.argmax(np.abs(truth) - allowed))
    assert abs(truth[j]) > allowed[j] + 0.1  # the case is one the bound must catch
    assert r.exit_code == 1, r.output  # type: ignore[attr-defined]
    line = next(x for x in r.output.splitlines() if "gravity model misses" in x)  # type: ignore[attr-defined]
    assert f"at joint {j + 1} at the start pose" in line and "`bcil identify`" in line
    assert float(line.split("misses ")[1].split()[0]) == pytest.approx(truth[j], abs=0.03)  # the truth's residual
    np.testing.assert_allclose(_residuals(r.output), truth, atol=0.03)  # type: ignore[attr-defined]
    assert "offset drifted" not in r.output  # type: ignore[attr-defined]  # the joints gravity does not load are clean


def _paced_api(fk: FakeKinova, factor: float, noise: float, cycle: object, seconds: float) -> object:
    from kinova_bcil.config import LoopConfig, default_path, load_yaml
    from kinova_bcil.drivers.kinova_sdk.api_arm import KinovaApiArm
    from kinova_bcil.runtime.loop import Runner

    registry.create("slave", SimConfig(tool="none", control_period=0.01, substeps=20))
    fk.set_timing(Gen2Timing(velocity_noise=noise))
    fk.add_device("FAKE-S", "slave", velocity_factor=factor)
    loop = load_yaml(default_path("loop_api_10ms.yaml"), LoopConfig)
    # the 10 ms loop's default getters (2: the cycle fits its period), the check judged on 30 moving samples
    a = KinovaApiArm(TransportConfig(interface="kinova-api", channel="FAKE-S", kwargs={"sdk_dir": sdk_dir_of(fk)}),
                     default_arm(), loop, velocity_check_samples=30)
    a.connect()
    a.enable()
    try:
        Runner([a], cycle, loop, realtime=True).run(duration=seconds)  # type: ignore[arg-type]
    finally:
        a.close()
    return a


def test_the_velocity_check_holds_a_noisy_reading_at_rest_and_catches_a_wrong_factor_moving(fk: FakeKinova) -> None:
    from kinova_bcil.errors import SafetyError
    from kinova_bcil.tasks.hw import JogCycle

    # at rest, 1 deg/s of noise (x 2: 0.035 rad/s) passes the 0.02 rad/s motion threshold on most samples: a fit
    # selected on the reading alone would see "speed" the positions do not show and stop the arm
    a = _paced_api(fk, 0.5, 1.0, JogCycle(5, 0.0, 0.0), 1.0)
    assert math.isnan(a.stats.velocity_ratio)  # type: ignore[attr-defined]  # nothing moved: nothing judged
    fk.reset()
    with pytest.raises(SafetyError, match="this firmware needs velocity_factor") as e:  # it reports the true speed
        _paced_api(fk, 1.0, 0.3, JogCycle(5, 0.6, 0.3), 2.5)
    assert float(str(e.value).rsplit(" ", 1)[1]) == pytest.approx(1.0, abs=0.1)  # the factor that fits


def test_hw_jog_under_the_gen2_timing_moves_by_the_angle_and_stops(fk: FakeKinova) -> None:
    """`bcil hw jog` paced at 10 ms against the base's own tick: it reaches the angle, and its stop (a zero point,
    then EraseAllTrajectories) leaves no queued point moving the arm on."""
    from click.testing import CliRunner

    from kinova_bcil.cli.main import cli

    arm = _timed_arm(fk)
    q0 = arm.qpos.copy()  # type: ignore[attr-defined]
    r = CliRunner().invoke(cli, ["hw", "jog", "--sdk-dir", sdk_dir_of(fk), "--serial", "FAKE-S", "--joint", "3",
                                 "--angle", "-4", "--speed", "8", "--yes"])
    assert r.exit_code == 0, r.output
    base = fk.devices[0].base
    assert isinstance(base, TimedBase) and not base.fifo
    time.sleep(0.2)
    sdk = B.load(sdk_dir_of(fk))  # a reading 0.2 s on: the base's ticks since the stop run, none with a point
    sdk.call("InitAPI")
    sdk.call("SetActiveDevice", sdk.devices()[0])
    sdk.angular("GetAngularPosition")
    sdk.call("CloseAPI")
    assert base.ticks * base.tick >= 0.2
    moved = np.degrees(arm.qpos - q0)  # type: ignore[attr-defined]
    assert moved[2] == pytest.approx(-4.0, abs=0.3) and np.abs(np.delete(moved, 2)).max() < 0.3, moved


def test_the_10ms_loops_default_getters_fit_its_period_under_the_usb_latency(fk: FakeKinova) -> None:
    """loop_api_10ms.yaml's decision: a 10 ms cycle affords the position, one more getter and the point (8.3 ms of
    USB); all four getters would not fit."""
    from kinova_bcil.config import LoopConfig, default_path, load_yaml
    from kinova_bcil.drivers.kinova_sdk.api_arm import KinovaApiArm, default_calls_per_cycle

    loop = load_yaml(default_path("loop_api_10ms.yaml"), LoopConfig)
    t = gen2()
    per_call = t.api_latency.mean
    registry.create("slave", SimConfig(tool="none", control_period=0.01, substeps=20))
    fk.set_timing(t)
    fk.add_device("FAKE-S", "slave")
    a = KinovaApiArm(TransportConfig(interface="kinova-api", channel="FAKE-S", kwargs={"sdk_dir": sdk_dir_of(fk)}),
                     default_arm(), loop)
    assert a.calls_per_cycle == default_calls_per_cycle(0.01) == 2
    assert (4 + 1) * per_call > loop.control_period  # the old default's five calls: 13.9 ms
    a.connect()
    a.enable()
    try:
        n = 60
        b0 = fk.blocked
        for _ in range(n):
            a.read()
            a.command(np.zeros(6))
        usb = (fk.blocked - b0) / n
    finally:
        a.close()
    assert usb == pytest.approx(3 * per_call, rel=0.15)  # three calls a cycle, each the model's latency
    assert usb < 0.9 * loop.control_period
