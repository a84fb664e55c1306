"""Gravity identification over static poses: the base-parameter regressor against MuJoCo's own gravity, the fit on
exact readings, `bcil identify` recovering a payload the nominal model lacks (on the simulator and through the fake
Kinova SDK) at poses it did not read, the calibration file's round trip, and the refusals, each one line."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner, Result
from test_gravity import rne_gravity  # the simulator's own gravity torque: the truth

from kinova_bcil.calibration.gravity_base import GravityFitError, fit_static
from kinova_bcil.calibration.poses import PoseSpec, hand_points, plan_poses
from kinova_bcil.cli.main import cli
from kinova_bcil.config import ArmConfig, CalibrationConfig, default_path, dump_yaml, load_yaml, save_yaml
from kinova_bcil.drivers.gravity import ArmGravity
from kinova_bcil.drivers.kinova_sdk.fake import build, fake_sdk, find_compiler, sdk_dir_of
from kinova_bcil.drivers.model import gravity_basis, gravity_regressor, nominal_mass_params
from kinova_bcil.drivers.sim import registry
from kinova_bcil.drivers.sim.config import SimConfig

CH = "gravity-identify"
ARM = ArmConfig()
# a start pose with the mop clear of the desk (the simulator's home rests the pad on it)
START = (np.array(ARM.home) + np.array([0.0, -0.2, 0.3, 0.0, 0.0, 0.0])).tolist()
# a mop the nominal model was not built for: longer, and twice as heavy in handle and pad
PAYLOAD = {"tool": "mop", "mop_length": 0.62, "mop_mass": 0.25, "pad_mass": 0.10}


def _held_out(theta0: list[float], reach: float, tool_length: float, n: int = 200) -> np.ndarray:
    """Poses the identification did not read, in the region it may visit (another seed, the same bounds)."""
    th0 = np.asarray(theta0)
    lo, hi = th0 - reach, th0 + reach
    lo[0] = hi[0] = th0[0]
    cand = np.random.default_rng(77).uniform(lo, hi, (4 * n, 6))
    z0 = hand_points(th0[None], tool_length)[0, :, 2].min()
    keep = hand_points(cand, tool_length)[:, :, 2].min(axis=1) >= z0
    return cand[keep][:n]


def _worst_error(model: ArmGravity, truth: np.ndarray, theta: np.ndarray) -> tuple[float, np.ndarray]:
    """Worst joint's largest error as a fraction of that joint's largest gravity torque (joints above 0.5 Nm),
    and every joint's largest error (Nm)."""
    err = np.abs(np.array([model(q) for q in theta]) - truth).max(axis=0)
    scale = np.abs(truth).max(axis=0)
    loaded = scale > 0.5
    return float((err[loaded] / scale[loaded]).max()), err


def _one_line_error(r: Result, needle: str) -> None:
    """Non-zero exit, no traceback, and the reason in one line: the last, after click's usage lines if any."""
    lines = [ln for ln in r.output.splitlines() if ln.strip()]
    assert r.exit_code != 0 and "Traceback" not in r.output, r.output
    assert lines and lines[-1].startswith("Error:") and needle in lines[-1], r.output
    assert all(ln.startswith(("Usage:", "Try ")) for ln in lines[:-1]), r.output


def test_base_regressor_times_base_parameters_is_mujocos_gravity() -> None:
    rng = np.random.default_rng(11)
    basis = gravity_basis()
    theta = rng.uniform(-np.pi, np.pi, (60, 6))
    for _ in range(3):  # known link parameters, none of them the nominal ones
        pi = np.column_stack([rng.uniform(0.1, 2.0, 6), rng.normal(0.0, 0.1, (6, 3))])
        truth = np.array([ArmGravity(mass_params=pi)(q) for q in theta])  # MuJoCo's RNE of bodies carrying pi
        assert np.abs(truth).max() > 3.0
        assert np.abs(basis.regressor(theta) @ basis.project(pi) - truth).max() < 1e-9
        # the link parameters the calibration stores for those base parameters give the same torques
        full = basis.full(basis.project(pi), nominal_mass_params())
        assert np.abs(np.array([ArmGravity(mass_params=full)(q) for q in theta]) - truth).max() < 1e-9
    # minimal and complete: the base columns are independent, and the full regressor has no more rank
    Y = gravity_regressor(theta).reshape(-1, 24)
    assert np.linalg.matrix_rank(basis.regressor(theta).reshape(-1, len(basis.base))) == len(basis.base)
    assert np.linalg.matrix_rank(Y) == len(basis.base)


