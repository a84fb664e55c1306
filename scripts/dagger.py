"""Record DAgger demonstrations: the simulated operator teleoperates while a policy shares the slave's reference.

    python scripts/dagger.py REPORT --policy REPORT/model/selected.pt --share 0.5 --out DIR/dagger.h5 \
        [--episodes 15] [--seed-offset 100]

REPORT is a `bcil demo --out REPORT` folder (its calibration.yaml). Each episode is a demonstration as the demo
records them (operators and mop lengths drawn the same way, from the demo's seed plus --seed-offset, so not the
same draws), except that the slave's law follows (1 - share) x the master + share x the policy's prediction of
it (tasks.cycles.SharedCycle): the slave goes where the policy leads it, and the master records what the operator
does about it. Train on the demonstrations and these together (`scripts/candidates.py --extra`), the aggregation
step of DAgger (Ross et al. 2011); docs/demo.md gives the figures.
"""

from __future__ import annotations

import argparse
import sys
import warnings
from pathlib import Path


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("demos", type=Path, help="a bcil demo report folder")
    ap.add_argument("--policy", type=Path, required=True, help="the checkpoint that shares the slave's reference")
    ap.add_argument("--share", type=float, default=0.5, help="the policy's share of the slave's reference, 0-1")
    ap.add_argument("--out", type=Path, required=True, help="the HDF5 file to record into (must not exist)")
    ap.add_argument("--episodes", type=int, default=15)
    ap.add_argument("--seed-offset", type=int, default=100)
    a = ap.parse_args()

    from kinova_bcil.config import CalibrationConfig, TransportConfig, default_arm, default_loop, load_yaml, paper_gains
    from kinova_bcil.learning.policy import Policy
    from kinova_bcil.tasks.demo.config import DemoConfig
    from kinova_bcil.tasks.mopping import demo_operators, spread_lengths
    from kinova_bcil.tasks.record import RecordPlan, record_simulated
    from kinova_bcil.tasks.session import ControlSetup

    if not (a.demos / "calibration.yaml").is_file():
        print(f"{a.demos}: not a demo folder (needs calibration.yaml)", file=sys.stderr)
        return 1
    if a.out.exists():
        print(f"{a.out} exists: give a new file, recordings are never replaced", file=sys.stderr)
        return 1
    if not 0.0 <= a.share <= 1.0:
        print(f"--share {a.share}: give the policy's share within 0 to 1", file=sys.stderr)
        return 1
    cfg = DemoConfig()
    cal = load_yaml(a.demos / "calibration.yaml", CalibrationConfig)
    setup = ControlSetup(paper_gains(), cal, default_loop(), default_arm())
    seed = cfg.seed + a.seed_offset
    ops = demo_operators(a.episodes, seed, cfg.operator, cfg.posture_clearance)
    lengths = spread_lengths(a.episodes, *cfg.demo_lengths)
    policy = Policy.load(a.policy, backend="fast", deferred=True)
    plan = RecordPlan(out=a.out, episodes=a.episodes, mop_lengths=lengths, seed=seed, operators=ops,
                      shared=(policy, a.share, str(a.policy)))
    a.out.parent.mkdir(parents=True, exist_ok=True)
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message="policy input channel", category=RuntimeWarning)
        record_simulated(
            plan, setup, TransportConfig(channel="master"), TransportConfig(channel="slave"),
            on_done=lambda r: print(
                f"{r.name}: mop {r.mop_length:.3f} m, {r.samples} samples, completed {r.completed}, pad on desk "
                f"{100 * r.contact_share:.0f}%, |theta_m - theta_s| RMS max {1000 * r.rms_error_max:.1f} mrad, "
                f"{r.stats.get('realtime_factor', 0):.1f}x real time", flush=True),
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
