"""control/: each block against an analytic answer (numpy only)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from kinova_bcil.config import CalibrationConfig, GainsConfig
from kinova_bcil.control import (
    Admittance,
    BilateralController,
    DisturbanceObserver,
    LowPass,
    PositionOutput,
    PseudoDerivative,
    TorqueOutput,
    VelocityOutput,
    four_channel,
    make_output,
)

T = 1e-3
GAINS = GainsConfig()  # Table II
CAL = CalibrationConfig()  # Table I
J = CAL.arr("inertia")


def fit_sine(y: np.ndarray, t: np.ndarray, w: float) -> tuple[float, float]:
    """Gain and phase (rad) of y against sin(w t), by least squares on sin and cos."""
    A = np.stack([np.sin(w * t), np.cos(w * t)], axis=1)
    (c_s, c_c), *_ = np.linalg.lstsq(A, y, rcond=None)
    return math.hypot(c_s, c_c), math.atan2(c_c, c_s)


# ---------------------------------------------------------------- filters


def test_lowpass_dc_gain_is_one() -> None:
    lp = LowPass(20.0, T)
    lp.reset(0.0)
    x = np.full(6, 2.5)
    for _ in range(2000):  # 40 time constants
        y = lp.step(x)
    np.testing.assert_allclose(y, x, rtol=1e-12)


def test_lowpass_minus_3db_at_cutoff() -> None:
    g = 20.0
    lp = LowPass(g, T, shape=(1,))
    lp.reset(0.0)
    n = 4000
    t = np.arange(n) * T
    y = np.array([lp.step(np.array([math.sin(g * tk)]))[0] for tk in t])
    keep = t >= 1.0  # transient exp(-g t) < 2e-9
    gain, phase = fit_sine(y[keep], t[keep], g)
    # The discrete response differs from g/(s+g) by < 2e-5 in gain at w = g (see filters.py).
    assert 20 * math.log10(gain) == pytest.approx(-3.0103, abs=1e-3)
    # Phase: -pi/4 plus the zero-at-origin's lead of about w T / 2 = 0.01 rad.
    assert phase == pytest.approx(-math.pi / 4 + g * T / 2, abs=1e-3)


@pytest.mark.parametrize("w", [2.0, 10.0, 20.0, 60.0])
def test_pseudo_derivative_of_sine(w: float) -> None:
    g = GAINS.g
    pd = PseudoDerivative(g, T, shape=(1,))
    pd.reset(0.0, 0.0)
    n = 3000
    t = np.arange(n) * T
    y = np.array([pd.step(np.array([math.sin(w * tk)]))[0] for tk in t])
    keep = t >= 1.0  # transient exp(-g t) < 2e-9
    gain, phase = fit_sine(y[keep], t[keep], w)
    # Tolerances from the exact discrete response (filters.py): gain error < 1e-8, phase error about
    # g w T^2 / 12 < 1e-4 rad here; the bounds leave room for the fit, not for a discretisation error.
    assert gain == pytest.approx(g * w / math.hypot(g, w), rel=1e-6)
    assert phase == pytest.approx(math.pi / 2 - math.atan(w / g), abs=2e-4)


def test_pseudo_derivative_of_ramp_is_exact_slope() -> None:
    pd = PseudoDerivative(20.0, T)
    pd.reset(np.zeros(6), np.zeros(6))
    slope = np.linspace(-1.0, 1.0, 6)
    for k in range(1, 1001):
        y = pd.step(slope * k * T)
    # After 1 s (20 time constants) the derivative of a ramp is its slope: unit low-frequency gain.
    np.testing.assert_allclose(y, slope, atol=1e-8)


# ---------------------------------------------------------------- admittance


def test_admittance_step_response_matches_first_order_solution() -> None:
    M = GAINS.arr("M")
    w = GAINS.omega
    adm = Admittance(M, w, T)
    adm.reset(0.0)
    n = 500
    tau = np.ones(6)
    y = np.array([adm.step(tau).copy() for _ in range(n)])
    # Cycle k's command is the virtual mass's velocity at the end of the period it is held for: t = (k + 1) T.
    t = (np.arange(n) + 1)[:, None] * T
    final = 1.0 / (M * w)
    expected = final * (1.0 - np.exp(-w * t))
    assert np.max(np.abs(y - expected) / final) < 1e-3
    np.testing.assert_allclose(y, expected, rtol=1e-9)  # ZOH of a first-order lag is exact
    np.testing.assert_allclose(adm.D, w * M)


# ---------------------------------------------------------------- DOB


def test_dob_converges_to_constant_disturbance_with_its_time_constant() -> None:
    g = GAINS.g_dob
    dob = DisturbanceObserver(J, g, T)
    dob.reset(np.zeros(6))
    d = np.array([2.0, -5.0, 3.0, 1.0, -0.5, 0.7])  # J ddtheta = tau_motor - tau_dis (Ohnishi)
    n = 1000
    v = np.zeros(6)
    est = np.zeros((n, 6))
    for k in range(n):
        tau_motor = 0.3 * np.sin(5.0 * k * T) * np.ones(6)  # any known command
        v = v + T / J * (tau_motor - d)  # Euler step of the rigid body over this period
        est[k] = dob.step(tau_motor, v)
    t = (np.arange(n) + 1)[:, None] * T
    expected = d * (1.0 - np.exp(-g * t))  # g/(s+g) acting on a step
    # The observer is exact for a body integrated with the command held over each period (dob.py).
    np.testing.assert_allclose(est, expected * np.ones((n, 1)), atol=1e-9)
    # One time constant: 63 %.
    k_tc = round(1.0 / g / T) - 1
    np.testing.assert_allclose(est[k_tc], d * (1 - math.exp(-1.0)), rtol=1e-2)
    np.testing.assert_allclose(est[-1], d, rtol=1e-3)


def test_torque_output_makes_rigid_body_follow_tau_ref_despite_load() -> None:
    out = TorqueOutput(J, GAINS.g_dob, T)
    v = np.zeros(6)
    out.reset(np.zeros(6), v)
    load = np.array([-3.0, 8.0, -2.0, 1.5, -1.0, 0.5])  # unknown to the controller
    tau_ref = np.array([0.5, -0.3, 0.2, 0.1, -0.05, 0.08])
    n = 1500
    for _ in range(n):
        v_prev = v
        tau_cmd = out.step(tau_ref, np.zeros(6), v)
        v = v + T / J * (tau_cmd + load)  # the real body: J ddtheta = tau_cmd + load
    ddtheta = (v - v_prev) / T
    np.testing.assert_allclose(J * ddtheta, tau_ref, atol=1e-3 * np.max(np.abs(load)))
    np.testing.assert_allclose(out.tau_dis_hat, -load, rtol=1e-3)


# ---------------------------------------------------------------- output stages


def test_position_output_integrates_velocity_command() -> None:
    M = GAINS.arr("M")
    w = GAINS.omega
    out = PositionOutput(M, w, T, max_lead=None)
    theta0 = np.linspace(0.5, 3.0, 6)
    out.reset(theta0, np.zeros(6))
    tau = np.full(6, 0.02)
    n = 300
    for _ in range(n):
        cmd = out.step(tau, theta0, np.zeros(6))
    # theta_cmd = theta0 + T sum_k (1/(M w))(1 - a^(k+1)), a geometric sum.
    a = math.exp(-w * T)
    s = n - a * (1 - a**n) / (1 - a)
    np.testing.assert_allclose(cmd, theta0 + T * tau / (M * w) * s, rtol=1e-12)
    # And it approaches the continuous integral (t - (1 - exp(-w t))/w) / (M w) * tau.
    tn = n * T
    np.testing.assert_allclose(cmd - theta0, tau / (M * w) * (tn - (1 - math.exp(-w * tn)) / w), rtol=2e-2)


def test_position_output_lead_is_bounded_for_a_blocked_arm() -> None:
    out = PositionOutput(GAINS.arr("M"), GAINS.omega, T, max_lead=0.1)
    theta = np.zeros(6)
    out.reset(theta, np.zeros(6))
    for _ in range(5000):
        cmd = out.step(np.full(6, 5.0), theta, np.zeros(6))  # the arm never moves
    np.testing.assert_allclose(cmd, 0.1)


def test_make_output_modes() -> None:
    assert isinstance(make_output("velocity", GAINS, CAL, T), VelocityOutput)
    assert isinstance(make_output("torque", GAINS, CAL, T), TorqueOutput)
    assert isinstance(make_output("position", GAINS, CAL, T), PositionOutput)
    with pytest.raises(ValueError, match="unknown output mode"):
        make_output("current", GAINS, CAL, T)  # type: ignore[arg-type]


@pytest.mark.parametrize("mode", ["velocity", "torque", "position"])
def test_a_two_arm_stage_is_two_one_arm_stages_and_its_rows_share_the_state(mode: str) -> None:
    rng = np.random.default_rng(4)
    both = make_output(mode, GAINS, CAL, T, arms=2)  # type: ignore[arg-type]
    one = [make_output(mode, GAINS, CAL, T) for _ in range(2)]  # type: ignore[arg-type]
    th0, dth0 = rng.normal(size=(2, 6)), rng.normal(size=(2, 6))
    both.reset(th0, dth0)
    for i in range(2):
        one[i].reset(th0[i], dth0[i])
    for _ in range(50):
        tau, th, dth = rng.normal(size=(3, 2, 6))
        out = both.step(tau, th, dth)
        for i in range(2):
            np.testing.assert_array_equal(out[i], one[i].step(tau[i], th[i], dth[i]))
    # a row stepped on its own advances the block's state, exactly as its one-arm twin
    row = both.row(1)
    for _ in range(5):
        tau, th, dth = rng.normal(size=(3, 6))
        np.testing.assert_array_equal(row.step(tau, th, dth), one[1].step(tau, th, dth))
    tau, th, dth = rng.normal(size=(3, 2, 6))
    np.testing.assert_array_equal(both.step(tau, th, dth)[1], one[1].step(tau[1], th[1], dth[1]))


def test_filter_rows_are_views_of_the_stacked_state() -> None:
    pd = PseudoDerivative(20.0, T, (2, 6))
    lp = LowPass(20.0, T, (2, 6))
    pd.reset(np.zeros((2, 6)))
    lp.reset(np.zeros((2, 6)))
    pd_row, lp_row = pd.row(0), lp.row(0)
    pd_row.step(np.ones(6))
    lp_row.step(np.ones(6))
    np.testing.assert_array_equal(pd.y[0], pd_row.y)
    np.testing.assert_array_equal(pd.y[1], 0.0)
    np.testing.assert_array_equal(lp.y[0], lp_row.y)
    assert pd.y[0, 0] > 0 and lp.y[0, 0] > 0


def test_controller_step_and_step_slave_share_the_slaves_state() -> None:
    # switching from teleoperation to the autonomous law mid-run continues the slave's filters
    rng = np.random.default_rng(5)
    a, b = BilateralController(GAINS, CAL, T), BilateralController(GAINS, CAL, T)
    x = rng.normal(size=(6, 6))
    a.reset(x[0], x[1], x[3], x[4])
    b.reset(x[0], x[1], x[3], x[4])
    for _ in range(20):
        x = rng.normal(size=(6, 6))
        a.step(*x)
        b.step(*x)
    out_a = a.step_slave(*x)
    # the same slave step computed from a's own slave filters, built by hand
    dth_s = b.pd_s.step(np.array(x[3]))
    tau_ref = b._law(np.array(x[3]), dth_s, x[0], x[1], x[2] + x[5])
    np.testing.assert_array_equal(out_a.tau_ref_s, tau_ref)
    np.testing.assert_array_equal(out_a.cmd_s, b.out_s.step(tau_ref, np.array(x[3]), dth_s))


def _pair(seed: int) -> tuple[BilateralController, BilateralController, np.random.Generator]:
    rng = np.random.default_rng(seed)
    a, b = BilateralController(GAINS, CAL, T), BilateralController(GAINS, CAL, T)
    x = rng.normal(size=(6, 6))
    a.reset(x[0], x[1], x[3], x[4])
    b.reset(x[0], x[1], x[3], x[4])
    return a, b, rng


def test_step_shared_with_no_share_is_teleoperation_exactly() -> None:
    a, b, rng = _pair(11)
    for _ in range(30):
        x = rng.normal(size=(6, 6))
        hat = tuple(rng.normal(size=(3, 6)))
        oa, ob = a.step_shared(*x, hat, 0.0), b.step(*x)
        for f in ("tau_ref_m", "tau_ref_s", "cmd_m", "cmd_s"):
            np.testing.assert_array_equal(getattr(oa, f), getattr(ob, f))


def test_step_shared_with_the_whole_share_is_plays_law_on_the_slave() -> None:
    # share 1: the slave's command is eq. (8)'s from the prediction, the master's still teleoperation's
    a, b, rng = _pair(12)
    c, _, _ = _pair(12)
    for _ in range(30):
        x = rng.normal(size=(6, 6))
        hat = tuple(rng.normal(size=(3, 6)))
        oa = a.step_shared(*x, hat, 1.0)
        ob = b.step_slave(*hat, x[3], x[4], x[5])
        oc = c.step(*x)
        np.testing.assert_allclose(oa.tau_ref_s, ob.tau_ref_s, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(oa.cmd_s, ob.cmd_s, rtol=1e-12, atol=1e-12)
        np.testing.assert_array_equal(oa.tau_ref_m, oc.tau_ref_m)
        np.testing.assert_array_equal(oa.cmd_m, oc.cmd_m)


def test_step_shared_mixes_the_slaves_reference_linearly() -> None:
    # the law is linear in the master's responses: share w gives (1 - w) of teleoperation's plus w of play's
    x = np.random.default_rng(13).normal(size=(6, 6))
    hat = tuple(np.random.default_rng(14).normal(size=(3, 6)))
    outs = []
    for w in (0.0, 0.3, 1.0):
        a, _, _ = _pair(15)
        outs.append(a.step_shared(*x, hat, w).tau_ref_s)
    np.testing.assert_allclose(outs[1], 0.7 * outs[0] + 0.3 * outs[2], rtol=1e-12, atol=1e-12)


# ---------------------------------------------------------------- bilateral law


def test_four_channel_by_hand() -> None:
    Jv = np.array([1.0, 2.0, 0.5, 1.0, 1.0, 1.0])
    kp = np.array([9.0, 16.0, 4.0, 1.0, 1.0, 1.0])
    kd = np.array([6.0, 8.0, 4.0, 1.0, 1.0, 1.0])
    kf = np.array([0.1, 0.05, 0.2, 0.0, 1.0, 1.0])
    th_m = np.array([0.10, 1.0, -0.2, 0.0, 0.0, 0.0])
    th_s = np.array([0.05, 1.1, -0.2, 0.0, 0.0, 0.0])
    dth_m = np.array([0.0, 0.2, 1.0, 0.0, 0.0, 0.0])
    dth_s = np.array([0.1, 0.0, 0.5, 0.0, 0.0, 0.0])
    tau_m = np.array([-2.0, 1.0, 0.0, 0.0, -1.0, 0.0])
    tau_s = np.array([1.0, 1.0, 4.0, 0.0, 0.0, 0.0])
    # joint 0, master: 1 * (9 * (0.05 - 0.10) + 6 * (0.1 - 0.0)) - 0.1 * (-2 + 1) = -0.45 + 0.6 + 0.1 = 0.25
    # joint 1, master: 2 * (16 * 0.1 + 8 * (-0.2)) - 0.05 * 2 = 0 - 0.1 = -0.1
    # joint 2, master: 0.5 * (0 + 4 * (-0.5)) - 0.2 * 4 = -1.0 - 0.8 = -1.8
    # joint 4, master: -1 * (-1) = 1 (force channel alone: a push along + moves the master along +)
    expected_m = np.array([0.25, -0.1, -1.8, 0.0, 1.0, 0.0])
    # slave: position terms flip sign, force term is the same
    # joint 0: -(-0.45 + 0.6) + 0.1 = -0.05; joint 1: 0 - 0.1; joint 2: 1.0 - 0.8 = 0.2; joint 4: 1
    expected_s = np.array([-0.05, -0.1, 0.2, 0.0, 1.0, 0.0])
    tau_ref_m = four_channel(Jv, kp, kd, kf, th_m, dth_m, tau_m, th_s, dth_s, tau_s)
    tau_ref_s = four_channel(Jv, kp, kd, kf, th_s, dth_s, tau_s, th_m, dth_m, tau_m)
    np.testing.assert_allclose(tau_ref_m, expected_m, atol=1e-12)
    np.testing.assert_allclose(tau_ref_s, expected_s, atol=1e-12)


def test_controller_step_matches_law_with_arm_velocity() -> None:
    ctl = BilateralController(GAINS, CAL, T, velocity_source="arm")
    rng = np.random.default_rng(0)
    th_m, th_s, dth_m, dth_s, tau_m, tau_s = rng.normal(size=(6, 6))
    ctl.reset(th_m, np.zeros(6), th_s, np.zeros(6))
    out = ctl.step(th_m, dth_m, tau_m, th_s, dth_s, tau_s)
    kp, kd, kf = GAINS.arr("kp"), GAINS.arr("kd"), GAINS.arr("kf")
    np.testing.assert_allclose(out.tau_ref_m, four_channel(J, kp, kd, kf, th_m, dth_m, tau_m, th_s, dth_s, tau_s))
    np.testing.assert_allclose(out.tau_ref_s, four_channel(J, kp, kd, kf, th_s, dth_s, tau_s, th_m, dth_m, tau_m))
    np.testing.assert_array_equal(out.res_m.dtheta, dth_m)
    # First admittance step from rest: (1 - a) / (M omega) tau_ref.
    a = math.exp(-GAINS.omega * T)
    np.testing.assert_allclose(out.cmd_m, (1 - a) / (GAINS.arr("M") * GAINS.omega) * out.tau_ref_m)
    # Outputs are fresh arrays: the next step must not overwrite them.
    kept = out.cmd_m.copy()
    ctl.step(th_m, dth_m, tau_m, th_s, dth_s, tau_s)
    np.testing.assert_array_equal(out.cmd_m, kept)


def test_controller_pseudo_velocity_is_used_by_default() -> None:
    ctl = BilateralController(GAINS, CAL, T)
    z = np.zeros(6)
    ctl.reset(z, z, z, z)
    theta = np.full(6, 1e-3)
    out = ctl.step(theta, np.full(6, 99.0), z, z, z, z)  # the arm's dtheta is ignored
    b = (1 - math.exp(-GAINS.g * T)) / T
    np.testing.assert_allclose(out.res_m.dtheta, b * 1e-3)
    np.testing.assert_allclose(out.res_s.dtheta, 0.0)


def test_step_slave_uses_the_prediction_as_given() -> None:
    ctl = BilateralController(GAINS, CAL, T)
    z = np.zeros(6)
    ctl.reset(z, z, z, z)
    th_hat = np.full(6, 0.2)
    dth_hat = np.full(6, 0.5)
    tau_hat = np.full(6, -1.0)
    tau_s = np.full(6, 0.3)
    tau_ref_s, cmd_s, res_s = ctl.step_slave(th_hat, dth_hat, tau_hat, z, z, tau_s)
    kp, kd, kf = GAINS.arr("kp"), GAINS.arr("kd"), GAINS.arr("kf")
    # The slave is at rest and its pseudo-derivative sees no motion, so dtheta_s = 0; dtheta_m_hat is used as is.
    np.testing.assert_allclose(tau_ref_s, J * (kp * 0.2 + kd * 0.5) - kf * (-1.0 + 0.3))
    np.testing.assert_array_equal(res_s.dtheta, z)
    assert cmd_s.shape == (6,)


def _simulate_pair(
    ctl: BilateralController, th_m: np.ndarray, th_s: np.ndarray, seconds: float, push: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Two ideal velocity-following arms (dtheta = dtheta_cmd); the operator's push reads as tau_m = -push."""
    z = np.zeros(6)
    ctl.reset(th_m, z, th_s, z)
    dth_m = z.copy()
    dth_s = z.copy()
    err = []
    for _ in range(round(seconds / T)):
        out = ctl.step(th_m, dth_m, -push, th_s, dth_s, z)
        dth_m, dth_s = out.cmd_m, out.cmd_s
        th_m = th_m + dth_m * T
        th_s = th_s + dth_s * T
        err.append(th_m - th_s)
    return th_m, th_s, np.array(err)


