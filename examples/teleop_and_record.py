"""Teleoperate and record on the simulator: a simulated operator moves the master, the slave mops a desk.

    python examples/teleop_and_record.py --out demos.h5 --episodes 3

The first run is plain teleoperation (nothing written); then each episode is one demonstration appended to OUT,
its operator varied by seed and its mop length spread over LO..HI, as `bcil record` does on the simulator.
"""

from __future__ import annotations

import argparse
import sys

import kinova_bcil as kb
from kinova_bcil.errors import BcilError


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", default="demos.h5", help="HDF5 file the episodes are appended to")
    p.add_argument("--episodes", type=int, default=2, help="demonstrations to record")
    p.add_argument("--duration", type=float, default=None,
                   help="seconds per run (default: the operator's script, about 37 s)")
    p.add_argument("--mop-length", type=float, nargs=2, default=(0.46, 0.55), metavar=("LO", "HI"),
                   help="mop lengths spread over the episodes (m)")
    a = p.parse_args(argv)
    if a.episodes < 1 or (a.duration is not None and not a.duration > 0):
        p.error("give --episodes of at least 1 and a --duration above 0 s")
    try:
        with kb.Rig.simulated(mop_length=0.48) as rig:  # teleoperation alone: how well the slave follows
            r = rig.teleop(a.duration)
            print(f"teleop: {r.cycles} cycles, {r.reason}")
        lo, hi = a.mop_length
        for i in range(a.episodes):
            length = lo + (hi - lo) * i / max(a.episodes - 1, 1)
            with kb.Rig.simulated(mop_length=length, operator=kb.OperatorConfig(seed=i)) as rig:
                ep = rig.record(a.out, a.duration)
            print(f"{a.out}/{ep.name}: mop {length:.3f} m, {ep.samples} samples, "
                  f"pad on desk {100 * ep.contact_share:.0f}% of the run")
    except BcilError as e:  # a bad file or setting: one line, no traceback
        print(f"error: {e}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
