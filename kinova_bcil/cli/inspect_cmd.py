"""`bcil inspect FILE` (a table of the episodes) and `bcil plot FILE --episode K --out fig.png`.

Both commands are exported as click objects (`inspect_command`, `plot_command`) for the main group to register.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import click
import numpy as np

from kinova_bcil.errors import BcilError
from kinova_bcil.recording import schema
from kinova_bcil.recording.reader import EpisodeData, file_attrs, read_episode, read_episodes


def _summary(value: Any, width: int = 70) -> str:
    text = value if isinstance(value, str) else json.dumps(value, sort_keys=True)
    return text if len(text) <= width else text[: width - 3] + "..."


def _gravity_source(calibration: Any) -> str:
    """Which gravity model the host removed from the torques: the calibration's identified one, or the nominal."""
    try:
        cal = json.loads(calibration) if isinstance(calibration, str) else calibration
    except ValueError:
        return "unknown (the calibration attribute is not JSON)"
    g = cal.get("gravity") if isinstance(cal, dict) else None
    return f"identified ({g.get('method', '?')})" if g else "nominal model (the calibration has no identified gravity)"


def episode_metrics(ep: EpisodeData) -> tuple[float, float]:
    """(mean |tau_m + tau_s| over joints and time, Nm; RMS of theta_m - theta_s over joints and time, rad).

    The force sum is the bilateral law's force-channel error (zero when action and reaction balance); the position
    error is its position channel. NaN for an empty episode.
    """
    if ep.n_samples == 0:
        return math.nan, math.nan
    force = float(np.mean(np.abs(ep.master.tau + ep.slave.tau)))
    pos = float(np.sqrt(np.mean((ep.master.theta - ep.slave.theta) ** 2)))
    return force, pos


@click.command("inspect")
@click.argument("file", type=click.Path(dir_okay=False, path_type=Path))
def inspect_command(file: Path) -> None:
    """Show the episodes of an HDF5 episode FILE: length, duration, mop length, completion, tracking errors."""
    try:
        fattrs = file_attrs(file)
        episodes = read_episodes(file, include_incomplete=True)
    except BcilError as exc:
        raise click.ClickException(str(exc)) from None
    click.echo(
        f"{file}: format {fattrs.get('format')} v{fattrs.get('format_version')}, "
        f"created {fattrs.get('created', '?')}, software {fattrs.get('software_version', '?')}"
    )
    if fattrs.get("notes"):
        click.echo(f"notes: {fattrs['notes']}")
    if not episodes:
        click.echo("no episodes")
        return
    first = episodes[0].attrs
    click.echo(f"control period: {first.get('control_period', math.nan) * 1000:g} ms")
    for key in ("gains", "calibration", "loop"):
        if first.get(key):
            click.echo(f"{key}: {_summary(first[key])}")
    if first.get("calibration"):
        click.echo(f"gravity: {_gravity_source(first['calibration'])}")
    header = (
        f"{'episode':<9} {'samples':>8} {'duration s':>10} {'mop mm':>7} {'complete':>8} "
        f"{'|tau_m+tau_s| Nm':>16} {'rms dtheta rad':>14}  operator"
    )
    click.echo(header)
    click.echo("-" * len(header))
    n_complete = 0
    for ep in episodes:
        force, pos = episode_metrics(ep)
        mop = f"{ep.mop_length * 1000:.0f}" if not math.isnan(ep.mop_length) else "-"
        n_complete += ep.completed
        dropped = int(ep.attrs.get("dropped_samples", 0))
        done = "yes" if ep.completed else ("dropped" if dropped else "no")
        click.echo(
            f"{ep.name:<9} {ep.n_samples:>8d} {float(ep.attrs.get('duration', 0.0)):>10.3f} {mop:>7} {done:>8} "
            f"{force:>16.4f} {pos:>14.5f}  {_summary(ep.attrs.get('operator', ''), 30)}"
        )
    click.echo(f"{len(episodes)} episodes, {n_complete} completed")


@click.command("plot")
@click.argument("file", type=click.Path(dir_okay=False, path_type=Path))
@click.option("--episode", "-e", "episode", type=int, default=0, show_default=True, help="episode number K (ep_K)")
@click.option("--out", "-o", "out", type=click.Path(dir_okay=False, path_type=Path), required=True, help="PNG")
@click.option(
    "--what",
    default="theta,tau",
    show_default=True,
    help=f"comma-separated quantities, from {','.join(schema.ARM_FIELDS)}",
)
@click.option("--force", is_flag=True, help="replace an existing file at --out that is not a PNG image")
def plot_command(file: Path, episode: int, out: Path, what: str, force: bool) -> None:
    """Plot one episode of FILE: one subplot per joint, master and slave overlaid (the paper's Figs. 5-8)."""
    from kinova_bcil.fileio import PNG, check_output
    from kinova_bcil.recording.plot import plot_episode  # matplotlib only when plotting

    fields = tuple(w.strip() for w in what.split(",") if w.strip())
    try:
        check_output(out, PNG, "--out", [("the recording it plots", file)], force)
        ep = read_episode(file, episode)
        plot_episode(ep, out, what=fields)
    except BcilError as exc:
        raise click.ClickException(str(exc)) from None
    click.echo(f"{out}: {ep.name}, {ep.n_samples} samples, {', '.join(fields)}")


# The names the brief asks for; the main group registers these objects.
inspect = inspect_command
plot = plot_command
