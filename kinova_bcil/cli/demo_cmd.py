"""`bcil demo`: identify, record, train and play on the simulator, then write a report folder."""

from __future__ import annotations

from pathlib import Path

import click

from kinova_bcil.cli.common import (
    ProgressBars,
    bcil_errors,
    seed_option,
    set_stage,
    stop_arms_on_signals,
    task_option,
)
from kinova_bcil.errors import ConfigError

# the names `bcil demo` writes, and so replaces, in its report folder
DEMO_FILES = ("calibration.yaml", "demos*.h5", "dagger*.h5", "play*.h5", "model", "model_*", "report.md",
              "observations.json", "metrics.json", "fig_*.png", "clip_*.gif")


@click.command("demo")
@click.option("--out", default="report", show_default=True, type=click.Path(file_okay=False),
              help="report folder: a new or empty one, or one an earlier demo wrote (whose demo files are replaced)")
@click.option("--quick", is_flag=True, help="a small version (seconds, tiny model) for tests and a first look")
@seed_option("seed of the simulated operators, the split, init and batch order")
@click.option("--epochs", type=click.IntRange(1, 100_000), default=None,
              help="override the number of training epochs (selection candidates past it are dropped)")
@click.option("--demos", "n_demos", type=click.IntRange(2, 1000), default=None,
              help="override the number of demonstrations (at least 2: one is held out for validation)")
@task_option
@bcil_errors
@stop_arms_on_signals
def demo(out: str, quick: bool, seed: int, epochs: int | None, n_demos: int | None, task_file: str | None) -> None:
    """The paper's experiment end to end on the simulated pair of arms, with a Markdown report and figures; every
    run is judged by the task spec (--task; --quick: data/task_mopping_quick.yaml)."""
    from pydantic import ValidationError

    from kinova_bcil.config import describe_validation
    from kinova_bcil.fileio import claim_folder, json_keys
    from kinova_bcil.tasks.demo import DemoConfig, run_demo
    from kinova_bcil.tasks.spec import load_task

    cfg = DemoConfig.quick() if quick else DemoConfig()
    data = cfg.model_dump()
    data["seed"] = seed
    if epochs is not None:
        data["train"]["max_epochs"] = epochs
        # candidate checkpoints past the last epoch would never be written: choose among those that will be
        data["select_epochs"] = [e for e in data["select_epochs"] if e <= epochs]
    if n_demos is not None:
        data["n_demos"] = n_demos
    try:  # validated again: model_copy(update=...) would take any value unchecked
        cfg = DemoConfig.model_validate(data)
    except ValidationError as e:
        raise ConfigError(f"demo: {describe_validation(e)}") from None
    task = load_task(task_file, quick=quick)
    task.check_demo(cfg.operator.duration, cfg.change_time)  # before the folder is touched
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
        res = run_demo(Path(out), cfg, emit=emit, tick=bars.tick, task=task)
    finally:
        bars.close()
    click.echo(f"report: {res.out / 'report.md'}")
    for k, v in res.stage_times.items():
        click.echo(f"  {k:10s} {v:8.1f} s")
