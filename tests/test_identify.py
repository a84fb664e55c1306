"""bcil identify on the simulator: J against MuJoCo's mass matrix, friction against the configured values,
repeatability across noise seeds, refusals before the arm moves, and the CLI end to end."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from kinova_bcil.calibration import (
    ExcitationSpec,
    check_plan,
    identify_gravity,
    identify_run,
    plan_joint,
    run_excitation,
)
from kinova_bcil.calibration.identify import JointFit
from kinova_bcil.calibration.poses import PoseSpec
from kinova_bcil.cli.identify_cmd import identify
from kinova_bcil.config import ArmConfig, CalibrationConfig, TransportConfig, load_yaml
from kinova_bcil.drivers.sim import registry
from kinova_bcil.drivers.sim.bus import KinovaSimBus
from kinova_bcil.drivers.sim.config import SimConfig
from kinova_bcil.errors import ReplyTimeout, SafetyError

NOISE = 0.05  # Nm
CH = "identify-test"
SPEC = ExcitationSpec.model_validate({"duration": 20.0})


def _run(seed: int) -> tuple[list[JointFit], np.ndarray, SimConfig]:
    registry.clear()
    cfg = SimConfig(tool="none", sensor_noise=[NOISE] * 6, sensor_offset=[0.2] * 6, seed=seed)
    tcfg = TransportConfig(interface="kinova-sim", channel=CH)
    # the gravity model from the static poses, on an arm of its own: the excitation below then sees the noise
    # stream these bounds were measured with (D on joints 3-5 is only ~1.5 standard errors inside its bound)
    registry.create(CH, cfg)
    gravity = identify_gravity(run_excitation(tcfg, [], poses=PoseSpec()))
    registry.clear()
    arm = registry.create(CH, cfg)
    M = arm.mass_matrix()  # at the excitation pose: each joint returns to it, and M_ii does not depend on theta_i
    s = run_excitation(tcfg, range(6), SPEC)
    fits = identify_run(s, gravity=gravity.torque)  # the static poses' gravity out of every joint's torque
    registry.clear()
    return fits, np.diag(M), cfg


@pytest.fixture(scope="module")
def runs() -> tuple[tuple[list[JointFit], np.ndarray, SimConfig], tuple[list[JointFit], np.ndarray, SimConfig]]:
    return _run(0), _run(1)


@pytest.mark.slow
@pytest.mark.parametrize("joint", range(6))
def test_inertia_within_5_percent_of_mujoco(runs, joint: int) -> None:  # type: ignore[no-untyped-def]
    fits, Mdiag, _ = runs[0]
    f = fits[joint]
    assert abs(f.J / Mdiag[joint] - 1) < 0.05, (f.J, Mdiag[joint])
    assert f.r2 > 0.99


@pytest.mark.slow
@pytest.mark.parametrize("joint", range(6))
def test_viscous_within_10_percent(runs, joint: int) -> None:  # type: ignore[no-untyped-def]
    fits, _, cfg = runs[0]
    f = fits[joint]
    assert abs(f.D / cfg.viscous[joint] - 1) < 0.10, (f.D, cfg.viscous[joint], f.stderr["D"])


@pytest.mark.slow
@pytest.mark.parametrize("joint", range(6))
def test_two_seeds_agree_within_standard_errors(runs, joint: int) -> None:  # type: ignore[no-untyped-def]
    a, b = runs[0][0][joint], runs[1][0][joint]
    for p in ("J", "D", "Fc"):
        tol = 3 * np.hypot(a.stderr[p], b.stderr[p])
        assert abs(getattr(a, p) - getattr(b, p)) < tol, (p, getattr(a, p), getattr(b, p), tol)


def test_check_plan_names_joint_and_limit() -> None:
    arm = ArmConfig.model_validate({})
    fast = ExcitationSpec.model_validate({"speed_fraction": 1.5})
    v = check_plan(plan_joint(2, arm.home, arm, fast, 0.001), arm)
    assert any("joint 2" in x and "speed limit" in x for x in v)
    near = list(arm.home)
    near[1] = arm.joint_lower[1] + arm.joint_margin + 0.01  # start right by the lower limit
    v = check_plan(plan_joint(1, near, arm, SPEC, 0.001), arm)
    assert any("joint 1" in x and "joint limits" in x for x in v)
    assert check_plan(plan_joint(3, arm.home, arm, SPEC, 0.001), arm) == []


def test_unsafe_plan_refused_before_the_arm_moves() -> None:
    arm = registry.create(CH, SimConfig(tool="none"))
    q0 = arm.qpos
    with pytest.raises(SafetyError, match=r"joint 0: .*speed limit"):
        run_excitation(TransportConfig(interface="kinova-sim", channel=CH), [0, 1],
                       ExcitationSpec.model_validate({"speed_fraction": 1.2}))
    assert arm.step_count == 0  # no period passed: not one command reached the actuators
    assert np.max(np.abs(arm.qpos - q0)) < 1e-9
    assert np.max(np.abs(arm.qvel)) < 1e-9


def test_silent_arm_gives_one_line_and_no_file(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    registry.create(CH, SimConfig(tool="none"))
    monkeypatch.setattr(KinovaSimBus, "_answer", lambda self, msg: [])  # the actuators never answer
    with pytest.raises(ReplyTimeout):
        run_excitation(TransportConfig(interface="kinova-sim", channel=CH), [0], SPEC)
    out = tmp_path / "cal.yaml"
    r = CliRunner().invoke(identify, ["--channel", CH, "--joints", "0", "--duration", "4", "--out", str(out)])
    assert r.exit_code == 1
    assert "did not answer" in r.output or "no answer" in r.output
    assert len(r.output.strip().splitlines()) == 1
    assert not out.exists() and list(tmp_path.iterdir()) == []


def test_unwritable_output_refused_before_the_arm_moves(tmp_path: Path) -> None:
    arm = registry.create(CH, SimConfig(tool="none"))
    out = tmp_path / "missing" / "cal.yaml"
    r = CliRunner().invoke(identify, ["--channel", CH, "--joints", "0", "--duration", "4", "--out", str(out)])
    assert r.exit_code == 1
    assert "cannot write" in r.output and len(r.output.strip().splitlines()) == 1
    assert arm.time == 0.0  # the bus was never opened: not one control period ran
    assert not out.exists() and list(tmp_path.iterdir()) == []


def test_cli_end_to_end_writes_a_loadable_calibration(tmp_path: Path) -> None:
    out = tmp_path / "cal.yaml"
    r = CliRunner().invoke(
        identify, ["--channel", CH, "--joints", "0,5", "--duration", "6", "--poses", "6", "--out", str(out), "--quiet"]
    )
    assert r.exit_code == 0, r.output
    cal = load_yaml(out, CalibrationConfig)
    truth = SimConfig().joint_inertia
    assert abs(cal.inertia[0] / truth[0] - 1) < 0.05 and abs(cal.inertia[5] / truth[5] - 1) < 0.05
    assert cal.inertia[1] == 1.32 and cal.inertia_stderr is not None and cal.inertia_stderr[1] == float("inf")
    assert cal.excitation is not None and cal.excitation["joints"] == [0, 5]
    assert cal.r2 is not None and cal.r2[0] > 0.99
    assert "J kg m^2" in r.output and "wrote" in r.output
    assert [p.name for p in tmp_path.iterdir()] == ["cal.yaml"]


def test_friction_a_free_fit_puts_below_zero_is_held_at_zero() -> None:
    """A free least-squares fit can put D or Fc below zero where the run pins it down poorly (seen: D = -0.003 +-
    0.033 on joint 5 of a 3 s excitation at 10 ms, which the calibration then refused as unexpected); the fit holds
    such a parameter at 0, refits the rest, and says what the free fit gave. A synthetic joint whose friction
    pushes the wrong way is the case with a known answer: the free values are the negative truth."""
    from kinova_bcil.calibration.identify import identify_joint

    T, n = 0.001, 20001
    t = np.arange(n) * T
    w = 2 * np.pi * 0.2 * np.array([1, 2, 3, 5, 8, 13])
    v = (np.cos(np.outer(t, w) + np.arange(6)) * 0.3).sum(axis=1) * np.sin(np.pi * t / t[-1]) ** 2
    th = 0.3 + np.concatenate([[0.0], np.cumsum((v[1:] + v[:-1]) / 2 * T)])
    vm = np.r_[v[0], (v[1:] + v[:-1]) / 2]
    acc = np.r_[0.0, np.diff(v) / T]
    for D, Fc in ((-0.05, 0.05), (0.05, -0.05), (-0.05, -0.05)):
        f = identify_joint(th, v, 0.3 * acc + D * vm + Fc * np.sign(vm) + 0.2, T, gravity=np.zeros(n))
        assert f.D >= 0 and f.Fc >= 0, (D, Fc, f)
        assert all(getattr(f, k) == 0.0 for k in f.held_at_zero)
        if D < 0 and Fc < 0:  # both below zero in the free fit, each with its truth
            assert f.held_at_zero == pytest.approx({"D": D, "Fc": Fc}, rel=0.05)
        else:  # the negative one first, with its truth; the other may follow (sign(v) and v are correlated)
            k, x = ("D", D) if D < 0 else ("Fc", Fc)
            assert f.held_at_zero[k] == pytest.approx(x, rel=0.05)
        assert abs(f.J / 0.3 - 1) < 0.05, f.J
    good = identify_joint(th, v, 0.3 * acc + 0.05 * vm + 0.05 * np.sign(vm) + 0.2, T, gravity=np.zeros(n))
    assert good.held_at_zero == {} and abs(good.D / 0.05 - 1) < 0.01


def test_sensor_delay_matches_zero_order_hold_torque() -> None:
    # Synthetic joint whose torque row k balances the motion over [t_{k-1}, t_k] (ZOH), gravity with a steep
    # slope: the default timing recovers D, a torque taken as simultaneous with the state does not.
    from kinova_bcil.calibration.identify import identify_joint

    T, n = 0.001, 20001
    t = np.arange(n) * T
    w = 2 * np.pi * 0.2 * np.array([1, 2, 3, 5, 8, 13])
    v = (np.cos(np.outer(t, w) + np.arange(6)) * 0.3).sum(axis=1) * np.sin(np.pi * t / t[-1]) ** 2
    th = 0.3 + np.concatenate([[0.0], np.cumsum((v[1:] + v[:-1]) / 2 * T)])
    J, D, Fc, G = 0.3, 0.05, 0.05, 20.0
    vm, thm = np.r_[v[0], (v[1:] + v[:-1]) / 2], np.r_[th[0], (th[1:] + th[:-1]) / 2]
    tau = J * np.r_[0.0, np.diff(v) / T] + D * vm + Fc * np.sign(vm) + G * np.sin(thm) + 0.2
    good = identify_joint(th, v, tau, T, gravity=G * np.sin(th))
    late = identify_joint(th, v, tau, T, gravity=G * np.sin(th), sensor_delay=0.0)
    assert abs(good.D / D - 1) < 0.01 and abs(good.J / J - 1) < 0.01, (good.D, good.J)
    assert abs(late.D / D - 1) > 0.05, late.D  # G cos(theta) T/2 = 0.01 Nm s/rad lands on D
