"""The simulated arm against MuJoCo ground truth and analytic answers."""

from __future__ import annotations

import math

import mujoco
import numpy as np
import pytest

from kinova_bcil.drivers.model import D2, forward_kinematics
from kinova_bcil.drivers.sim import registry
from kinova_bcil.drivers.sim.arm import SimArm
from kinova_bcil.drivers.sim.config import TABLE_I_INERTIA, SimConfig

DEG = math.pi / 180


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v)


def _bias_at_rest(arm: SimArm) -> np.ndarray:
    """Gravity torque straight from MuJoCo: qfrc_bias of a fresh MjData at the arm's pose and zero velocity."""
    d = mujoco.MjData(arm.model)
    d.qpos[:] = arm.data.qpos
    d.qvel[:] = 0.0
    mujoco.mj_forward(arm.model, d)
    return d.qfrc_bias[:6].copy()


def test_kinova_angle_convention() -> None:
    q = np.array([180, 180, 180, 0, 180, 0]) * DEG
    F = forward_kinematics(q)
    upper = F[2][:3, 3] - F[1][:3, 3]
    assert np.linalg.norm(upper) == pytest.approx(D2)
    assert _unit(upper) == pytest.approx([0, 0, 1], abs=1e-9)  # joint 2 at 180 deg: upper arm straight up
    forearm = F[4][:3, 3] - F[3][:3, 3]
    assert _unit(forearm) == pytest.approx([0, 0, 1], abs=1e-9)  # joint 3 at 180 deg: in line with it
    q[2] = 90 * DEG
    F = forward_kinematics(q)
    forearm = F[4][:3, 3] - F[3][:3, 3]
    assert abs(_unit(forearm)[2]) < 1e-9  # a quarter turn of the elbow: forearm horizontal
    q[1] = 270 * DEG
    F = forward_kinematics(q)
    assert abs(_unit(F[2][:3, 3] - F[1][:3, 3])[2]) < 1e-9  # shoulder a quarter turn: upper arm horizontal


def test_mujoco_model_matches_dh_table() -> None:
    arm = SimArm(SimConfig(tool="none"))
    rng = np.random.default_rng(1)
    for _ in range(5):
        q = np.array(arm.cfg.arm.home) + rng.uniform(-0.6, 0.6, 6)
        arm.reset(q)
        F = forward_kinematics(q)[6]
        assert arm.ee_position() == pytest.approx(F[:3, 3], abs=1e-9)
        assert arm.ee_rotation() == pytest.approx(F[:3, :3], abs=1e-9)


def test_home_pose_puts_the_pad_above_the_desk_hand_down() -> None:
    for L in (0.46, 0.48, 0.53, 0.55):
        arm = SimArm(SimConfig(mop_length=L))
        gap = arm.pad_position()[2] - arm.cfg.desk_height
        assert 0.02 < gap < 0.15, (L, gap)
        assert arm.ee_rotation()[:, 2] @ np.array([0, 0, -1.0]) > math.cos(5 * DEG)
        assert not arm.in_contact()


def test_mass_matrix_diagonal_at_home() -> None:
    bare = SimArm(SimConfig(tool="none"))
    J = np.array(TABLE_I_INERTIA)
    Mb = bare.mass_matrix()
    assert np.allclose(Mb, Mb.T)
    assert np.all(bare.armature >= bare.cfg.min_armature)
    assert np.diag(Mb) == pytest.approx(J, rel=0.02)
    mop = SimArm(SimConfig(tool="mop"))
    Mm = np.diag(mop.mass_matrix())
    # The mop is extra payload on the same motors: it can only add inertia, and not much.
    assert np.all(Mm >= np.diag(Mb) - 1e-12)
    assert Mm == pytest.approx(J, rel=0.2)


@pytest.mark.parametrize("joint", range(6))
def test_velocity_step_settles(joint: int) -> None:
    arm = SimArm(SimConfig(tool="none"))
    arm.set_mode("velocity")
    v = []
    for _ in range(500):
        arm.set_velocity_command(joint, 0.3)
        arm.step()
        v.append(arm.qvel[joint])
    vv = np.array(v)
    assert np.all(np.abs(vv[250:] - 0.3) < 0.05 * 0.3), (vv[250:].min(), vv[250:].max())
    assert arm.qpos[joint] - arm.cfg.initial_pose[joint] == pytest.approx(0.15, rel=0.1)
    others = [i for i in range(6) if i != joint]
    assert np.all(np.abs(arm.qvel[others]) < 0.01)


