"""Train one candidate recipe on a demo's recordings, choose its epoch as the demo does, play the reported runs.

    python scripts/candidates.py NAME '{"data": {"target": "offset"}, "train": {"input_noise_scale": [1, 0, 1]}}' \
        --demos REPORT [--out DIR] [--seed 0] [--threads 1] [--extra FILE.h5 ...]

REPORT is a `bcil demo --out REPORT` folder (its calibration.yaml and demos_*.h5). The JSON updates the demo's
DataConfig ("data") and TrainConfig ("train"). The candidate trains into DIR/NAME/model, its epochs 20-24 play the
demo's six selection runs, the chosen one plays 480 mm, 530 mm and 480 -> 530 mm, and DIR/NAME/result.json holds
every run's strokes (docs/findings.md, "Targets: absolute, offsets, and a blend"). --extra adds recordings to the
training set only (DAgger's, from scripts/dagger.py); the demonstrations alone give the reference strokes. With
--threads 1 two candidates share 2 cores without slowing each other's oneDNN threads (pin each with `taskset -c N`).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path
from typing import Any


def _num(x: float) -> float | None:
    return None if math.isnan(x) else round(float(x), 4)

def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("name")
    ap.add_argument("updates", help="JSON: {'data': {...}, 'train': {...}}")
    ap.add_argument("--demos", type=Path, required=True, help="a bcil demo report folder")
    ap.add_argument("--out", type=Path, default=Path("candidates"))
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--extra", type=Path, nargs="*", default=[], help="more recordings to train on (not reference)")
    ap.add_argument("--task", type=Path, default=None, help="task spec YAML (default: data/task_mopping.yaml)")
    a = ap.parse_args()

    from kinova_bcil.config import CalibrationConfig, load_yaml
    from kinova_bcil.learning.dataset import fingerprint, load_episodes
    from kinova_bcil.learning.trainer import train
    from kinova_bcil.recording.reader import read_episodes
    from kinova_bcil.tasks.demo.analysis import DemoResult, meets
    from kinova_bcil.tasks.demo.config import DemoConfig
    from kinova_bcil.tasks.demo.pipeline import select
    from kinova_bcil.tasks.demo.workers import PlayRun, deal, play_shares
    from kinova_bcil.tasks.experiment import PlayReport
    from kinova_bcil.tasks.session import ControlSetup
    from kinova_bcil.tasks.spec import load_task, references

    upd: dict[str, Any] = json.loads(a.updates)
    files = sorted(a.demos.glob("demos*.h5"))
    if not files or not (a.demos / "calibration.yaml").is_file():
        print(f"{a.demos}: not a demo folder (needs calibration.yaml and demos*.h5)", file=sys.stderr)
        return 1
    base = DemoConfig(workers=1, seed=a.seed)
    cfg = base.model_copy(update={
        "train": base.train.model_validate({**base.train.model_dump(), **upd.get("train", {})}),
        "data": base.data.model_validate({**base.data.model_dump(), **upd.get("data", {})}),
    })
    out = a.out / a.name
    out.mkdir(parents=True, exist_ok=True)
    cal = load_yaml(a.demos / "calibration.yaml", CalibrationConfig)
    setup = ControlSetup.demo(cal)
    say = lambda s: print(a.name, s, flush=True)  # noqa: E731
    t0 = time.perf_counter()
    tcfg = cfg.train.model_copy(update={"seed": a.seed, "snapshot_epochs": sorted(set(cfg.select_epochs)),
                                        "threads": a.threads})
    missing = [f for f in a.extra if not f.is_file()]
    if missing:
        print(f"--extra {missing[0]}: no such recording", file=sys.stderr)
        return 1
    tfiles = [*files, *a.extra]
    train(load_episodes(tfiles), out / "model", cfg.model, cfg.data, tcfg, files=[str(f) for f in tfiles],
          data_fingerprint=fingerprint(tfiles), force=True, progress=say)
    task = load_task(a.task)
    res = DemoResult(out, task=task)
    eps = [e for f in files for e in read_episodes(f)]
    res.demo_strokes = task.demonstration_strokes("pass", eps)
    res.refs = references(task, eps, f"the demonstrations of {a.demos}")
    chosen = select(out / "model", cfg, res, setup, say)
    short, long_ = cfg.play_lengths
    runs = [PlayRun(f"policy {n}", "policy", L, ch, checkpoint=chosen, condition=n) for n, L, ch in
            [("480 mm", short, None), ("530 mm", long_, None),
             ("480 -> 530 mm", short, (cfg.change_time, long_, cfg.change_ramp))]]
    played = play_shares(deal(len(runs), [None]), runs, setup, a.seed, task, lambda s: None)

    def entry(p: PlayReport) -> dict[str, Any]:
        s = p.strokes
        return {"label": p.label, "meets": bool(meets(p, task, res.refs)), "strokes": s.count,
                "period": _num(s.period_mean), "length": _num(s.length_mean), "contact": _num(s.contact_share),
                "first_contact": _num(s.first_contact), "starts": [round(k.start, 2) for k in s.strokes],
                "excess": p.metrics.excess_events}

    result = {"name": a.name, "updates": upd, "seed": a.seed, "extra": [str(f) for f in a.extra],
              "task": task.header(),
              "selected": res.selected,
              "selection": [{"epoch": c.epoch, "met": c.met, "strokes_mean": c.strokes_mean,
                             "contact_mean": c.contact_mean} for c in res.selection],
              "selection_runs": [{"epoch": e, **entry(p)} for e, p in res.selection_runs],
              "play": [entry(p) for p in played], "wall_s": round(time.perf_counter() - t0, 1)}
    (out / "result.json").write_text(json.dumps(result, indent=1))
    for p in result["play"]:
        say(f"{p['label']}: {p['strokes']} strokes, period {p['period']} s, length {p['length']} m, "
            f"contact {p['contact']}, starts {p['starts']}, meets {p['meets']}")
    return 0

if __name__ == "__main__":
    sys.exit(main())
