"""`bcil train` (the training phase, Sec. III-B) and `bcil export` (the policy as ONNX). Thin: parse, call, print."""

from __future__ import annotations

from pathlib import Path

import click

from kinova_bcil.cli.common import ProgressBars
from kinova_bcil.config import DataConfig, ModelConfig, TrainConfig
from kinova_bcil.errors import BcilError


@click.command("train")
@click.argument("data", nargs=-1, required=True, type=click.Path(path_type=Path))
@click.option("--out", "out_arg", required=True, help="model folder to write")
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
    type=click.Choice(["auto", "float32", "bf16"]),
    default="float32",
    show_default=True,
    help="bf16 autocast trains about 2x faster on CPUs with AMX; auto: bf16 where a probe shows it runs, else float32",
)
@click.option("--clip-grad", type=float, default=None, help="clip the gradient's global norm (off by default)")
@click.option("--lr-schedule", type=click.Choice(["constant", "cosine"]), default="constant", show_default=True,
              help="cosine: decay the learning rate to lr/20 over the epochs")
@click.option("--input-noise", type=float, default=0.0, show_default=True,
              help="std of Gaussian noise on the normalised training inputs (the demo uses 0.1)")
@click.option("--input-noise-scale", type=(float, float, float), default=(1.0, 1.0, 1.0), show_default=True,
              metavar="THETA DTHETA TAU", help="--input-noise's multiplier on the angle, velocity and torque inputs")
@click.option("--snapshot", "snapshot_epochs", type=int, multiple=True,
              help="also keep this epoch's checkpoint as epoch_NNN.pt (repeatable)")
@click.option("--resume", is_flag=True, help="continue from MODEL_DIR/last.pt")
@click.option("--force", is_flag=True, help="replace the model in an occupied --out folder")
@click.option("--quiet", is_flag=True, help="print only the summary")
@click.option("--include-play", is_flag=True, help="also learn from recorded `bcil play` runs (left out by default)")
def train(
    data: tuple[Path, ...],
    out_arg: str,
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
    input_noise_scale: tuple[float, float, float],
    snapshot_epochs: tuple[int, ...],
    resume: bool,
    force: bool,
    quiet: bool,
    include_play: bool,
) -> None:
    """Train the LSTM policy on the episodes of DATA.h5 files; writes best.pt, last.pt, metrics.csv to --out.

    Under torchrun (torchrun --standalone --nproc_per_node=N $(which bcil) train ...) the processes share each
    batch's series (DistributedDataParallel; gloo on CPU, nccl on GPU) and rank 0 alone writes.
    """
    from kinova_bcil.config import validate
    from kinova_bcil.fileio import check_output_folder
    from kinova_bcil.learning.dataset import fingerprint, load_episodes
    from kinova_bcil.learning.distributed import from_environment
    from kinova_bcil.learning.trainer import (
        OWN_PATTERNS,
        describe_rms,
        holds_model,
        model_folder_error,
        pick_device,
        resolve_precision,
    )
    from kinova_bcil.learning.trainer import train as run

    bars = ProgressBars(enabled=False) if quiet else ProgressBars()
    replacing = False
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
                "input_noise_scale": input_noise_scale,
                "snapshot_epochs": list(snapshot_epochs),
            },
            "options",
        )
        if resume and force:
            raise BcilError("--resume continues the model in --out, --force replaces it: give one")
        if (why := model_folder_error(out_arg)) is not None:  # a str: Path("") would be the current folder
            raise BcilError(why)
        out_dir = Path(out_arg)
        check_output_folder(out_dir, "--out", [("one of the training files", d) for d in data], OWN_PATTERNS)
        replacing = force and holds_model(out_dir)  # the earlier model stays until the new one is complete
        if resume:
            _refuse_contradictions(click.get_current_context(), out_dir, mcfg, dcfg, tcfg)
        resolve_precision(precision, pick_device(device))  # a bf16 this machine cannot run: refused before work
        shard = from_environment(pick_device(device))  # under torchrun: this rank; else a single process
        if not shard.writer:
            bars = ProgressBars(enabled=False)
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
            force=force,
            progress=None if quiet else bars.line,
            tick=bars.tick,
            shard=shard,
        )
    except BcilError as e:
        raise click.ClickException(str(e)) from None
    except KeyboardInterrupt:
        if replacing:
            bars.close()
            click.echo(f"{out_dir}: its earlier model is kept; --force replaces it only with a complete one",
                       err=True)
        raise
    finally:
        bars.close()
    if not shard.writer:
        return
    click.echo(
        f"best validation MSE {res.best_val:.4g} at epoch {res.best_epoch}; "
        f"{res.epochs_run} epoch(s) run{' (stopped early)' if res.stopped_early else ''}; "
        f"model in {res.out_dir / 'best.pt'}"
    )
    if res.val_rms is not None and quiet:  # otherwise the progress lines already said it
        click.echo(describe_rms(res.val_rms))


