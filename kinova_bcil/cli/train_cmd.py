"""`bcil train` (the training phase, Sec. III-B) and `bcil export` (the policy as ONNX). Thin: parse, call, print."""

from __future__ import annotations

from pathlib import Path

import click

from kinova_bcil.config import DataConfig, ModelConfig, TrainConfig
from kinova_bcil.errors import BcilError


@click.command("train")
@click.argument("data", nargs=-1, required=True, type=click.Path(path_type=Path))
@click.option("--out", "out_dir", required=True, type=click.Path(path_type=Path), help="model folder to write")
@click.option("--epochs", type=int, default=100, show_default=True, help="most epochs to run")
@click.option("--batch-size", type=int, default=100, show_default=True, help="series per mini-batch")
@click.option("--window", type=int, default=200, show_default=True, help="window length (20 ms steps)")
@click.option("--stride", type=int, default=50, show_default=True, help="window stride (20 ms steps)")
@click.option("--stateful/--windows", default=False, show_default=True,
              help="whole series from t=0 with the LSTM state carried across windows (as in play), or independent "
              "windows from a zero state")
@click.option("--hidden", type=int, default=200, show_default=True, help="units per LSTM layer")
@click.option("--layers", type=int, default=4, show_default=True, help="LSTM layers")
@click.option("--lr", type=float, default=1e-3, show_default=True, help="Adam learning rate")
@click.option("--patience", type=int, default=10, show_default=True, help="epochs without improvement to stop")
@click.option("--seed", type=int, default=0, show_default=True, help="seed of split, init and batch order")
@click.option("--val-episodes", type=int, default=None, help="episodes held out for validation")
@click.option("--val-fraction", type=float, default=0.2, show_default=True, help="fraction held out, if no count")
@click.option("--device", type=click.Choice(["auto", "cpu", "cuda"]), default="auto", show_default=True)
@click.option(
    "--precision",
    type=click.Choice(["float32", "bf16"]),
    default="float32",
    show_default=True,
    help="bf16 autocast trains about 2x faster on CPUs with AMX",
)
@click.option("--clip-grad", type=float, default=None, help="clip the gradient's global norm (off by default)")
@click.option("--lr-schedule", type=click.Choice(["constant", "cosine"]), default="constant", show_default=True,
              help="cosine: decay the learning rate to lr/20 over the epochs")
@click.option("--input-noise", type=float, default=0.0, show_default=True,
              help="std of Gaussian noise on the normalised training inputs (the demo uses 0.1)")
@click.option("--snapshot", "snapshot_epochs", type=int, multiple=True,
              help="also keep this epoch's checkpoint as epoch_NNN.pt (repeatable)")
@click.option("--resume", is_flag=True, help="continue from MODEL_DIR/last.pt")
@click.option("--quiet", is_flag=True, help="print only the summary")
@click.option("--include-play", is_flag=True, help="also learn from recorded `bcil play` runs (left out by default)")
def train(
    data: tuple[Path, ...],
    out_dir: Path,
    epochs: int,
    batch_size: int,
    window: int,
    stride: int,
    stateful: bool,
    hidden: int,
    layers: int,
    lr: float,
    patience: int,
    seed: int,
    val_episodes: int | None,
    val_fraction: float,
    device: str,
    precision: str,
    clip_grad: float | None,
    lr_schedule: str,
    input_noise: float,
    snapshot_epochs: tuple[int, ...],
    resume: bool,
    quiet: bool,
    include_play: bool,
) -> None:
    """Train the LSTM policy on the episodes of DATA.h5 files; writes best.pt, last.pt, metrics.csv to --out."""
    from kinova_bcil.config import validate
    from kinova_bcil.learning.dataset import fingerprint, load_episodes
    from kinova_bcil.learning.trainer import describe_rms
    from kinova_bcil.learning.trainer import train as run

    try:
        mcfg = validate(ModelConfig, {"hidden_size": hidden, "num_layers": layers}, "options")
        dcfg = validate(
            DataConfig,
            {
                "window": window,
                "stride": stride,
                "stateful": stateful,
                "val_episodes": val_episodes,
                "val_fraction": val_fraction,
                "seed": seed,
            },
            "options",
        )
        tcfg = validate(
            TrainConfig,
            {
                "batch_size": batch_size,
                "lr": lr,
                "max_epochs": epochs,
                "patience": patience,
                "seed": seed,
                "device": device,
                "precision": precision,
                "clip_grad": clip_grad,
                "lr_schedule": lr_schedule,
                "input_noise": input_noise,
                "snapshot_epochs": list(snapshot_epochs),
            },
            "options",
        )
        episodes = load_episodes(list(data), include_play=include_play)
        # the episodes' own sample period (1, 4 or 10 ms), so data recorded on a real arm's loop train as they are
        first = (getattr(episodes[0], "attrs", None) or {}).get("control_period") if episodes else None
        if first is not None:
            dcfg = validate(DataConfig, {**dcfg.model_dump(), "control_period": float(first)}, "recorded episodes")
        res = run(
            episodes,
            out_dir,
            mcfg,
            dcfg,
            tcfg,
            files=[str(p) for p in data],
            data_fingerprint=fingerprint(list(data)),
            resume=resume,
            progress=None if quiet else (lambda s: click.echo(s, err=True)),
        )
    except BcilError as e:
        raise click.ClickException(str(e)) from None
    click.echo(
        f"best validation MSE {res.best_val:.4g} at epoch {res.best_epoch}; "
        f"{res.epochs_run} epoch(s) run{' (stopped early)' if res.stopped_early else ''}; "
        f"model in {res.out_dir / 'best.pt'}"
    )
    if res.val_rms is not None and quiet:  # otherwise the progress lines already said it
        click.echo(describe_rms(res.val_rms))


@click.command("export")
@click.argument("model", type=click.Path(path_type=Path))
@click.option("--onnx", "onnx_path", required=True, type=click.Path(path_type=Path), help="ONNX file to write")
def export(model: Path, onnx_path: Path) -> None:
    """Export MODEL (a checkpoint or a model folder) as a single-step ONNX graph with explicit h/c state."""
    from kinova_bcil.learning.export import export_onnx

    try:
        out = export_onnx(model, onnx_path)
    except BcilError as e:
        raise click.ClickException(str(e)) from None
    click.echo(f"wrote {out}")
