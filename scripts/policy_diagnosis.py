"""Where a policy's strokes lose time: open-loop shrinkage of its predictions, dwell at the turns, position lead.

    python scripts/policy_diagnosis.py CHECKPOINT DEMOS.h5 EPISODE [--play PLAY.h5 EPISODE] [--noise 0.1]

1. Open loop on a recorded demonstration (give a validation one): per joint 0-3, the slope of the predicted
   master response against the true one over the stroke window, for theta and dtheta, beside
   var / (var + noise^2) of the normalised input channel (what regression dilution predicts for that noise).
2. For the demonstration and, with --play, a play run: seconds of the stroke window the pad spends within 20 mm
   of either end of its travel, and the RMS and extremes of theta_m - theta_s on joints 1-2 (mrad).
The figures of docs/findings.md ("Targets: absolute, offsets, and a blend") come from this script.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import h5py
import numpy as np


def _load(path: Path, ep: str) -> dict[str, np.ndarray]:
    with h5py.File(path, "r") as f:
        g = f["episodes"][ep]
        d = {f"{a}_{k}": g[f"{a}/{k}"][:] for a in ("master", "slave") for k in ("theta", "dtheta", "tau")}
        d["t"], d["x"] = g["time"][:], g["extras/pad_x"][:]
    return d


def _turns(d: dict[str, np.ndarray], window: tuple[float, float], band: float = 0.02) -> str:
    sel = (d["t"] >= window[0]) & (d["t"] < window[1])
    x, dt = d["x"][sel], float(np.median(np.diff(d["t"])))
    lo, hi = np.percentile(x, 3), np.percentile(x, 97)
    lead = 1000 * (d["master_theta"][sel, 1:3] - d["slave_theta"][sel, 1:3])
    return (f"travel {lo:.3f}-{hi:.3f} m; near end {np.sum(x < lo + band) * dt:.1f} s, far end "
            f"{np.sum(x > hi - band) * dt:.1f} s; theta_m - theta_s joints 1-2 RMS "
            f"{np.sqrt(np.mean(lead ** 2, axis=0)).round(1).tolist()} mrad, range "
            f"{lead.min(axis=0).round(1).tolist()} to {lead.max(axis=0).round(1).tolist()}")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("checkpoint", type=Path)
    ap.add_argument("demos", type=Path)
    ap.add_argument("episode")
    ap.add_argument("--play", nargs=2, metavar=("PLAY_H5", "EPISODE"))
    ap.add_argument("--noise", type=float, default=0.1, help="the training's input noise (normalised)")
    a = ap.parse_args()

    from kinova_bcil.learning.policy import Policy
    from kinova_bcil.tasks.experiment import stroke_window

    window = stroke_window()
    pol = Policy.load(a.checkpoint)
    d = _load(a.demos, a.episode)
    idx = np.arange(0, len(d["t"]) - 20, 20)
    pol.reset()
    pred = np.array([np.concatenate(pol.step(d["slave_theta"][i], d["slave_dtheta"][i], d["slave_tau"][i]))
                     for i in idx])
    sel = (d["t"][idx] >= window[0]) & (d["t"][idx] < window[1])
    x = np.hstack([d["slave_theta"], d["slave_dtheta"]])[idx][sel]
    xn = pol.x_norm.transform(np.hstack([x, d["slave_tau"][idx][sel]]))[:, :12]
    for g, name in ((0, "theta"), (6, "dtheta")):
        true = np.hstack([d["master_theta"], d["master_dtheta"]])[idx + 20][sel][:, g:g + 4]
        p = pred[sel][:, g:g + 4]
        slope = [float(np.polyfit(true[:, j], p[:, j], 1)[0]) for j in range(4)]
        var = xn[:, g:g + 4].var(axis=0)
        print(f"{name}, joints 0-3: predicted / true slope {np.round(slope, 2).tolist()}, "
              f"var / (var + noise^2) {np.round(var / (var + a.noise ** 2), 2).tolist()}")
    print(f"demonstration {a.episode}: {_turns(d, window)}")
    if a.play:
        print(f"play {a.play[1]}: {_turns(_load(Path(a.play[0]), a.play[1]), window)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
