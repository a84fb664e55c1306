"""What the play run's length costs: an evaluation's DAgger models re-selected and replayed in longer runs.

    python scripts/longer_runs.py EVALUATION DEMO_FOLDER --out FILE.json [--run 74] [--window-end 71.3]
    python scripts/longer_runs.py - REPORT --checkpoint REPORT/model_dagger1/selected.pt --out FILE.json

EVALUATION is a `bcil evaluate --out` folder (its model_dagger<R>_seed<S>/ folders, the last round's), DEMO_FOLDER
the `bcil demo` folder whose calibration and demonstrations it used. Every run lasts --run seconds and is scored
three ways, each with the play condition of the task spec's strict profile (4 strokes, period and length within
25%, pad down 90%: the pass mark before task spec version 2, which took its figures from here):
  - "now": its first strict play_duration seconds, in the strict stroke window (16-56 s), as bcil scored then;
  - "run": the whole run, in that window (a stroke that starts in the window may end after today's run);
  - "window": the whole run, in a window to --window-end (default: four strokes at the slowest tempo the period
    bound allows, 16 + 4 x 1.25 x the demonstrations' period).
Each seed's epoch is picked on the demo's selection runs as the demo picks it (Candidate.rank), once per scoring,
and each pick plays the sweep (bcil evaluate's lengths and changes). With --checkpoint, that one checkpoint (a demo
report's played model) plays the paper's three conditions instead. Nothing in the package changes: this measures
what a longer run would give, for the decision on the run's length; docs/findings.md has the figures.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any

SCORES = ("now", "run", "window")


def _score(job: tuple[Any, ...]) -> dict[str, Any]:
    """Play one run for `run_s` seconds and score it three ways."""
    import numpy as np
    import torch

    from kinova_bcil.config import CalibrationConfig, load_yaml
    from kinova_bcil.tasks.demo.workers import PlayJob, PlayRun, play_job
    from kinova_bcil.tasks.metrics import mopping_metrics, stroke_metrics
    from kinova_bcil.tasks.session import ControlSetup
    from kinova_bcil.tasks.spec import load_task

    demos, ck, seed, name, L, change, run_s, windows, now_s, ref = job
    torch.set_num_threads(1)  # one run a core
    setup = ControlSetup.demo(load_yaml(Path(demos) / "calibration.yaml", CalibrationConfig))
    run = PlayRun(f"policy {name}", "policy", L, change, checkpoint=Path(ck))
    task = load_task()
    task = task.model_copy(update={"play_duration": run_s, "stroke_window": windows["now"]})
    (pr,) = play_job(PlayJob(None, [run], setup, seed, task), lambda _t: None)
    tr, out = pr.trace, {"checkpoint": ck, "seed": seed, "condition": name, "completed": bool(pr.result.completed)}
    for key in SCORES:
        keep = tr.t < (now_s if key == "now" else run_s)
        args = (tr.t[keep], tr.pad_force[keep], tr.pad_xy[keep], windows[key])
        k, m = stroke_metrics(*args), mopping_metrics(*args)
        why = _condition().failures(k, m.excess_events, ref) + ([] if pr.result.completed else ["stopped"])
        out[key] = {"strokes": k.count, "period": k.period_mean, "length": k.length_mean,
                    "contact": float(np.nan_to_num(k.contact_share)), "excess": m.excess_events, "misses": why,
                    "starts": [round(s.start, 1) for s in k.strokes]}
    return out


def _condition() -> Any:
    """The strict profile's condition of the default task spec (its contact a fixed share)."""
    from kinova_bcil.tasks.metrics import PlayCondition
    from kinova_bcil.tasks.spec import load_task

    p = load_task().strict
    return PlayCondition(p.min_strokes, p.tolerance.period, p.tolerance.length, float(p.contact.share or 0.9))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("evaluation", type=Path)
    ap.add_argument("demos", type=Path)
    ap.add_argument("--out", type=Path, required=True, help="JSON file of every run's three scorings")
    ap.add_argument("--run", type=float, default=74.0, help="run length (s)")
    ap.add_argument("--window-end", type=float, default=None, help="end of the longer stroke window (s)")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--checkpoint", type=Path, default=None,
                    help="play only this checkpoint at 480 mm, 530 mm and 480 -> 530 mm (EVALUATION is not read)")
    a = ap.parse_args()

    from kinova_bcil.recording.reader import read_episodes
    from kinova_bcil.tasks.demo.analysis import Candidate
    from kinova_bcil.tasks.evaluate import EvaluateConfig, _conditions
    from kinova_bcil.tasks.metrics import recorded_strokes, reference_strokes
    from kinova_bcil.tasks.spec import load_task

    cfg = EvaluateConfig()
    d = cfg.demo
    files = sorted(a.demos.glob("demos*.h5"))
    rounds = [] if a.checkpoint else sorted(a.evaluation.glob(f"model_dagger{d.dagger_rounds}_seed*"))
    if a.checkpoint is not None and not a.checkpoint.is_file():
        print(f"{a.checkpoint}: no such checkpoint", file=sys.stderr)
        return 1
    if not files or not (rounds or a.checkpoint):
        print(f"{a.demos} needs demos*.h5 and {a.evaluation} model_dagger{d.dagger_rounds}_seed*/", file=sys.stderr)
        return 1
    if a.out.exists():
        print(f"{a.out} exists: give a new file", file=sys.stderr)
        return 1
    strict = load_task().strict
    win, now_s = strict.stroke_window, strict.play_duration
    ref = reference_strokes([recorded_strokes(ep.time, ep.extras, win) for f in files for ep in read_episodes(f)])
    end = a.window_end or win[0] + strict.min_strokes * (1 + strict.tolerance.period) * ref[0]
    windows = {"now": win, "run": win, "window": (win[0], end)}
    if a.run < max(now_s, end):
        print(f"--run {a.run}: give at least {max(now_s, end):.1f} s", file=sys.stderr)
        return 1
    t0 = time.perf_counter()
    pool = ProcessPoolExecutor(a.workers, mp_context=mp.get_context("spawn"))

    def play(cks: list[str], plan: list[tuple[str, float, Any]], seed: int) -> list[dict[str, Any]]:
        jobs = [(str(a.demos), ck, seed, n, L, c, a.run, windows, now_s, ref) for ck in cks for n, L, c in plan]
        return list(pool.map(_score, jobs))

    doc: dict[str, Any] = {"run_s": a.run, "windows": windows, "now_s": now_s, "reference": ref, "seeds": {}}
    if a.checkpoint is not None:
        (l480, l530), change = d.play_lengths, (d.change_time, d.play_lengths[1], d.change_ramp)
        paper = [("480 mm", l480, None), ("530 mm", l530, None), ("480 -> 530 mm", l480, change)]
        doc["paper"] = play([str(a.checkpoint)], paper, d.seed)
        for r in doc["paper"]:
            print(f"{r['condition']}: " + "; ".join(
                f"{k} {r[k]['strokes']} strokes, {100 * r[k]['contact']:.1f}%, "
                + ("meets" if not r[k]["misses"] else ", ".join(r[k]["misses"])) for k in SCORES), flush=True)
    for folder in rounds:
        seed = int(folder.name.rsplit("seed", 1)[1])
        cks = [str(folder / f"epoch_{e:03d}.pt") for e in sorted(set(d.select_epochs))]
        sel = play(cks, d.selection_runs(), seed)
        picks = {}
        for key in SCORES:
            cands = [Candidate.of(int(Path(ck).stem.split("_")[1]), [
                {"stroke_contact_share": r[key]["contact"], "meets_condition": not r[key]["misses"],
                 "excess_events": r[key]["excess"], "completed": r["completed"], "strokes": r[key]["strokes"]}
                for r in sel if r["checkpoint"] == ck]) for ck in cks]
            picks[key] = max(cands, key=Candidate.rank).epoch
        sweeps = {e: play([str(folder / f"epoch_{e:03d}.pt")], _conditions(cfg), seed) for e in set(picks.values())}
        doc["seeds"][seed] = {"picks": picks, "selection": sel, "sweep": {str(e): r for e, r in sweeps.items()}}
        print(f"seed {seed}: picks {picks}; sweep runs meeting the condition, scored with its pick: "
              + ", ".join(f"{k} {sum(not r[k]['misses'] for r in sweeps[picks[k]])}/{len(sweeps[picks[k]])}"
                          for k in SCORES), flush=True)
    pool.shutdown()
    doc["seconds"] = time.perf_counter() - t0
    tmp = a.out.with_suffix(".tmp")
    tmp.write_text(json.dumps(doc, indent=1, default=float))
    tmp.replace(a.out)
    print(f"{doc['seconds']:.0f} s; wrote {a.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
