"""The reduced `bcil evaluate` of docs/findings.md: 2 seeds of a 2 x 100 LSTM trained 12 epochs (no selection) on a
demo folder's 15 demonstrations, played at 460-550 mm and at 480 <-> 530 mm.

    python scripts/evaluate_reduced.py OUT DEMO_FOLDER
"""

import sys
from pathlib import Path

from kinova_bcil.config import ModelConfig
from kinova_bcil.tasks.demo import DemoConfig
from kinova_bcil.tasks.evaluate import EvaluateConfig, run_evaluate

if __name__ == "__main__":  # the pool's spawned workers import this file too
    d = DemoConfig()
    d = d.model_copy(update={"model": ModelConfig(hidden_size=100, num_layers=2),
                             "train": d.train.model_copy(update={"max_epochs": 12}),
                             "select_epochs": [], "select_lengths": [], "select_change": None})
    cfg = EvaluateConfig(seeds=2, lengths=[0.46, 0.48, 0.50, 0.53, 0.55], demo=d, workers=2)
    run_evaluate(Path(sys.argv[1]), cfg, Path(sys.argv[2]), emit=lambda s: print(s, flush=True))
