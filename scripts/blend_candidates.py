"""Play the average of two policies' predictions at the demo's selection and reported conditions.

    python scripts/blend_candidates.py REPORT CHECKPOINT_A CHECKPOINT_B [--weight 0.5]

Both networks step on the same slave response; the master response handed to the slave's law is
weight * A + (1 - weight) * B (angles, velocities and torques alike). With A an absolute-target policy and B an
offset-target one this asks whether B's cadence and A's anchoring combine (docs/findings.md, "Targets:
absolute, offsets, and a blend"). REPORT is the `bcil demo` folder whose calibration and demonstrations the
condition is taken from.
"""

from __future__ import annotations

import argparse
import sys
import warnings
from pathlib import Path


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("report", type=Path)
    ap.add_argument("a", type=Path)
    ap.add_argument("b", type=Path)
    ap.add_argument("--weight", type=float, default=0.5, help="share of A (0-1)")
    args = ap.parse_args()

    from kinova_bcil.config import CalibrationConfig, load_yaml
    from kinova_bcil.learning.policy import Policy
    from kinova_bcil.tasks.demo.analysis import meets
    from kinova_bcil.tasks.demo.chain import in_order, paper_conditions
    from kinova_bcil.tasks.demo.config import DemoConfig
    from kinova_bcil.tasks.experiment import play_run
    from kinova_bcil.tasks.session import ControlSetup
    from kinova_bcil.tasks.spec import load_task, references
    from kinova_bcil.types import Vec6

    w = args.weight

    class Blend:
        """Two policies stepped together, their predictions averaged with weight w."""

        out_of_range_count = 0

        def __init__(self) -> None:
            self.a, self.b = Policy.load(args.a), Policy.load(args.b)

        def reset(self) -> None:
            self.a.reset()
            self.b.reset()

        def step(self, theta: Vec6, dtheta: Vec6, tau: Vec6) -> tuple[Vec6, Vec6, Vec6]:
            (ta, da, ua), (tb, db, ub) = self.a.step(theta, dtheta, tau), self.b.step(theta, dtheta, tau)
            return w * ta + (1 - w) * tb, w * da + (1 - w) * db, w * ua + (1 - w) * ub

    cal = load_yaml(args.report / "calibration.yaml", CalibrationConfig)
    setup = ControlSetup.demo(cal)
    cfg = DemoConfig(workers=1)
    task = load_task()
    eps = in_order(sorted(args.report.glob("demos*.h5")))  # as the demo takes them, so the references are its
    refs = references(task, eps, f"the demonstrations of {args.report}")
    plan = [(f"select {n}", L, ch) for n, L, ch in cfg.selection_runs()] + paper_conditions(cfg)
    for name, length, change in plan:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            pr = play_run(setup, length, task.play_duration, predictor=Blend(), change=change, task=task)
        s = pr.strokes
        print(f"weight {w} {name}: meets {meets(pr, task, refs)}, {s.count} strokes, period "
              f"{s.period_mean:.1f} s, length {s.length_mean:.3f} m, pad on desk {100 * s.contact_share:.1f}%, "
              f"{pr.metrics.excess_events} excess-force events, starts {[round(k.start, 1) for k in s.strokes]}",
              flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
