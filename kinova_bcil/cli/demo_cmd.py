"""`bcil demo`: identify, record, train and play on the simulator, then write a report folder."""

from __future__ import annotations

from pathlib import Path

import click

from kinova_bcil.cli.common import ProgressBars, bcil_errors, set_stage


@click.command("demo")
@click.option("--out", default="report", show_default=True, type=click.Path(file_okay=False),
              help="report folder (its demo files are replaced)")
@click.option("--quick", is_flag=True, help="a small version (seconds, tiny model) for tests and a first look")
@click.option("--seed", type=int, default=0, show_default=True)
@click.option("--epochs", type=int, default=None, help="override the number of training epochs")
@click.option("--demos", "n_demos", type=int, default=None, help="override the number of demonstrations")
@bcil_errors
def demo(out: str, quick: bool, seed: int, epochs: int | None, n_demos: int | None) -> None:
    """The paper's experiment end to end on the simulated pair of arms, with a Markdown report and figures."""
    from kinova_bcil.tasks.demo import DemoConfig, run_demo

    cfg = DemoConfig.quick() if quick else DemoConfig()
    cfg = cfg.model_copy(update={"seed": seed})
    if epochs is not None:
        cfg = cfg.model_copy(update={"train": cfg.train.model_copy(update={"max_epochs": epochs})})
    if n_demos is not None:
        cfg = cfg.model_copy(update={"n_demos": n_demos})
    ctx = click.get_current_context()
    bars = ProgressBars()

    def emit(line: str) -> None:
        if line.startswith("[") and "] " in line:  # "[3/5] train: ..." starts a stage
            set_stage(ctx, line.split("] ", 1)[1].split(":", 1)[0])
        bars.line(line)

    try:
        res = run_demo(Path(out), cfg, emit=emit, tick=bars.tick)
    finally:
        bars.close()
    click.echo(f"report: {res.out / 'report.md'}")
    for k, v in res.stage_times.items():
        click.echo(f"  {k:10s} {v:8.1f} s")
