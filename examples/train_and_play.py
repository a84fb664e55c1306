"""Train a policy on recorded demonstrations, then let it mop on the simulator in the master's place.

    python examples/teleop_and_record.py --out demos.h5 --episodes 6
    python examples/train_and_play.py demos.h5 --model model/

The model is the paper's (an LSTM of 4 x 200 units) unless --hidden / --layers say otherwise; the play run's task
metrics are those `bcil play` prints.
"""

from __future__ import annotations

import argparse
import math
import sys

import kinova_bcil as kb
from kinova_bcil.config import MOP_LENGTH
from kinova_bcil.errors import BcilError


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("data", nargs="+", help="HDF5 episode files (bcil record, examples/teleop_and_record.py)")
    p.add_argument("--model", default="model", help="training folder to write (refused if it holds a model)")
    p.add_argument("--epochs", type=int, default=50, help="at most this many epochs")
    p.add_argument("--hidden", type=int, default=200, help="LSTM units per layer")
    p.add_argument("--layers", type=int, default=4, help="LSTM layers")
    p.add_argument("--window", type=int, default=200, help="training window (network steps of 20 ms)")
    p.add_argument("--mop-length", type=float, default=MOP_LENGTH, help="the mop the policy plays with (m)")
    p.add_argument("--duration", type=float, default=None, help="play run (s; default the task spec's, 74 s)")
    a = p.parse_args(argv)
    if min(a.epochs, a.hidden, a.layers, a.window) < 1 or (a.duration is not None and not a.duration > 0):
        p.error("give --epochs, --hidden, --layers and --window of at least 1 and a --duration above 0 s")
    try:
        episodes = kb.load_episodes(a.data)
        result = kb.train(episodes, a.model, model_cfg=kb.ModelConfig(hidden_size=a.hidden, num_layers=a.layers),
                          data_cfg=kb.DataConfig(window=a.window, stride=max(1, a.window // 4)),
                          train_cfg=kb.TrainConfig(max_epochs=a.epochs), files=a.data)
        print(f"trained: best validation MSE {result.best_val:.4g} at epoch {result.best_epoch}")
        with kb.Rig.simulated(mop_length=a.mop_length, with_master=False) as rig:
            report = rig.play(a.model, a.duration, label=f"policy {a.model}")
        m, r = report.metrics, report.result
        if math.isnan(m.contact_share):  # no metric without the stroke window (a short run)
            print(f"play: {r.cycles} cycles, {r.reason}; the run ended before the task's stroke window")
        else:
            print(f"play: {r.cycles} cycles, {r.reason}; pad on desk {100 * m.contact_share:.1f}% of stroke time, "
                  f"force mean {m.force_mean:.1f} N, {report.strokes.count} strokes")
    except BcilError as e:  # bad data, an occupied model folder: one line, no traceback
        print(f"error: {e}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
