"""`bcil export-dataset DEMOS.h5... --format lerobot --out DIR`: demonstrations in the field's formats."""

from __future__ import annotations

from pathlib import Path

import click

from kinova_bcil.cli.common import bcil_errors, field_option
from kinova_bcil.export.lerobot import export_lerobot


@click.command("export-dataset")
@click.argument("demos", nargs=-1, required=True, type=click.Path(dir_okay=False, path_type=Path))
@click.option("--format", "fmt", type=click.Choice(["lerobot", "robomimic"]), default="lerobot", show_default=True,
              help="lerobot: a LeRobotDataset v3.0 folder (needs pyarrow); robomimic: one HDF5 file")
@click.option("--out", required=True, type=click.Path(path_type=Path),
              help="the dataset folder (lerobot) or file (robomimic) to create; never replaced")
@field_option("--fps", model=export_lerobot, field="fps", type=click.IntRange(1, 100_000),
              help="frames per second; must divide the episodes' rate (1000 keeps every 1 ms sample, 50 is the "
              "network's 20 ms step)")
@bcil_errors
def export_dataset(demos: tuple[Path, ...], fmt: str, out: Path, fps: int) -> None:
    """Export the completed episodes of the HDF5 files DEMOS: observation.state is the slave's (theta, dtheta,
    tau), action the master's, with both arms' commands, torque references and task signals beside them."""
    from kinova_bcil.fileio import HDF5, check_output, check_output_folder

    if fmt == "lerobot":
        check_output_folder(out, "--out")  # an existing folder must be empty (export_lerobot): no input is in it
        s = export_lerobot(list(demos), out, fps)
    else:
        from kinova_bcil.export.robomimic import export_robomimic

        check_output(out, HDF5, "--out", [("one of the demonstration files it exports", d) for d in demos])
        s = export_robomimic(list(demos), out, fps)
    skipped = f"; {s.skipped} incomplete episode(s) left out" if s.skipped else ""
    click.echo(f"wrote {s.episodes} episode(s), {s.frames} frames at {s.fps} fps, {len(s.tasks)} task(s) "
               f"as {fmt} to {s.out}{skipped}")
