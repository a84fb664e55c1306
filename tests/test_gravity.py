"""The host's gravity model: Y_g(theta) pi against MuJoCo's own RNE, its identification by `bcil identify` (static
poses) on an arm whose link masses differ from the nominal model, and old calibration files falling back to the
nominal model."""

from __future__ import annotations

import pickle
from pathlib import Path

import mujoco
import numpy as np
import pytest
from click.testing import CliRunner

from kinova_bcil.cli.identify_cmd import identify
from kinova_bcil.cli.main import cli
from kinova_bcil.config import DATA_DIR, CalibrationConfig, TransportConfig, load_yaml
from kinova_bcil.drivers.gravity import ArmGravity
from kinova_bcil.drivers.kinova_gen2 import KinovaGen2
from kinova_bcil.drivers.model import gravity_regressor, mop_load, nominal_mass_params, with_tool
from kinova_bcil.drivers.sim import registry
from kinova_bcil.drivers.sim.config import SimConfig
from kinova_bcil.drivers.sim.model import build_model

# the perturbed arm: forearm and hand 10 % heavier than the host's nominal model
SCALE = [1.0, 1.0, 1.1, 1.0, 1.0, 1.1]
CH = "gravity-test"


def rne_gravity(cfg: SimConfig, theta: np.ndarray) -> np.ndarray:
    """MuJoCo's gravity torque of the simulator's own model (the truth) at each pose (n, 6)."""
    m, _ = build_model(cfg)
    d = mujoco.MjData(m)
    bias = np.zeros(m.nv)
    out = []
    for q in theta:
        d.qpos[:] = 0.0
        d.qpos[:6] = q
        mujoco.mj_kinematics(m, d)
        mujoco.mj_comPos(m, d)
        mujoco.mj_rne(m, d, 0, bias)
        out.append(bias[:6].copy())
    return np.asarray(out)


@pytest.mark.parametrize("tool", ["none", "mop"])
def test_regressor_times_nominal_params_is_mujocos_gravity(tool: str) -> None:
    theta = np.random.default_rng(3).uniform(-np.pi, np.pi, (40, 6))
    truth = rne_gravity(SimConfig(tool=tool, mop_length=0.52), theta)
    pi = nominal_mass_params()
    if tool == "mop":
        pi = with_tool(pi, *mop_load(0.52))
    got = gravity_regressor(theta) @ pi.reshape(-1)
    assert np.abs(got - truth).max() < 1e-9
    host = ArmGravity(tool, 0.52)  # the host's fast evaluation of the same model
    assert np.abs(np.array([host(q) for q in theta]) - truth).max() < 1e-9
    assert np.abs(truth).max() > 5.0  # the poses load the arm: the comparison is not of zeros


def test_host_evaluation_is_the_regressor_for_any_parameters() -> None:
    rng = np.random.default_rng(4)
    pi = np.column_stack([rng.uniform(0.1, 2.0, 6), rng.normal(0.0, 0.1, (6, 3))])
    g = ArmGravity("mop", 0.46, mass_params=pi)
    theta = rng.uniform(-np.pi, np.pi, (30, 6))
    ref = gravity_regressor(theta) @ with_tool(pi, *mop_load(0.46)).reshape(-1)
    assert np.abs(np.array([g(q) for q in theta]) - ref).max() < 1e-9
    again = pickle.loads(pickle.dumps(g))  # an SDK arm's process rebuilds it from its settings
    assert np.abs(again(theta[0]) - ref[0]).max() < 1e-12


def test_a_link_mass_that_is_not_positive_is_refused() -> None:
    pi = nominal_mass_params()
    pi[3, 0] = -0.1
    with pytest.raises(Exception, match="mass must be positive"):
        ArmGravity(mass_params=pi)
    with pytest.raises(ValueError, match="gravity mass must be positive"):
        CalibrationConfig.model_validate({"gravity": {"mass": pi[:, 0].tolist(), "first_moment": pi[:, 1:].tolist()}})


