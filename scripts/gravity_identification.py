"""The gravity error of the host's model, nominal vs identified, on a simulated arm heavier than the nominal one.

    python scripts/gravity_identification.py [--duration 20] [--scale 1,1,1.1,1,1,1.1] [--poses 1000]

Builds the simulated arm with its link masses scaled, runs `bcil identify` on it as a user does, and prints the RMS
gravity-torque error per joint of the nominal and the identified model at random poses in the excitation's reach
(each joint uniform over the range its own sweep covered), against MuJoCo's gravity of the simulated arm.
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

import mujoco
import numpy as np
from click.testing import CliRunner

from kinova_bcil.cli.common import table
from kinova_bcil.cli.identify_cmd import identify
from kinova_bcil.config import CalibrationConfig, load_yaml
from kinova_bcil.drivers.gravity import ArmGravity
from kinova_bcil.drivers.sim import registry
from kinova_bcil.drivers.sim.config import SimConfig


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--duration", type=float, default=20.0, help="excitation per joint (s)")
    ap.add_argument("--scale", default="1,1,1.1,1,1,1.1", help="link mass multiples (six, comma separated)")
    ap.add_argument("--poses", type=int, default=1000, help="random poses in the excitation's reach")
    ap.add_argument("--noise", type=float, default=0.05, help="torque sensor noise std (Nm)")
    a = ap.parse_args()
    scale = [float(x) for x in a.scale.split(",")]
    cfg = SimConfig(tool="none", link_mass_scale=scale, sensor_noise=[a.noise] * 6)
    world = registry.create("gravity-id", cfg)
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "cal.yaml"
        r = CliRunner().invoke(identify, ["--channel", "gravity-id", "--duration", str(a.duration),
                                          "--noise", str(a.noise), "--out", str(out), "--quiet"])
        print(r.output, end="")
        if r.exit_code != 0:
            raise SystemExit(r.exit_code)
        cal = load_yaml(out, CalibrationConfig)
    assert cal.excitation is not None
    reach = np.array([p["range_rad"] for p in cal.excitation["plans"]])
    theta = np.random.default_rng(0).uniform(reach[:, 0], reach[:, 1], (a.poses, 6))
    m, d = world.model, mujoco.MjData(world.model)
    bias = np.zeros(m.nv)
    truth = []
    for q in theta:
        d.qpos[:6] = q
        mujoco.mj_kinematics(m, d)
        mujoco.mj_comPos(m, d)
        mujoco.mj_rne(m, d, 0, bias)
        truth.append(bias[:6].copy())
    rows = []
    for name, g in (("nominal", ArmGravity()), ("identified", ArmGravity.from_calibration(cal))):
        err = np.array([g(q) for q in theta]) - np.asarray(truth)
        rows.append([name, *[f"{x:.4f}" for x in np.sqrt((err**2).mean(axis=0))]])
    print(f"link mass scale {scale}, {a.poses} poses, reach {np.round(np.ptp(reach, axis=1), 3).tolist()} rad")
    print(table(["model", *[f"joint {j} Nm" for j in range(6)]], rows))
    registry.clear()


if __name__ == "__main__":
    main()