def test_velocity_command_is_clamped() -> None:
    arm = SimArm(SimConfig(tool="none"))
    arm.set_mode("velocity")
    for _ in range(300):
        arm.set_velocity_command(4, 10.0)
        arm.step()
    assert arm.qvel[4] == pytest.approx(arm.cfg.arm.velocity_limit[4], rel=0.02)


def test_torque_saturates_at_the_limit() -> None:
    arm = SimArm(SimConfig(tool="none"))
    arm.set_mode("velocity")
    arm.set_external_force([0.0, 0.0, -300.0])  # far beyond what the shoulder can hold
    for _ in range(200):
        arm.set_velocity_commands(np.zeros(6))
        arm.step()
    lim = np.array(arm.cfg.arm.torque_limit)
    drive = arm.drive_torque
    assert np.all(np.abs(drive) <= lim + 1e-9)
    assert arm.saturations.sum() > 0
    sat = int(np.argmax(arm.saturations))
    assert abs(drive[sat]) == pytest.approx(lim[sat])
    assert np.linalg.norm(arm.qvel) > 0.05  # saturated: the load wins and the arm moves


def test_external_force_acts_at_the_grasp_point() -> None:
    arm = SimArm(SimConfig(tool="none"))
    arm.set_mode("velocity")
    f = np.array([5.0, -3.0, 4.0])
    arm.set_external_force(f)
    for _ in range(1500):
        arm.set_velocity_commands(np.zeros(6))
        arm.step()
    jac = np.zeros((3, arm.model.nv))
    mujoco.mj_jacSite(arm.model, arm.data, jac, None, arm.plant.ee_site)
    _, dtheta, _, tau = arm.state()
    assert np.abs(dtheta).max() < 1e-4
    assert tau == pytest.approx(-jac[:, :6].T @ f, abs=0.02)


@pytest.mark.parametrize("tool", ["none", "mop"])
def test_sensor_at_rest_reads_gravity(tool: str) -> None:
    arm = SimArm(SimConfig(tool=tool))
    arm.reset(np.array(arm.cfg.arm.home) + np.array([0.3, -0.2, 0.25, 0.4, -0.3, 0.2]))
    arm.set_mode("idle")
    arm.run(500)
    _theta, dtheta, tau_raw, tau = arm.state()
    assert np.abs(dtheta).max() < 1e-4
    g = _bias_at_rest(arm)
    assert np.abs(g).max() > 1.0  # a pose where gravity actually loads the joints
    assert np.all(np.abs(tau_raw - g) <= 0.01 * np.abs(g) + 1e-3), (tau_raw, g)
    assert np.abs(tau).max() < 1e-2
    assert arm.gravity_torque() == pytest.approx(g, abs=1e-9)


def test_sensor_noise_and_offset() -> None:
    off = [0.5, -0.2, 0.0, 0.1, 0.0, 0.0]
    arm = SimArm(SimConfig(tool="none", sensor_noise=[0.0, 0.05, 0, 0, 0, 0], sensor_offset=off, seed=3))
    arm.set_mode("idle")
    arm.run(300)
    readings = []
    for _ in range(1000):
        arm.step()
        readings.append(arm.state()[3])
    r = np.array(readings)
    assert r.mean(axis=0) == pytest.approx(off, abs=0.01)
    assert r[:, 1].std() == pytest.approx(0.05, rel=0.15)
    assert r[:, 0].std() < 1e-4


