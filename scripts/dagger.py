"""Record DAgger demonstrations: the simulated operator teleoperates while a policy shares the slave's reference.

    python scripts/dagger.py REPORT --policy REPORT/model/selected.pt --share 0.5 --out DIR/dagger.h5 \
        [--reach-share 1.0] [--episodes 15] [--seed-offset 100]

REPORT is a `bcil demo --out REPORT` folder (its calibration.yaml). Each episode is a demonstration as the demo
records them (operators and mop lengths drawn the same way, from the demo's seed plus --seed-offset, so not the
same draws), except that the slave's law follows (1 - share) x the master + share x the policy's prediction of
it (tasks.cycles.SharedCycle): the slave goes where the policy leads it, and the master records what the operator
does about it. Train on the demonstrations and these together (`scripts/candidates.py --extra`), the aggregation
step of DAgger (Ross et al. 2011); docs/findings.md gives the figures.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("demos", type=Path, help="a bcil demo report folder")
    ap.add_argument("--policy", type=Path, required=True, help="the checkpoint that shares the slave's reference")
    ap.add_argument("--share", type=float, default=None,
                    help="the policy's share of the slave's reference, 0-1 (default: the demo's, 0.3)")
    ap.add_argument("--out", type=Path, required=True, help="the HDF5 file to record into (must not exist)")
    ap.add_argument("--reach-share", type=float, default=None,
                    help="the policy's share while the arm reaches the desk, then ramping to --share over 2 s "
                    "(default: the demo's, 0; the --share value itself gives one share throughout)")
    ap.add_argument("--episodes", type=int, default=15)
    ap.add_argument("--seed-offset", type=int, default=100)
    a = ap.parse_args()

    from pydantic import ValidationError

    from kinova_bcil.config import CalibrationConfig, load_yaml
    from kinova_bcil.tasks.demo.config import DemoConfig
    from kinova_bcil.tasks.demo.workers import RecordJob, record_job
    from kinova_bcil.tasks.session import ControlSetup

    if not (a.demos / "calibration.yaml").is_file():
        print(f"{a.demos}: not a demo folder (needs calibration.yaml)", file=sys.stderr)
        return 1
    if a.out.exists():
        print(f"{a.out} exists: give a new file, recordings are never replaced", file=sys.stderr)
        return 1
    for flag, v in (("--share", a.share), ("--reach-share", a.reach_share)):
        if v is not None and not 0.0 <= v <= 1.0:
            print(f"{flag} {v}: give the policy's share within 0 to 1", file=sys.stderr)
            return 1
    try:
        given = {"dagger_share": a.share, "dagger_reach_share": a.reach_share}
        cfg = DemoConfig(**{k: v for k, v in given.items() if v is not None})
    except ValidationError as e:  # e.g. --share 0: a round the policy has no part in
        print(f"--share {a.share} / --reach-share {a.reach_share}: {e.errors()[0]['msg']}", file=sys.stderr)
        return 1
    cal = load_yaml(a.demos / "calibration.yaml", CalibrationConfig)
    setup = ControlSetup.demo(cal)
    lengths, ops = cfg.demonstrations(a.seed_offset, a.episodes)
    a.out.parent.mkdir(parents=True, exist_ok=True)
    # the demo's own DAgger recording, into one file: the same operators, lengths and policy loading
    record_job(RecordJob(a.out, lengths, ops, setup, cfg.seed + a.seed_offset, None, (a.policy, cfg.dagger_schedule())),
               lambda line: print(line, flush=True))
    return 0


if __name__ == "__main__":
    sys.exit(main())
