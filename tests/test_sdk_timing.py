"""The fake SDK's Gen2 timing model (fake/timing.py) checked against its own figures: the calls' latency, the base's
10 ms tick and 2000-deep FIFO, torque mode's revert, the torque offsets' drift and zeroing, the velocity noise, and
RS-485's reply delay; each through the SDK's calls as the drivers make them."""

from __future__ import annotations

import ctypes
import math
import time
from collections.abc import Iterator

import numpy as np
import pytest

from kinova_bcil.config import TransportConfig, default_arm, default_loop
from kinova_bcil.drivers.kinova_sdk import binding as B
from kinova_bcil.drivers.kinova_sdk.fake import FakeKinova, TimedBase, build, fake_sdk, find_compiler, sdk_dir_of
from kinova_bcil.drivers.kinova_sdk.fake.timing import KINOVA_ROS_CALLS_PER_CYCLE, Gen2Timing, Latency, gen2
from kinova_bcil.drivers.sim import registry
from kinova_bcil.drivers.sim.config import SimConfig

pytestmark = pytest.mark.skipif(find_compiler() is None, reason="no C compiler (cc, gcc, clang) to build the fake SDK")

FAST = Latency(kind="fixed", minimum=0.0, mean=1e-4, maximum=1e-3)  # calls that barely block: the base's clock alone


@pytest.fixture(scope="module")
def fake_dir(tmp_path_factory: pytest.TempPathFactory) -> str:
    return str(build(tmp_path_factory.mktemp("fake-kinova-timing")))


@pytest.fixture
def fk(fake_dir: str) -> Iterator[FakeKinova]:
    f = fake_sdk(fake_dir)
    yield f
    assert not f.errors, f.errors
    f.reset()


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
    t0 = time.perf_counter()
    for _ in range(n):  # kinova-ros's statusTimer: 9 calls a cycle (its angle, velocity and force getters)
        for k in range(KINOVA_ROS_CALLS_PER_CYCLE):
            sdk.angular(getters[k % 4])
    rate = n / (time.perf_counter() - t0)
    assert 32.0 <= rate <= 41.0, rate  # 40 Hz reported (#281), the host's own time (a shared machine's) on top
    mean = fk.blocked / (n * KINOVA_ROS_CALLS_PER_CYCLE + 2)  # + StartControlAPI's and the first getter's
    assert mean == pytest.approx(gen2().api_latency.mean, rel=0.25)


def test_points_faster_than_the_tick_pile_up_and_the_arm_moves_on_after_the_host_stops(fk: FakeKinova) -> None:
    sdk, arm = _sdk(fk, Gen2Timing(api_latency=FAST, offset_drift=0, velocity_noise=0))
    q0 = arm.qpos.copy()  # type: ignore[attr-defined]
    v = 6.0  # deg/s on joint 6
    n = 60  # 0.6 s of points, sent within a few ms
    for _ in range(n):
        sdk.call("SendAdvanceTrajectory", _point([0, 0, 0, 0, 0, v]))
    sent = time.perf_counter()
    base = fk.devices[0].base
    assert isinstance(base, TimedBase) and len(base.fifo) >= n - 2  # queued, not applied
    time.sleep(0.3)
    sdk.angular("GetAngularPosition")  # a call: the base's ticks catch up
    assert 20 <= len(base.fifo) <= 40, len(base.fifo)  # one point a 10 ms tick
    assert arm.qvel[5] > 0.5 * math.radians(v)  # type: ignore[attr-defined]  # the host stopped; the arm did not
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
    sdk, arm = _sdk(fk, Gen2Timing(api_latency=FAST, initial_offset=off0, offset_drift=0.005, velocity_noise=0))
    # each reading against the simulated sensor and the true offsets at once: a call runs the base's ticks since the
    # last one, and the world moves on
    raw = np.array(sdk.angular("GetAngularForce"))
    tau_raw = arm.state()[2]  # type: ignore[attr-defined]
    truth = np.array(fk.torque_offsets(0))
    np.testing.assert_allclose(raw - tau_raw, truth, atol=1e-3)  # the drift since the reading: 5e-3 x sqrt(ms)
    gf = np.array(sdk.angular("GetAngularForceGravityFree"))
    tau = arm.state()[3]  # type: ignore[attr-defined]
    np.testing.assert_allclose(gf - tau, fk.torque_offsets(0), atol=1e-3)
    assert np.abs(truth - off0).max() < 0.01  # it started at the offsets given
    time.sleep(0.5)
    assert np.abs(np.array(fk.torque_offsets(0)) - truth).max() > 1e-3  # and walks
    for address in B.JOINT_ADDRESSES:
        sdk.call("SetTorqueZero", address)
    np.testing.assert_allclose(sdk.angular("GetAngularForce"), 0.0, atol=5e-3)  # the present reading is zero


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


def _rs485_cycle(fk: FakeKinova, timing: Gen2Timing | None, n: int = 200) -> tuple[float, int, int]:
    """(s a cycle, cycles the world advanced, cycles missed) of KinovaGen2 jogging one joint over kinova-usb."""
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
    try:
        k0 = sim.step_count
        t0 = time.perf_counter()
        r = Runner([arm], JogCycle(5, 0.2, 0.3), default_loop()).run(max_cycles=n)
        per_cycle = (time.perf_counter() - t0) / n
    finally:
        arm.close()
    assert r.completed, r.reason
    return per_cycle, sim.step_count - k0, r.missed


def test_rs485_replies_come_after_the_reply_delay_and_the_usb_time_fits_a_4ms_cycle(fk: FakeKinova) -> None:
    t = gen2()
    host, _, _ = _rs485_cycle(fk, None)  # the host's own time a cycle, on this machine now
    timed, steps, missed = _rs485_cycle(fk, t)
    assert missed == 0 and steps >= 200  # every reply came within the reply timeout; lock-step, a period a cycle
    usb = timed - host
    # a write, the reply delay (reads polling meanwhile, each a blocking call), the read that gets the replies
    floor = t.rs485_latency.minimum + t.rs485_reply_delay
    assert floor <= usb < 3.5e-3, usb  # 2-3 ms of USB a cycle: 300-500 Hz, as RS-485 users report (#229, #423)
