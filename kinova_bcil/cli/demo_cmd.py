"""`bcil demo`: identify, record, train and play on the simulator, then write a report folder."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

import click

from kinova_bcil.cli.common import (
    ProgressBars,
    bcil_errors,
    field_option,
    seed_option,
    set_stage,
    stop_arms_on_signals,
    task_option,
)
from kinova_bcil.config import TrainConfig
from kinova_bcil.errors import ConfigError
from kinova_bcil.tasks.demo.config import DemoConfig
from kinova_bcil.tasks.demo.recipes import DEFAULT, ORDER, RECIPES

if TYPE_CHECKING:
    from kinova_bcil.tasks.demo.plan import Rates
    from kinova_bcil.tasks.spec import TaskSpec

# the names `bcil demo` writes, and so replaces, in its report folder
DEMO_FILES = ("calibration.yaml", "demos*.h5", "dagger*.h5", "play*.h5", "model", "model_*", "report.md",
              "observations.json", "metrics.json", "fig_*.png", "clip_*.gif")


@click.command("demo")
@click.option("--out", default="report", show_default=True, type=click.Path(file_okay=False),
              help="report folder: a new or empty one, or one an earlier demo wrote (whose demo files are replaced)")
@click.option("--quick", is_flag=True, help="a small version (seconds, tiny model) for tests and a first look")
@seed_option("seed of the simulated operators, the split, init and batch order", DemoConfig)
@click.option("--epochs", type=click.IntRange(1, 100_000), default=None,
              help="override the number of training epochs (selection candidates past it are dropped)")
@click.option("--demos", "n_demos", type=click.IntRange(2, 1000), default=None,
              help="override the number of demonstrations (at least 2: one is held out for validation)")
@click.option("--recipe", type=click.Choice(ORDER), default=None,
              help="how the trainings spend epochs: paper (24 each, DAgger trained anew), standard (the default: "
              "12, two DAgger rounds each warm-started for 4) or lean (8, one DAgger round warm-started for 3); the "
              "network is the paper's in each")
@click.option("--budget", type=click.FloatRange(min=1, max=100_000), default=None, metavar="MINUTES",
              help="measure this machine and take the largest recipe whose ETA fits in MINUTES")
@field_option("--threads", model=TrainConfig, field="threads", type=click.IntRange(1, 256),
              help="CPU threads of each training (default: torch's, one per core); a model is trained to the bit "
              "again only at the same count")
@task_option
@bcil_errors
@stop_arms_on_signals
def demo(out: str, quick: bool, seed: int, epochs: int | None, n_demos: int | None, recipe: str | None,
         budget: float | None, threads: int | None, task_file: str | None) -> None:
    """The paper's experiment end to end on the simulated pair of arms, with a Markdown report and figures; every
    run is judged by the task spec (--task; --quick: data/task_mopping_quick.yaml). The plan and its ETA are
    printed before any work."""
    from pydantic import ValidationError

    from kinova_bcil.config import describe_validation
    from kinova_bcil.fileio import claim_folder, json_keys
    from kinova_bcil.tasks.demo import run_demo
    from kinova_bcil.tasks.spec import load_task

    if quick and (recipe or budget):
        raise ConfigError("demo: --quick is its own small size; drop --recipe and --budget, or --quick")
    if recipe and budget:
        raise ConfigError("demo: give --recipe or --budget, not both (--budget chooses the recipe)")
    cfg = DemoConfig.quick() if quick else RECIPES[recipe or DEFAULT].apply(DemoConfig())
    data = cfg.model_dump()
    data["seed"] = seed
    if epochs is not None:
        data["train"]["max_epochs"] = epochs
        # candidate checkpoints past the last epoch would never be written: choose among those that will be
        data["select_epochs"] = [e for e in data["select_epochs"] if e <= epochs]
    if n_demos is not None:
        data["n_demos"] = n_demos
    if threads is not None:
        data["train"]["threads"] = threads
    try:  # validated again: model_copy(update=...) would take any value unchecked
        cfg = DemoConfig.model_validate(data)
    except ValidationError as e:
        raise ConfigError(f"demo: {describe_validation(e)}") from None
    task = load_task(task_file, quick=quick)
    task.check_demo(cfg.operator.duration, cfg.change_time)  # before the folder is touched
    rates = None
    if budget is not None:
        cfg, rates = choose_recipe(cfg, task, budget, epochs, n_demos)
    # before anything runs: a report that cannot be written, or would replace files the demo did not write, is not
    # started (a report folder from before the mark is known by its metrics.json)
    claim_folder(Path(out), "demo", DEMO_FILES,
                 made_by=lambda p: json_keys(p / "metrics.json", ("condition", "selected", "runs")))
    ctx = click.get_current_context()
    bars = ProgressBars()

    def emit(line: str) -> None:
        if line.startswith("[") and "] " in line:  # "[3/5] train: ..." starts a stage
            set_stage(ctx, line.split("] ", 1)[1].split(":", 1)[0])
        bars.line(line)

    try:
        res = run_demo(Path(out), cfg, emit=emit, tick=bars.tick, task=task, rates=rates)
    finally:
        bars.close()
    click.echo(f"report: {res.out / 'report.md'}")
    for k, v in res.stage_times.items():
        click.echo(f"  {k:10s} {v:8.1f} s")


def choose_recipe(cfg: DemoConfig, task: TaskSpec, budget: float, epochs: int | None, n_demos: int | None
                  ) -> tuple[DemoConfig, Rates]:
    """The largest recipe whose ETA on this machine fits `budget` minutes (cfg's other sizes kept), said in one
    line, and the machine's measured rates.

    :raises ConfigError: not even the smallest recipe fits"""
    from kinova_bcil.tasks.demo.plan import measure, plan, total

    if epochs is not None:
        raise ConfigError("demo: --budget chooses the epochs; drop --epochs or --budget")
    click.echo(f"measuring this machine for a {budget:g} min budget ...")
    rates = measure(cfg)
    etas = {name: total(plan(RECIPES[name].apply(cfg), task, rates)) / 60 for name in ORDER}
    fits = [name for name in ORDER if etas[name] <= budget]
    if not fits:
        raise ConfigError(f"demo: no recipe fits {budget:g} min on this machine: the smallest ({ORDER[0]}) needs "
                          f"about {etas[ORDER[0]]:.0f} min; give --budget {etas[ORDER[0]]:.0f} or more")
    name = fits[-1]
    others = ", ".join(f"{n} {etas[n]:.0f} min" for n in ORDER if n != name)
    click.echo(f"budget {budget:g} min: recipe {name} (ETA {etas[name]:.0f} min; {others})")
    return RECIPES[name].apply(cfg), rates