def test_closed_loop_position_error_decays() -> None:
    ctl = BilateralController(GAINS, CAL, T)
    th_m0 = np.array([3.1, 3.5, 1.0, 4.2, 1.4, 1.3])
    th_s0 = th_m0 - np.array([0.05, -0.05, 0.05, 0.05, -0.05, 0.05])
    th_m, th_s, err = _simulate_pair(ctl, th_m0, th_s0, 25.0, np.zeros(6))
    # Slowest joint (3): s^2 + (omega + 2 J Kd / M) s + 2 J Kp / M has a root near -0.24 rad/s: heavy, as the
    # paper says, but it decays.
    assert np.all(np.abs(err[-1]) < 1e-3)
    assert np.all(np.abs(np.diff(np.abs(err[-2000:]), axis=0)) < 1e-5)  # smooth, no oscillation left
    # With no forces the common mode does not move: the position channels cancel in tau_ref_m + tau_ref_s.
    np.testing.assert_allclose(th_m + th_s, th_m0 + th_s0, atol=1e-9)


def test_closed_loop_master_moves_with_the_push_and_slave_follows() -> None:
    ctl = BilateralController(GAINS, CAL, T)
    th0 = np.array([3.1, 3.5, 1.0, 4.2, 1.4, 1.3])
    push = np.array([1.0, -2.0, 1.0, 0.5, -0.5, 0.5])  # Nm along +theta on the master's links
    th_m, th_s, _ = _simulate_pair(ctl, th0.copy(), th0.copy(), 1.0, push)
    moved_m = th_m - th0
    moved_s = th_s - th0
    assert np.all(np.sign(moved_m) == np.sign(push))
    assert np.all(np.sign(moved_s) == np.sign(push))
    assert np.all(np.abs(moved_m) > 1e-3)


