"""The gravity error of the host's model, nominal vs identified, on a simulated arm that differs from the nominal one.

    python scripts/gravity_identification.py [--scale 1,1,1.1,1,1,1.1] [--mop-length 0.62 --mop-mass 0.25
        --pad-mass 0.1] [--poses 16] [--reach 0.8] [--test-poses 1000]

Builds the simulated arm (link masses scaled; with --mop-length, holding a mop of that length and masses, started
clear of the desk), runs `bcil identify --joints none` on it as a user does, and prints the fit's residual, the time
taken, and per joint the RMS and worst gravity-torque error of the nominal and the identified model at random poses
the fit did not read (in the region it may visit: within --reach of the start, joint 0 still, the hand and the tool
no lower than at the start), against MuJoCo's gravity of the simulated arm.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import mujoco
import numpy as np
from click.testing import CliRunner

from kinova_bcil.calibration.poses import hand_points
from kinova_bcil.cli.common import table
from kinova_bcil.cli.identify_cmd import SIM_MOP_CLEAR
from kinova_bcil.cli.main import cli
from kinova_bcil.config import CalibrationConfig, default_arm, load_yaml
from kinova_bcil.drivers.gravity import ArmGravity
from kinova_bcil.drivers.sim import registry
from kinova_bcil.drivers.sim.config import SimConfig


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--scale", default="1,1,1.1,1,1,1.1", help="link mass multiples (six, comma separated)")
    ap.add_argument("--mop-length", type=float, default=None, help="hold a mop this long (m); default: bare hand")
    ap.add_argument("--mop-mass", type=float, default=0.10, help="the mop handle's mass (kg)")
    ap.add_argument("--pad-mass", type=float, default=0.05, help="the mop pad's mass (kg)")
    ap.add_argument("--poses", type=int, default=16, help="static poses the fit reads (bcil identify --poses)")
    ap.add_argument("--reach", type=float, default=0.8, help="bcil identify --reach (rad)")
    ap.add_argument("--test-poses", type=int, default=1000, help="held-out poses the models are compared at")
    ap.add_argument("--noise", type=float, default=0.05, help="torque sensor noise std (Nm)")
    ap.add_argument("--offset", type=float, default=0.2, help="torque sensor offset, every joint (Nm)")
    a = ap.parse_args()
    scale = [float(x) for x in a.scale.split(",")]
    home = np.asarray(default_arm().home)
    tool_length = 0.0 if a.mop_length is None else a.mop_length
    start = home if a.mop_length is None else home + np.asarray(SIM_MOP_CLEAR)
    tool = {} if a.mop_length is None else {"tool": "mop", "mop_length": a.mop_length, "mop_mass": a.mop_mass,
                                            "pad_mass": a.pad_mass}
    cfg = SimConfig(**{"tool": "none", **tool}, link_mass_scale=scale, sensor_noise=[a.noise] * 6,
                    sensor_offset=[a.offset] * 6, initial_pose=start.tolist())
    world = registry.create("gravity-id", cfg)
    args = ["identify", "--channel", "gravity-id", "--joints", "none", "--poses", str(a.poses), "--reach",
            str(a.reach), "--noise", str(a.noise), "--quiet"]
    if a.mop_length is not None:
        args += ["--tool", "mop", "--mop-length", str(a.mop_length)]
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "cal.yaml"
        t0 = time.perf_counter()
        r = CliRunner().invoke(cli, [*args, "--out", str(out)])
        wall = time.perf_counter() - t0
        print(r.output, end="")
        if r.exit_code != 0:
            raise SystemExit(r.exit_code)
        cal = load_yaml(out, CalibrationConfig)
    assert cal.gravity is not None and cal.excitation is not None
    lo, hi = start - a.reach, start + a.reach
    lo[0] = hi[0] = start[0]
    cand = np.random.default_rng(0).uniform(lo, hi, (4 * a.test_poses, 6))
    z0 = hand_points(start[None], tool_length)[0, :, 2].min()
    theta = cand[hand_points(cand, tool_length)[:, :, 2].min(axis=1) >= z0][: a.test_poses]
    m, d = world.model, mujoco.MjData(world.model)
    bias = np.zeros(m.nv)
    truth = []
    for q in theta:
        d.qpos[:] = 0.0
        d.qpos[:6] = q
        mujoco.mj_kinematics(m, d)
        mujoco.mj_comPos(m, d)
        mujoco.mj_rne(m, d, 0, bias)
        truth.append(bias[:6].copy())
    tr = np.asarray(truth)
    peak = np.abs(tr).max(axis=0)
    kind = "none" if a.mop_length is None else "mop"
    length = 0.48 if a.mop_length is None else a.mop_length
    rows = []
    for name, g in (("nominal", ArmGravity(kind, length)), ("identified", ArmGravity.from_calibration(cal, kind,
                                                                                                        length))):
        err = np.array([g(q) for q in theta]) - tr
        worst = np.abs(err).max(axis=0)
        pct = np.where(peak > 0.5, 100 * worst / np.maximum(peak, 1e-12), np.nan)
        rows.append([f"{name} rms Nm", *[f"{x:.4f}" for x in np.sqrt((err**2).mean(axis=0))]])
        rows.append([f"{name} worst %", *["-" if np.isnan(x) else f"{x:.2f}" for x in pct]])
    print(f"link mass scale {scale}, tool {kind}{'' if a.mop_length is None else f' {a.mop_length} m'}, "
          f"{a.poses} poses read, {len(theta)} held-out poses; fit residual {cal.gravity.residual_rms:.4f} Nm rms, "
          f"bcil identify {wall:.1f} s wall")
    print(table(["model", *[f"joint {j}" for j in range(6)]], rows))
    print("worst %: the largest error over the held-out poses / the joint's largest gravity torque "
          "(joints above 0.5 Nm)")
    registry.clear()


if __name__ == "__main__":
    main()
