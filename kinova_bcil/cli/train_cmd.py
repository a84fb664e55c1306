"""`bcil train` (the training phase, Sec. III-B) and `bcil export` (the policy as ONNX). Thin: parse, call, print."""

from __future__ import annotations

from pathlib import Path

import click

from kinova_bcil.cli.common import SEED_MAX, ProgressBars, field_option
from kinova_bcil.config import DataConfig, ModelConfig, TrainConfig
from kinova_bcil.errors import BcilError


@click.command("train")
@click.argument("data", nargs=-1, required=True, type=click.Path(path_type=Path))
@click.option("--out", "out_arg", required=True, help="model folder to write")
@field_option("--epochs", model=TrainConfig, field="max_epochs", type=int)
@field_option("--batch-size", model=TrainConfig, field="batch_size", type=int)
@field_option("--window", model=DataConfig, field="window", type=int)
@field_option("--stride", model=DataConfig, field="stride", type=int)
@field_option("--stateful/--windows", model=DataConfig, field="stateful")
@field_option("--hidden", model=ModelConfig, field="hidden_size", type=int)
@field_option("--layers", model=ModelConfig, field="num_layers", type=int)
@field_option("--lr", model=TrainConfig, field="lr", type=float)
@field_option("--patience", model=TrainConfig, field="patience", type=int)
# one option for both seeds (the data's split, the trainer's init and batch order): their defaults are one, tested
@field_option("--seed", model=TrainConfig, field="seed", type=click.IntRange(0, SEED_MAX),
              help="seed of split, init and batch order (1)")
@field_option("--val-episodes", model=DataConfig, field="val_episodes", type=int)
@field_option("--val-fraction", model=DataConfig, field="val_fraction", type=float)
@field_option("--device", model=TrainConfig, field="device")
@field_option("--precision", model=TrainConfig, field="precision")
@field_option("--threads", model=TrainConfig, field="threads", type=click.IntRange(1, 256))
@field_option("--clip-grad", model=TrainConfig, field="clip_grad", type=float,
              help="clip the gradient's global norm to this (1); off when not given")
@field_option("--lr-schedule", model=TrainConfig, field="lr_schedule")
@field_option("--input-noise", model=TrainConfig, field="input_noise", type=float)
@field_option("--input-noise-scale", model=TrainConfig, field="input_noise_scale", type=(float, float, float),
              metavar="THETA DTHETA TAU")
@field_option("--snapshot", "snapshot_epochs", model=TrainConfig, field="snapshot_epochs", type=int, multiple=True,
              show_default=False, help="also keep this epoch's checkpoint as epoch_NNN.pt (repeatable)")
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
    threads: int | None,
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
                "threads": threads,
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