# option name -> (config part, field): what a checkpoint fixes and --resume therefore cannot change
_FIXED_ON_RESUME = {
    "hidden": ("model", "hidden_size"),
    "layers": ("model", "num_layers"),
    "window": ("data", "window"),
    "stride": ("data", "stride"),
    "stateful": ("data", "stateful"),
    "val_episodes": ("data", "val_episodes"),
    "val_fraction": ("data", "val_fraction"),
    "batch_size": ("train", "batch_size"),
    "lr": ("train", "lr"),
    "patience": ("train", "patience"),
    "seed": ("train", "seed"),
    "precision": ("train", "precision"),
    "clip_grad": ("train", "clip_grad"),
    "lr_schedule": ("train", "lr_schedule"),
    "input_noise": ("train", "input_noise"),
    "input_noise_scale": ("train", "input_noise_scale"),
    "snapshot_epochs": ("train", "snapshot_epochs"),
}


def _refuse_contradictions(ctx: click.Context, out_dir: Path, *cfgs: object) -> None:
    """--resume keeps the checkpoint's model, data and optimiser settings: an option given that differs is refused."""
    from click.core import ParameterSource

    from kinova_bcil.learning.trainer import load_checkpoint

    last = out_dir / "last.pt"
    if not last.is_file():
        raise BcilError(f"{out_dir}: no last.pt to resume from")
    ck = load_checkpoint(last)
    saved = {"model": ck.model_cfg, "data": ck.data_cfg, "train": ck.train_cfg}
    asked = dict(zip(("model", "data", "train"), cfgs, strict=True))
    bad = []
    for opt, (part, name) in _FIXED_ON_RESUME.items():
        if ctx.get_parameter_source(opt) not in (ParameterSource.COMMANDLINE, ParameterSource.ENVIRONMENT):
            continue
        want, have = getattr(asked[part], name), getattr(saved[part], name)
        if want != have:
            bad.append(f"--{opt.replace('_', '-')} {want} (checkpoint: {have})")
    if bad:
        raise BcilError(f"--resume continues {last} as it was trained; these options contradict it: "
                        f"{', '.join(bad)}; drop them, or train anew into another --out")


@click.command("export")
@click.argument("model", type=click.Path(path_type=Path))
@click.option("--onnx", "onnx_path", required=True, type=click.Path(path_type=Path), help="ONNX file to write")
@click.option("--force", is_flag=True, help="replace an existing file at --onnx that is not an ONNX model")
def export(model: Path, onnx_path: Path, force: bool) -> None:
    """Export MODEL (a checkpoint or a model folder) as a single-step ONNX graph with explicit h/c state."""
    from kinova_bcil.fileio import ONNX, check_output
    from kinova_bcil.learning.export import export_onnx

    try:
        read = model / "best.pt" if model.is_dir() else model  # what load_checkpoint reads
        check_output(onnx_path, ONNX, "--onnx", [("the checkpoint it exports", read)], force)
        out = export_onnx(model, onnx_path)
    except BcilError as e:
        raise click.ClickException(str(e)) from None
    click.echo(f"wrote {out}")