def test_position_mode_with_ideal_position_arms_reproduces_velocity_mode() -> None:
    th_m0 = np.array([3.1, 3.5, 1.0, 4.2, 1.4, 1.3])
    th_s0 = th_m0 - 0.03
    ref_m, ref_s, _ = _simulate_pair(BilateralController(GAINS, CAL, T), th_m0, th_s0, 2.0, np.zeros(6))
    ctl = BilateralController(GAINS, CAL, T, mode="position")
    z = np.zeros(6)
    ctl.reset(th_m0, z, th_s0, z)
    th_m, th_s, v_m, v_s = th_m0, th_s0, z, z
    for _ in range(round(2.0 / T)):
        out = ctl.step(th_m, v_m, z, th_s, v_s, z)
        v_m, v_s = (out.cmd_m - th_m) / T, (out.cmd_s - th_s) / T
        th_m, th_s = out.cmd_m, out.cmd_s  # the arm reaches each position command within the period
    np.testing.assert_allclose(th_m, ref_m, atol=1e-9)
    np.testing.assert_allclose(th_s, ref_s, atol=1e-9)


def test_torque_mode_closed_loop_with_loads() -> None:
    # The original method: rigid bodies under DOB acceleration control, an unknown constant load on each;
    # the error dynamics are s^2 + 2 Kd s + 2 Kp (no admittance filter), so 5 s is plenty.
    ctl = BilateralController(GAINS, CAL, T, mode="torque")
    z = np.zeros(6)
    th_m = np.full(6, 1.0)
    th_s = np.full(6, 0.98)
    ctl.reset(th_m, z, th_s, z)
    v_m = z.copy()
    v_s = z.copy()
    for _ in range(round(5.0 / T)):
        out = ctl.step(th_m, v_m, z, th_s, v_s, z)
        v_m = v_m + T / J * (out.cmd_m + 1.0)
        v_s = v_s + T / J * (out.cmd_s - 1.0)
        th_m = th_m + v_m * T
        th_s = th_s + v_s * T
    assert np.all(np.abs(th_m - th_s) < 1e-3)