def _press_pad(arm: SimArm, speed: float, push_time: float) -> None:
    """Resolved-rate: move the pad straight down at `speed` (m/s) keeping the hand's orientation, until it has
    been in contact for `push_time` (s), then stop commanding motion and let the arm settle."""
    m, d = arm.model, arm.data
    jacp = np.zeros((3, m.nv))
    jacr = np.zeros((3, m.nv))
    twist = np.array([0.0, 0.0, -speed, 0.0, 0.0, 0.0])
    arm.set_mode("velocity")
    touched = 0
    for _ in range(4000):
        mujoco.mj_jac(m, d, jacp, jacr, arm.pad_position(), arm.contact.pad_body)
        J6 = np.vstack([jacp[:, :6], jacr[:, :6]])
        arm.set_velocity_commands(np.linalg.lstsq(J6, twist, rcond=None)[0])
        arm.step()
        if arm.in_contact():
            touched += 1
        if touched * arm.period >= push_time:
            break
    assert touched > 0, "the pad never reached the desk"
    for _ in range(1500):
        arm.set_velocity_commands(np.zeros(6))
        arm.step()


def test_pressed_mop_torque_is_minus_jacobian_transpose_force() -> None:
    arm = SimArm(SimConfig(mop_length=0.55))
    _press_pad(arm, speed=0.05, push_time=0.15)
    _, dtheta, _, tau = arm.state()
    assert np.abs(dtheta).max() < 1e-3
    assert arm.in_contact()
    F = arm.contact_force()
    assert F[2] > 3.0  # the desk pushes up on the pad
    assert np.hypot(F[0], F[1]) < arm.cfg.pad_friction * F[2] + 1e-9
    expected = -arm.pad_jacobian().T @ F
    assert np.linalg.norm(tau - expected) < 0.02 * np.linalg.norm(expected) + 0.02, (tau, expected)
    # The sponge carries the push: on the resting pad the desk's force along the handle balances the sponge's
    # spring and the pad's weight.
    axis = arm.ee_rotation()[:, 2]
    sponge = -arm.data.qpos[6]
    along = -(F @ axis) - arm.cfg.pad_mass * 9.81 * (axis @ np.array([0, 0, -1.0]))
    assert sponge * arm.cfg.pad_stiffness == pytest.approx(along, rel=0.05)


def test_watchdog_brakes_a_moving_arm() -> None:
    arm = SimArm(SimConfig(tool="none"))
    arm.set_mode("velocity")
    cmd = np.array([0.3, 0.3, -0.3, 0.4, 0.4, 0.4])
    for _ in range(300):
        arm.set_velocity_commands(cmd)
        arm.step()
    assert np.abs(arm.qvel - cmd).max() < 0.02
    t_last = arm.time
    while arm.time <= t_last + arm.cfg.watchdog_timeout + 1e-9:
        arm.step()
    assert arm.watchdog_trips == 6
    arm.run(100)
    assert np.abs(arm.qvel).max() < 1e-3
    # and it stays at rest
    arm.run(200)
    assert np.abs(arm.qvel).max() < 1e-3
    # a new command resumes motion
    for _ in range(200):
        arm.set_velocity_command(0, 0.2)
        arm.step()
    assert arm.qvel[0] == pytest.approx(0.2, rel=0.05)


def test_idle_holds_still() -> None:
    arm = SimArm(SimConfig(tool="none"))
    arm.set_mode("velocity")
    for _ in range(200):
        arm.set_velocity_command(1, 0.3)
        arm.step()
    arm.set_mode("idle")
    arm.set_velocity_command(1, 0.3)  # ignored while braked
    arm.run(150)
    assert np.abs(arm.qvel).max() < 1e-3


def test_mop_length_change_moves_the_pad() -> None:
    arm = SimArm(SimConfig(mop_length=0.48))
    arm.run(200)
    p0 = arm.pad_position()
    g0 = arm.gravity_torque()
    axis = arm.ee_rotation()[:, 2]
    arm.set_mop_length(0.53)
    assert arm.mop_length == 0.53
    assert arm.pad_position() - p0 == pytest.approx(0.05 * axis, abs=1e-6)
    assert not np.allclose(arm.gravity_torque(), g0)  # the handle's weight moved out
    arm.run(300)
    assert np.abs(arm.qvel).max() < 1e-3
    assert arm.state()[3] == pytest.approx(np.zeros(6), abs=1e-2)
    assert arm.gravity_torque() == pytest.approx(_bias_at_rest(arm), abs=1e-9)
    with pytest.raises(ValueError):
        arm.set_mop_length(2.0)