def test_old_calibration_files_load_and_use_the_nominal_model(tmp_path: Path) -> None:
    old = tmp_path / "old.yaml"  # as `bcil identify` wrote it before the gravity field existed
    old.write_text(
        "arm: j2n6s300\nsource: bcil identify\ninertia: [0.95, 1.3, 1.3, 0.36, 0.2, 0.25]\n"
        "viscous: [0.2, 0.2, 0.2, 0.05, 0.05, 0.05]\ncoulomb: [0.2, 0.2, 0.2, 0.05, 0.05, 0.05]\n"
        "excitation: {gravity: {'0': {a_cos_Nm: 0.1, b_sin_Nm: 0.2, c_const_Nm: 0.0}}}\n"
    )
    theta = np.random.default_rng(5).uniform(-np.pi, np.pi, (10, 6))
    truth = rne_gravity(SimConfig(tool="none"), theta)
    for path in (old, DATA_DIR / "calibration_paper.yaml"):
        cal = load_yaml(path, CalibrationConfig)
        assert cal.gravity is None
        g = ArmGravity.from_calibration(cal)
        assert np.abs(np.array([g(q) for q in theta]) - truth).max() < 1e-9
    r = CliRunner().invoke(cli, ["info", "--interface", "kinova-sim", "--channel", CH, "--calibration", str(old)])
    assert r.exit_code == 0, r.output
    assert "nominal model (the calibration has no identified gravity)" in r.output


@pytest.mark.slow
def test_bcil_identify_fits_the_gravity_of_a_heavier_arm(tmp_path: Path) -> None:
    registry.create(CH, SimConfig(tool="none", link_mass_scale=SCALE, sensor_noise=[0.05] * 6))
    out = tmp_path / "cal.yaml"
    r = CliRunner().invoke(identify, ["--channel", CH, "--duration", "10", "--out", str(out), "--quiet"])
    assert r.exit_code == 0, r.output
    assert "base parameters over 16 static poses (bare hand)" in r.output
    cal = load_yaml(out, CalibrationConfig)
    assert cal.gravity is not None and "static poses" in cal.gravity.method
    # random poses in the static poses' reach: every joint within the range they covered
    assert cal.excitation is not None
    read = np.array(cal.excitation["gravity_poses"]["theta_rad"])
    theta = np.random.default_rng(6).uniform(read.min(axis=0), read.max(axis=0), (300, 6))
    truth = rne_gravity(SimConfig(tool="none", link_mass_scale=SCALE), theta)
    rms = {}
    for name, g in (("nominal", ArmGravity()), ("identified", ArmGravity.from_calibration(cal))):
        err = np.array([g(q) for q in theta]) - truth
        rms[name] = np.sqrt((err**2).mean(axis=0))
    # measured: nominal (0, 0.44, 0.28, 0.047, 0.015, 0) Nm, identified under 0.01 Nm (docs/calibration.md)
    assert rms["nominal"][1] > 0.3 and rms["nominal"][2] > 0.2
    assert np.all(rms["identified"] < 0.02), rms
    assert np.all(rms["identified"][1:3] < 0.05 * rms["nominal"][1:3]), rms
    # the driver removes the identified gravity: an arm at rest at a pose in reach reads almost no torque
    registry.clear()
    registry.create(CH, SimConfig(tool="none", link_mass_scale=SCALE, initial_pose=theta[0].tolist()))
    tcfg = TransportConfig(interface="kinova-sim", channel=CH)
    for g, bound in ((ArmGravity.from_calibration(cal), 0.03), (ArmGravity(), None)):
        with KinovaGen2(tcfg, gravity=g) as arm:
            tau = arm.read().tau
        if bound is not None:
            assert np.abs(tau).max() < bound, tau
        else:
            assert np.abs(tau).max() > 0.1, tau  # the nominal model leaves the heavier links' gravity in


@pytest.mark.parametrize("identified", [False, True])
def test_bcil_inspect_says_which_gravity_model_a_recording_used(tmp_path: Path, identified: bool) -> None:
    from kinova_bcil.cli.inspect_cmd import inspect_command
    from kinova_bcil.recording import RecordingFile
    from kinova_bcil.types import ArmSample, ArmState, CycleSample

    pi = nominal_mass_params()
    g = {"mass": pi[:, 0].tolist(), "first_moment": pi[:, 1:].tolist(), "method": "ridge test"}
    cal = CalibrationConfig.model_validate({"gravity": g} if identified else {})
    path = tmp_path / "e.h5"
    z = np.zeros(6)
    with RecordingFile(path, writer="thread") as rf:
        rec = rf.begin_episode({"control_period": 0.001, "calibration": cal.model_dump(mode="json")})
        for k in range(5):
            a = ArmSample(ArmState(z, z, z, z, k * 0.001), z, z)
            rec(CycleSample(k, k * 0.001, a, a, {}))
        rec.end()
    r = CliRunner().invoke(inspect_command, [str(path)])
    assert r.exit_code == 0, r.output
    want = "gravity: identified (ridge test)" if identified else "gravity: nominal model"
    assert want in r.output, r.output
