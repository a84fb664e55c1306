"""How each recorded run of a demo report reaches the desk: the approach, before the first stroke.

    python scripts/reach.py REPORT [MORE.h5 ...]

REPORT is a `bcil demo --out REPORT` folder. For every episode of its demos_*.h5, dagger*_*.h5 and play_*.h5
(the policy's runs; the baselines are left out), and of any more recordings named (scripts/dagger.py's), one
line: the pad's largest forward travel along the stroke axis during the reach (m, from where it started), the
largest excursion of each wrist joint 3-5 from its start (rad), when the pad first touches the desk and where it
is along the axis then, and when the first stroke in the window starts (s). The reach is the operator's approach
time (the first `approach_time` seconds, 12 s by default).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("report", type=Path, help="a bcil demo report folder")
    ap.add_argument("more", type=Path, nargs="*", help="more recordings to show (scripts/dagger.py's)")
    a = ap.parse_args()

    from kinova_bcil.recording.reader import read_episodes
    from kinova_bcil.tasks.demo.config import DemoConfig
    from kinova_bcil.tasks.experiment import stroke_window
    from kinova_bcil.tasks.metrics import CONTACT_FORCE, recorded_strokes

    files = [f for pat in ("demos_*.h5", "dagger*_*.h5", "play_*.h5") for f in sorted(a.report.glob(pat))]
    missing = [f for f in a.more if not f.is_file()]
    if missing:
        print(f"{missing[0]}: no such recording", file=sys.stderr)
        return 1
    files += a.more
    if not files:
        print(f"{a.report}: no demos_*.h5, dagger*_*.h5 or play_*.h5 here; give a bcil demo report folder",
              file=sys.stderr)
        return 1
    op = DemoConfig().operator
    window, reach = stroke_window(op), op.approach_time
    axis = np.asarray(op.stroke_axis, dtype=float) / np.hypot(*op.stroke_axis)
    print("| file | run | mop (m) | pad forward in the reach (m) | wrist 3/4/5 excursion (rad) | first contact (s) "
          "| pad along the axis then (m) | first stroke starts (s) |")
    print("| --- | --- | --- | --- | --- | --- | --- | --- |")
    for f in files:
        for ep in read_episodes(f):
            notes = str(ep.attrs.get("notes", ""))
            if f.name.startswith("play") and not notes.startswith("policy"):
                continue
            t = ep.time
            s = np.stack([ep.extras["pad_x"], ep.extras["pad_y"]], axis=1) @ axis
            s = s - s[0]
            r = t < reach
            wrist = np.abs(ep.slave.theta[r, 3:] - ep.slave.theta[0, 3:]).max(axis=0)
            touch = np.flatnonzero(ep.extras["pad_force"] > CONTACT_FORCE)
            first = f"{t[touch[0]]:.1f}" if touch.size else "never"
            where = f"{s[touch[0]]:+.3f}" if touch.size else ""
            k = recorded_strokes(t, ep.extras, window)
            start = f"{k.strokes[0].start:.1f}" if k.strokes else "none"
            print(f"| {f.name} | {notes or ep.name} | {ep.mop_length:.3f} | {s[r].max():.3f} | "
                  f"{' / '.join(f'{w:.2f}' for w in wrist)} | {first} | {where} | {start} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