def test_static_fit_recovers_base_parameters_and_offsets_from_readings() -> None:
    rng = np.random.default_rng(12)
    basis = gravity_basis()
    pi = nominal_mass_params(rng.uniform(0.8, 1.2, 6))
    offsets = rng.normal(0.0, 0.3, 6)
    plan = plan_poses(ARM.home, ARM, PoseSpec(poses=20), 0.001)
    # 0.005 Nm per pose: 0.05 Nm of sensor noise averaged over a 0.5 s hold at 1 kHz is 0.002 Nm
    tau = basis.regressor(plan.targets) @ basis.project(pi) + offsets + rng.normal(0.0, 0.005, (20, 6))
    fit = fit_static(plan.targets, tau)
    assert np.all(np.abs(fit.values - basis.project(pi)) < 4 * fit.stderr + 1e-9), (fit.values, fit.stderr)
    assert np.all(np.abs(fit.sensor_offset - offsets) < 4 * fit.offset_stderr), (fit.sensor_offset, offsets)
    # over a bounded region a joint's offset and its gravity are partly alike (joint 1's most), but the torque
    # the host subtracts is right at poses of that region the fit did not read
    other = _held_out(list(ARM.home), 0.8, 0.0)
    want = basis.regressor(other) @ basis.project(pi)
    assert np.abs(fit.torque(other) - want).max() < 0.05
    assert np.abs(fit.torque(other) - want).max() / np.abs(want).max() < 0.01
    assert 0.0025 < fit.residual_rms < 0.0075  # the noise put in, less the fitted degrees of freedom
    with pytest.raises(GravityFitError, match="take at least 6 poses"):
        fit_static(plan.targets[:4], tau[:4])
    with pytest.raises(GravityFitError, match="do not determine the base parameters"):
        fit_static(np.repeat(plan.targets[:1], 20, axis=0), np.repeat(tau[:1], 20, axis=0))


@pytest.mark.slow
def test_bcil_identify_recovers_a_payload_the_nominal_model_lacks(tmp_path: Path) -> None:
    cfg = SimConfig(**PAYLOAD, initial_pose=START, sensor_noise=[0.05] * 6, sensor_offset=[0.2] * 6)
    registry.create(CH, cfg)
    out = tmp_path / "cal.yaml"
    r = CliRunner().invoke(cli, ["identify", "--interface", "kinova-sim", "--channel", CH, "--joints", "none",
                                 "--poses", "12", "--tool", "mop", "--mop-length", "0.62", "--out", str(out),
                                 "--quiet"])
    assert r.exit_code == 0, r.output
    assert "base parameters over 12 static poses (mop 0.62 m)" in r.output
    cal = load_yaml(out, CalibrationConfig)
    assert cal.gravity is not None and cal.gravity.kind == "base-parameters" and cal.gravity.tool == "mop"
    theta = _held_out(START, 0.8, 0.62)
    truth = rne_gravity(cfg, theta)
    got, err = _worst_error(ArmGravity.from_calibration(cal, "mop", 0.62), truth, theta)
    nominal, _ = _worst_error(ArmGravity("mop", 0.62), truth, theta)
    # measured: identified 0.6 % worst joint (0.03 Nm), the nominal mop of that length 12 %
    assert nominal > 0.10, nominal  # the payload really is missing from the nominal model
    assert got < 0.05, (got, err)
    assert err.max() < 0.1, err
    # the round trip: what the file holds is what the host evaluates, and writing it back changes nothing
    again = tmp_path / "again.yaml"
    save_yaml(cal, again)
    back = load_yaml(again, CalibrationConfig)
    assert back == cal and dump_yaml(back) == dump_yaml(cal)
    # asked for the tool it was identified with, the host evaluates the file's own link parameters: the mop is
    # not counted twice
    assert cal.gravity is not None
    ref = gravity_regressor(theta) @ cal.gravity.params().reshape(-1)
    host = ArmGravity.from_calibration(back, "mop", 0.62)
    assert np.abs(np.array([host(q) for q in theta]) - ref).max() < 1e-9


def test_a_calibration_whose_base_parameters_do_not_match_gives_one_line(tmp_path: Path) -> None:
    basis = gravity_basis()
    pi = nominal_mass_params()
    base = [{"name": n, "value": float(v), "stderr": 0.001} for n, v in zip(basis.names, basis.project(pi),
                                                                            strict=True)]
    good = CalibrationConfig.model_validate({"gravity": {
        "kind": "base-parameters", "mass": pi[:, 0].tolist(), "first_moment": pi[:, 1:].tolist(), "base": base}})
    path = tmp_path / "cal.yaml"
    save_yaml(good, path)
    r = CliRunner().invoke(cli, ["info", "--interface", "kinova-sim", "--channel", CH, "--calibration", str(path)])
    assert r.exit_code == 0, r.output
    base[6]["value"] += 0.05  # edited by hand: the link parameters no longer give it
    bad = good.model_copy(deep=True)
    assert bad.gravity is not None
    bad.gravity.base = [type(bad.gravity.base[0]).model_validate(b) for b in base]  # type: ignore[index]
    save_yaml(bad, path)
    r = CliRunner().invoke(cli, ["info", "--interface", "kinova-sim", "--channel", CH, "--calibration", str(path)])
    _one_line_error(r, "re-run bcil identify")