def test_hooks_run_before_each_step() -> None:
    arm = SimArm(SimConfig(tool="none"))
    seen: list[float] = []

    def hook(a: SimArm) -> None:
        seen.append(a.time)

    arm.add_hook(hook)
    arm.run(3)
    arm.remove_hook(hook)
    arm.run(2)
    assert seen == pytest.approx([0.0, 0.001, 0.002])
    assert arm.time == pytest.approx(0.005)


def test_registry() -> None:
    registry.clear()
    assert registry.get("slave") is None
    a = registry.create("slave", SimConfig(mop_length=0.5))
    assert registry.get_or_create("slave") is a
    b = registry.create("slave")
    assert b is not a and registry.get("slave") is b
    m = registry.get_or_create("master", SimConfig(tool="none"))
    assert m.cfg.tool == "none"
    registry.release("slave")
    assert registry.get("slave") is None
    registry.clear()
    assert registry.get("master") is None


def test_an_actuators_step_response_is_its_pid_loops_analytic_response() -> None:
    # The wrist's last joint, friction-free apart from its viscous term: J th'' + D th' = Kp (r - th) + Kd (r' - th'),
    # so th / r = (Kd s + Kp) / (J s^2 + (Kd + D) s + Kp), with J the mass matrix's diagonal (independent of the
    # gains, which come from the configured inertia). A step small enough not to saturate the derivative's kick.
    cfg = SimConfig(tool="none", coulomb=[0.0] * 6)
    arm = SimArm(cfg)
    arm.set_mode("position")
    j, step = 5, 0.0008
    J = arm.mass_matrix()[j, j]
    kd = cfg.servo_bandwidth * cfg.joint_inertia[j]
    kp = cfg.servo_integral * kd
    D = cfg.viscous[j]
    th0 = arm.qpos[j]
    arm.set_position_command(j, th0 + step)
    t, got = [], []
    for _ in range(300):
        arm.step()
        t.append(arm.time)
        got.append(arm.qpos[j] - th0)
    a, b, c = (kd + D) / J, kp / J, kd / J
    p1, p2 = np.roots([1.0, a, b]).astype(complex)
    tt = np.asarray(t)
    # partial fractions of (c s + b) / (s (s - p1) (s - p2))
    y = 1 + (c * p1 + b) / (p1 * (p1 - p2)) * np.exp(p1 * tt) + (c * p2 + b) / (p2 * (p2 - p1)) * np.exp(p2 * tt)
    expected = step * y.real
    assert np.abs(np.asarray(got) - expected).max() < 0.03 * step  # zero-order hold and coupling: under 3%
    assert arm.saturations[j] == 0
    assert abs(got[-1] - step) < 0.01 * step


def _pid_step(period: float, substeps: int, n: int, j: int = 5, step: float = 0.0008) -> tuple[np.ndarray, np.ndarray]:
    arm = SimArm(SimConfig(tool="none", coulomb=[0.0] * 6, control_period=period, substeps=substeps))
    arm.set_mode("position")
    th0 = arm.qpos[j]
    arm.set_position_command(j, th0 + step)
    t, got = [], []
    for _ in range(n):
        arm.step()
        t.append(arm.time)
        got.append(arm.qpos[j] - th0)
    assert arm.saturations[j] == 0
    return np.asarray(t), np.asarray(got)


def _pid_analytic(t: np.ndarray, J: float, kp: float, kd: float, D: float, step: float, width: float) -> np.ndarray:
    """J th'' + (Kd + D) th' = Kp (r - th) + Kd rho: r a step, rho (the loop's derivative reference, the target's
    rate over one host period) a pulse of area `step` and `width` s; the continuous-time response."""
    p1, p2 = np.roots([1.0, (kd + D) / J, kp / J]).astype(complex)

    def h(tt: np.ndarray) -> np.ndarray:  # unit-step response of 1 / (J s^2 + (Kd + D) s + Kp)
        u = np.maximum(tt, 0.0)
        y = 1 / (p1 * p2) + np.exp(p1 * u) / (p1 * (p1 - p2)) + np.exp(p2 * u) / (p2 * (p2 - p1))
        return np.where(tt > 0, y.real / J, 0.0)

    return step * (kp * h(t) + kd / width * (h(t) - h(t - width)))


