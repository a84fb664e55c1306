"""Wall time of a full six-joint identification (the gravity poses, then every joint's excitation) in lock-step
mode, and the samples used per joint.

    python benchmarks/bench_identify.py [--duration 20] [--noise 0.05]
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from kinova_bcil.calibration import ExcitationSpec, PoseSpec, identify_run, run_excitation
from kinova_bcil.cli.common import table
from kinova_bcil.config import TransportConfig
from kinova_bcil.drivers.sim import registry
from kinova_bcil.drivers.sim.config import SimConfig


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--duration", type=float, default=20.0, help="excitation per joint (s)")
    ap.add_argument("--noise", type=float, default=0.05, help="sensor noise std (Nm)")
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args()
    cfg = SimConfig(tool="none", sensor_noise=[a.noise] * 6, seed=a.seed)
    arm = registry.create("bench-identify", cfg)
    M = np.diag(arm.mass_matrix())
    spec = ExcitationSpec.model_validate({"duration": a.duration})
    t0 = time.perf_counter()
    s = run_excitation(TransportConfig(interface="kinova-sim", channel="bench-identify"), range(6), spec,
                       poses=PoseSpec())
    t1 = time.perf_counter()
    fits = identify_run(s)
    t2 = time.perf_counter()
    rows = []
    for rec, f in zip(s.recordings, fits, strict=True):
        i = f.joint
        rows.append([i, rec.theta.shape[0], f.n_samples, round(f.n_eff), rec.wall,
                     100 * (f.J / M[i] - 1), 100 * (f.D / cfg.viscous[i] - 1), 100 * (f.Fc / cfg.coulomb[i] - 1)])
    rows.append(["all", sum(r.theta.shape[0] for r in s.recordings), sum(f.n_samples for f in fits),
                 round(sum(f.n_eff for f in fits)), t1 - t0, float("nan"), float("nan"), float("nan")])
    print(table(["joint", "recorded", "fitted", "n_eff", "run wall s", "J err %", "D err %", "Fc err %"], rows))
    assert s.static is not None
    arm_time = 6 * a.duration + s.static.plan.n * s.recordings[0].period
    print(f"poses and excitation {t1 - t0:.2f} s wall for {arm_time:.0f} s of arm time (lock-step; poses "
          f"{s.static.wall:.2f} s), "
          f"fit {t2 - t1:.2f} s, total {t2 - t0:.2f} s")


if __name__ == "__main__":
    main()