def test_an_old_calibration_with_the_cos_sin_fit_says_to_re_run_identify(tmp_path: Path) -> None:
    old = tmp_path / "old.yaml"  # as `bcil identify` wrote it when gravity was a cos/sin fit per joint
    old.write_text(
        "arm: j2n6s300\nsource: bcil identify\ninertia: [0.95, 1.3, 1.3, 0.36, 0.2, 0.25]\n"
        "excitation: {joint_gravity: {'1': {a_cos_Nm: 0.1, b_sin_Nm: 5.2, c_const_Nm: 0.0}}}\n"
    )
    r = CliRunner().invoke(cli, ["info", "--interface", "kinova-sim", "--channel", CH, "--calibration", str(old)])
    assert r.exit_code == 0, r.output
    assert "cos/sin gravity fit holds only along each joint's sweep; re-run bcil identify" in r.output


@pytest.mark.parametrize(("args", "message"), [
    (["--poses", "2"], "--poses"),
    (["--reach", "0"], "--reach"),
    (["--mop-length", "-1", "--tool", "mop"], "--mop-length"),
    (["--tool", "mop"], "--tool mop: the simulated arm on channel"),
])
def test_bad_identify_input_gives_one_line_and_no_file(tmp_path: Path, args: list[str], message: str) -> None:
    registry.create(CH, SimConfig(tool="none"))
    out = tmp_path / "cal.yaml"
    r = CliRunner().invoke(cli, ["identify", "--interface", "kinova-sim", "--channel", CH, "--joints", "none",
                                 "--out", str(out), "--quiet", *args])
    _one_line_error(r, message)
    assert not out.exists()


def test_poses_keep_the_hand_above_its_start_and_within_reach() -> None:
    spec = PoseSpec(poses=20, reach=0.5, tool_length=0.62)
    plan = plan_poses(START, ARM, spec, 0.001)
    z0 = hand_points(np.asarray(START)[None], 0.62)[0, :, 2].min()
    assert hand_points(plan.theta[::50], 0.62)[:, :, 2].min() >= z0 - 1e-9  # along the whole path
    assert np.abs(plan.theta - np.asarray(START)).max() <= 0.5 + 1e-12
    assert np.all(plan.theta[:, 0] == START[0])  # joint 0 never turns
    vmax = np.abs(plan.dtheta).max(axis=0)
    assert np.all(vmax <= spec.speed_fraction * ARM.arr("velocity_limit") + 1e-9), vmax
    assert np.abs(plan.theta[-1] - np.asarray(START)).max() < 1e-12  # it ends where it started


@pytest.mark.slow
@pytest.mark.skipif(find_compiler() is None, reason="no C compiler (cc, gcc, clang) to build the fake SDK")
def test_bcil_identify_through_the_fake_kinova_sdk_recovers_the_payload(tmp_path: Path) -> None:
    # the high-level API at its 10 ms loop: what a user's USB arm runs, with the payload as above
    fk = fake_sdk(str(build(tmp_path / "fake-kinova")))
    try:
        cfg = SimConfig(**PAYLOAD, initial_pose=START, control_period=0.01, substeps=20, sensor_noise=[0.05] * 6)
        registry.create("slave", cfg)
        fk.add_device("FAKE-S", "slave")
        out = tmp_path / "cal.yaml"
        r = CliRunner().invoke(cli, ["identify", "--interface", "kinova-api", "--channel", "FAKE-S", "--sdk-dir",
                                     sdk_dir_of(fk), "--loop", str(default_path("loop_api_10ms.yaml")),
                                     "--joints", "none", "--poses", "12", "--tool", "mop", "--mop-length", "0.62",
                                     "--out", str(out), "--quiet", "--yes"])
        assert r.exit_code == 0, r.output
        assert not fk.errors, fk.errors
    finally:
        fk.reset()
    cal = load_yaml(out, CalibrationConfig)
    theta = _held_out(START, 0.8, 0.62)
    truth = rne_gravity(cfg, theta)
    got, err = _worst_error(ArmGravity.from_calibration(cal, "mop", 0.62), truth, theta)
    nominal, _ = _worst_error(ArmGravity("mop", 0.62), truth, theta)
    assert nominal > 0.10, nominal
    assert got < 0.05, (got, err)
