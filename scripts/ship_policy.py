"""Ship a demo run's played policy with the package: data/policies/NAME/ (best.pt, provenance.json, references.json).

    python scripts/ship_policy.py REPORT_FOLDER [--name demo] [--command "bcil demo --out report"] [--force]

The checkpoint is the one the report played (metrics.json's `model`/selected.pt), saved without its optimiser
state; provenance.json holds the command, recipe, seed, task spec and the report's verdict per condition;
references.json the demonstrations' figures under each profile of the task spec, so that `bcil play NAME` judges a
run without the demonstrations' files.
"""

from __future__ import annotations

import argparse
import dataclasses
import glob
import json
import subprocess
import sys
from pathlib import Path

from kinova_bcil.fileio import atomic_write_text
from kinova_bcil.learning import shipped
from kinova_bcil.learning.checkpoint import load_checkpoint, save_checkpoint
from kinova_bcil.tasks.spec import file_references, load_task


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("report", type=Path)
    ap.add_argument("--name", default="demo")
    ap.add_argument("--command", default="bcil demo --out report", help="the command that made the report")
    ap.add_argument("--force", action="store_true", help="replace a shipped policy of that name")
    a = ap.parse_args()
    metrics = json.loads((a.report / "metrics.json").read_text())
    model_dir = a.report / metrics["model"]
    source = model_dir / "selected.pt" if (model_dir / "selected.pt").is_file() else model_dir / "best.pt"
    dest = shipped.SHIPPED_DIR / a.name
    if dest.exists() and not a.force:
        print(f"error: {dest} exists: give --force to replace it", file=sys.stderr)
        return 2
    task = load_task(metrics["task"]["file"]) if Path(metrics["task"]["file"]).is_file() else load_task()
    if task.fingerprint() != metrics["task"]["fingerprint"]:
        print("error: the report was judged under another task spec than the one found", file=sys.stderr)
        return 2
    ck = load_checkpoint(source)
    demos = sorted(Path(p) for p in glob.glob(str(a.report / "demos*.h5")))
    refs = file_references(task, demos, "the demo run it was trained in")
    plays = [r for r in metrics["runs"] if r["role"] == "play" and r["method"] == "policy"]
    report_md = (a.report / "report.md").read_text()
    recipe = report_md.split("Recipe: **", 1)[1].split("**", 1)[0] if "Recipe: **" in report_md else "?"
    try:
        commit = subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True, check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        commit = "unknown"
    prov = {
        "command": a.command, "recipe": recipe, "seed": plays[0]["seed"] if plays else None,
        "code_commit": commit, "checkpoint": f"{metrics['model']}/{source.name}", "selected": metrics["selected"],
        "epoch": ck.epoch, "precision": ck.precision,
        "task_version": task.version, "task_fingerprint": task.fingerprint(),
        "meets": {r["label"].removeprefix("policy "): bool(r["meets_condition"]) for r in plays},
        "plays": [{k: r[k] for k in ("label", "mop_length", "strokes", "stroke_period_mean", "stroke_interval_mean",
                                     "stroke_length_mean", "stroke_contact_share", "first_stroke_start",
                                     "meets_condition")} for r in plays],
    }
    dest.mkdir(parents=True, exist_ok=True)
    save_checkpoint(dest / shipped.CHECKPOINT, dataclasses.replace(ck, optimizer_state=None))
    atomic_write_text(dest / shipped.PROVENANCE, json.dumps(shipped.jsonable(prov), indent=2) + "\n")
    atomic_write_text(dest / shipped.REFERENCES, json.dumps(
        {name: shipped.jsonable(dataclasses.asdict(r)) for name, r in refs.items()}, indent=2) + "\n")
    print(f"shipped {source} as {dest} ({(dest / shipped.CHECKPOINT).stat().st_size / 1e6:.1f} MB)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