def test_the_position_loop_ticks_at_1khz_whatever_the_host_period() -> None:
    # A 4 ms host period (RS-485) holds each target for four ticks of the actuators' 1 kHz loop. The analytic
    # responses at 1 ms and at 4 ms differ only by the derivative reference (the step's rate over one period: a
    # 1 ms or a 4 ms pulse of the same area); what the simulator adds to them (the zero-order hold of each tick,
    # the held joints' coupling) must be the same at both, since both run the same ticks on the same 0.5 ms physics.
    # Measured: the two residuals agree within 0.17 % of the step; one loop update per 4 ms period gave 6.6 %.
    cfg = SimConfig(tool="none")
    j, step = 5, 0.0008
    J = SimArm(cfg).mass_matrix()[j, j]
    kd = cfg.servo_bandwidth * cfg.joint_inertia[j]
    kp = cfg.servo_integral * kd
    t1, y1 = _pid_step(0.001, 2, 300)
    t4, y4 = _pid_step(0.004, 8, 75)
    np.testing.assert_allclose(t4, t1[3::4])
    a1 = _pid_analytic(t1, J, kp, kd, cfg.viscous[j], step, 0.001)
    a4 = _pid_analytic(t4, J, kp, kd, cfg.viscous[j], step, 0.004)
    assert np.abs(y4 - a4).max() < 0.03 * step  # the 1 ms test's bound
    assert np.abs((y4 - a4) - (y1 - a1)[3::4]).max() < 0.005 * step
    assert abs(y4[-1] - step) < 0.01 * step


@pytest.mark.parametrize("period", [0.001, 0.004])
def test_the_actuators_hold_their_last_target_when_commands_stop(period: float) -> None:
    arm = SimArm(SimConfig(tool="none", control_period=period, substeps=max(2, round(period / 0.0005))))
    arm.set_mode("position")
    target = arm.qpos + np.array([0.0, 0.02, -0.02, 0.03, 0.0, -0.03])
    for j in range(6):
        arm.set_position_command(j, float(target[j]))
    arm.run(round(1.5 / period))  # no command after the first: 1.5 s of silence
    np.testing.assert_allclose(arm.qpos, target, atol=2e-4)
    assert np.abs(arm.qvel).max() < 1e-4


@pytest.mark.parametrize("period", [0.001, 0.004])
def test_the_actuators_gains_are_the_configured_ones(period: float) -> None:
    # each constant from the documented formulas, per loop tick (1 ms whatever the host period)
    from kinova_bcil.drivers.sim.actuators import Gains

    cfg = SimConfig(control_period=period, substeps=8, servo_bandwidth=70.0, servo_integral=15.0,
                    position_integral=4.0, coulomb=[0.3, 0.2, 0.1, 0.05, 0.04, 0.03], coulomb_velocity=0.02)
    g = Gains.of(cfg)
    kv = [70.0 * J for J in TABLE_I_INERTIA]
    np.testing.assert_allclose(g.kv, kv, rtol=1e-15)
    np.testing.assert_allclose(g.kp, [15.0 * k for k in kv], rtol=1e-15)
    np.testing.assert_allclose(g.ki_tick, [15.0 * k * 0.001 for k in kv], rtol=1e-15)
    np.testing.assert_allclose(g.ki_pos_tick, [4.0 * 15.0 * k * 0.001 for k in kv], rtol=1e-15)
    assert g.inv_tick == pytest.approx(1000.0) and g.inv_vc == pytest.approx(50.0)
    assert g.torque_limit == list(cfg.arm.torque_limit) and g.velocity_limit == list(cfg.arm.velocity_limit)
    assert g.coulomb == cfg.coulomb
    # the loops read these very lists (the compiled loop takes lists of floats)
    assert all(type(x) is list and all(type(v) is float for v in x)
               for x in (g.kv, g.ki_tick, g.kp, g.ki_pos_tick, g.torque_limit, g.velocity_limit, g.coulomb))
