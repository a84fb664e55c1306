"""`bcil evaluate`: K training seeds of the policy and its baselines over a sweep of mop lengths and changes."""

from __future__ import annotations

from pathlib import Path

import click

from kinova_bcil.cli.common import bcil_errors, field_option, task_option
from kinova_bcil.cli.params import Sweep
from kinova_bcil.config import TrainConfig
from kinova_bcil.errors import ConfigError
from kinova_bcil.tasks.demo.recipes import DEFAULT, ORDER, RECIPES
from kinova_bcil.tasks.evaluate import EvaluateConfig

_DEFAULT = EvaluateConfig()


# the names `bcil evaluate` writes, and so replaces, in its folder
EVALUATE_FILES = ("evaluate.json", "evaluate.md", "evaluate.png", "model_*seed*", "dagger*_seed*.h5")


def _earlier_evaluation(folder: Path) -> bool:
    """An evaluation folder from before the mark: its report, or a seed's training (an interrupted run's)."""
    from kinova_bcil.fileio import json_keys

    return json_keys(folder / "evaluate.json", ("seeds", "methods", "summary")) or any(
        (m / "last.pt").is_file() for m in folder.glob("model_*seed*"))


@click.command("evaluate")
@click.option("--out", default="evaluation", show_default=True, type=click.Path(file_okay=False),
              help="folder for evaluate.md, evaluate.json, evaluate.png, the recordings and models (its reports and "
              "recordings are replaced; its models only with --resume or --force)")
# None: the config's (EvaluateConfig's, or with --quick its small version's), shown in --help from the config
@click.option("--seeds", type=click.IntRange(1, 50), default=None,
              help=f"training seeds K  [default: {_DEFAULT.seeds}]")
@click.option("--lengths", type=Sweep(), default=None,
              help=f"mop lengths of the sweep (m)  [default: {Sweep.text(_DEFAULT.lengths)}]")
@click.option("--demos", type=click.Path(exists=True, file_okay=False, path_type=Path), default=None,
              help="a `bcil demo` report folder: use its calibration.yaml and demos*.h5 instead of recording anew")
@field_option("--workers", model=EvaluateConfig, field="workers", type=click.IntRange(1, 64),
              help="processes of the local pool")
@click.option("--ray", "ray_address", default=None, metavar="ADDRESS",
              help="run the jobs on this Ray cluster (needs the ray extra; the folders must be shared)")
@click.option("--quick", is_flag=True, help="a small version (tiny model, two seeds, one length, a change each way)")
@click.option("--resume", is_flag=True,
              help="keep the models --out holds that were trained on the same data and settings (and the DAgger "
              "recordings their own leader made), continue the interrupted ones, retrain the others")
@click.option("--force", is_flag=True, help="retrain every model --out holds")
@click.option("--ablate", type=click.Choice(["force"]), default=None,
              help="force: play each trained network (the policy, conventional IL) again with its torque inputs held "
              "at their training mean, and report the drop per condition")
@click.option("--recipe", type=click.Choice(ORDER), default=None,
              help=f"how the trainings spend epochs, as `bcil demo --recipe` (default {DEFAULT}): one seed trains "
              "the model `bcil demo` trains with the same recipe")
@field_option("--threads", model=TrainConfig, field="threads", type=click.IntRange(1, 256),
              help="CPU threads of each training (default: torch's, one per core); a model is trained to the bit "
              "again only at the same count")
@task_option
@bcil_errors
def evaluate(out: str, seeds: int | None, lengths: list[float] | None, demos: Path | None, workers: int,
             ray_address: str | None, quick: bool, resume: bool, force: bool, ablate: str | None,
             recipe: str | None, threads: int | None, task_file: str | None) -> None:
    """Train K seeds on the same demonstrations and play the policy, motion copying and conventional IL at a
    sweep of mop lengths and at length changes both ways; per condition, the success rate with its 95% Wilson
    interval and each metric's mean and range over seeds. Runs are judged by the task spec (--task; --quick:
    data/task_mopping_quick.yaml), and by its strict profile beside it."""
    from kinova_bcil.fileio import claim_folder
    from kinova_bcil.tasks.evaluate import run_evaluate
    from kinova_bcil.tasks.spec import load_task

    if quick and recipe:
        raise ConfigError("evaluate: --quick is its own small size; drop --recipe or --quick")
    cfg = EvaluateConfig.quick() if quick else EvaluateConfig()
    update: dict[str, object] = {"workers": workers, "ablate": ablate}
    demo = RECIPES[recipe].apply(cfg.demo) if recipe is not None else cfg.demo
    if threads is not None:
        demo = demo.model_copy(update={"train": demo.train.model_copy(update={"threads": threads})})
    update["demo"] = demo
    if seeds is not None:
        update["seeds"] = seeds
    if lengths is not None:
        update["lengths"] = lengths
    cfg = cfg.model_copy(update=update)
    task = load_task(task_file, quick=quick)
    task.check_demo(cfg.demo.operator.duration, cfg.demo.change_time)  # before the folder is touched
    # its own demonstrations and calibration only when it records them (without --demos)
    names = EVALUATE_FILES + (() if demos is not None else ("demos*.h5", "calibration.yaml"))
    claim_folder(Path(out), "evaluate", names, made_by=_earlier_evaluation)
    doc = run_evaluate(Path(out), cfg, demos, ray_address, emit=lambda s: click.echo(s, err=True), resume=resume,
                       force=force, task=task)
    click.echo(f"evaluation: {Path(out) / 'evaluate.md'}")
    for m in cfg.methods:
        met = sum(s["met"] for s in doc["summary"][m].values())
        total = sum(s["seeds"] for s in doc["summary"][m].values())
        strict = sum(s["met_strict"] for s in doc["summary"][m].values())
        click.echo(f"  {m:16s} meets the condition in {met} of {total} runs ({strict} by the strict profile)")
    ab = doc.get("ablation") or {"methods": []}
    for m in ab["methods"]:
        met = sum(s["met"] for s in ab["summary"][m].values())
        total = sum(s["seeds"] for s in ab["summary"][m].values())
        click.echo(f"  {m + ', torque held':16s} meets the condition in {met} of {total} runs")
