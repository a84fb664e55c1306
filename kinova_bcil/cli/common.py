"""Shared pieces of the thin CLI: error handling, config loading from options, table printing."""

from __future__ import annotations

import functools
import math
import sys
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any, TypeVar

import click

from kinova_bcil.config import (
    ArmConfig,
    CalibrationConfig,
    GainsConfig,
    LoopConfig,
    TransportConfig,
    default_arm,
    default_loop,
    load_yaml,
    paper_calibration,
    paper_gains,
)
from kinova_bcil.errors import BcilError

F = TypeVar("F", bound=Callable[..., Any])


class BcilGroup(click.Group):
    """Turns every project error into one line and a non-zero exit, and Ctrl-C into exit code 130."""

    def invoke(self, ctx: click.Context) -> Any:
        try:
            return super().invoke(ctx)
        except BcilError as e:
            raise click.ClickException(str(e)) from None
        except KeyboardInterrupt:
            click.echo("interrupted: arms stopped", err=True)
            sys.exit(130)


def transport_options(prefix: str = "", default_channel: str = "slave") -> Callable[[F], F]:
    """--interface/--channel/--bitrate/--fd (optionally prefixed, e.g. --master-interface)."""
    p = f"{prefix}-" if prefix else ""
    k = f"{prefix}_" if prefix else ""

    def deco(f: F) -> F:
        f = click.option(f"--{p}fd/--{p}no-fd", f"{k}fd", default=True, show_default=True,
                         help="CAN FD frames (off: classic CAN, messages split in two frames)")(f)
        f = click.option(f"--{p}bitrate", f"{k}bitrate", type=int, default=1_000_000, show_default=True,
                         help="nominal bitrate (bit/s)")(f)
        f = click.option(f"--{p}channel", f"{k}channel", default=default_channel, show_default=True,
                         help="interface channel (can0, PCAN_USBBUS1, or the simulated arm's name)")(f)
        f = click.option(f"--{p}interface", f"{k}interface", default="kinova-sim", show_default=True,
                         help="python-can interface (socketcan, pcan, kvaser, slcan, virtual, kinova-sim)")(f)
        return f

    return deco


def make_transport(interface: str, channel: str, bitrate: int, fd: bool) -> TransportConfig:
    return TransportConfig(interface=interface, channel=channel, bitrate=bitrate, fd=fd)


def load_or_default(path: str | Path | None, model: type[Any], default: Callable[[], Any]) -> Any:
    return load_yaml(path, model) if path else default()


def load_arm(path: str | None) -> ArmConfig:
    return load_or_default(path, ArmConfig, default_arm)


def load_gains(path: str | None) -> GainsConfig:
    return load_or_default(path, GainsConfig, paper_gains)


def load_calibration(path: str | None) -> CalibrationConfig:
    return load_or_default(path, CalibrationConfig, paper_calibration)


def load_loop(path: str | None) -> LoopConfig:
    return load_or_default(path, LoopConfig, default_loop)


def table(headers: Sequence[str], rows: Sequence[Sequence[Any]]) -> str:
    def fmt(v: Any) -> str:
        if isinstance(v, float):
            return "nan" if math.isnan(v) else f"{v:.4g}"
        return str(v)

    cells = [[fmt(v) for v in r] for r in rows]
    widths = [max(len(h), *(len(r[i]) for r in cells)) if cells else len(h) for i, h in enumerate(headers)]
    line = "  ".join(h.rjust(w) for h, w in zip(headers, widths, strict=True))
    out = [line, "-" * len(line)]
    out += ["  ".join(c.rjust(w) for c, w in zip(r, widths, strict=True)) for r in cells]
    return "\n".join(out)


def bcil_errors(f: F) -> F:
    """For commands run outside the group (tests calling a command object directly)."""

    @functools.wraps(f)
    def wrapper(*a: Any, **kw: Any) -> Any:
        try:
            return f(*a, **kw)
        except BcilError as e:
            raise click.ClickException(str(e)) from None

    return wrapper  # type: ignore[return-value]


def viz_options(f: F) -> F:
    """--video FILE, --view, --view-save FILE: a video and a live view of a run (play, record, teleop)."""
    f = click.option("--view-save", "view_save", type=click.Path(dir_okay=False, path_type=Path),
                     help="save the live view's stream to this .rrd file (open it later with `rerun FILE.rrd`)")(f)
    f = click.option("--view", is_flag=True,
                     help="stream both arms' joints, torques, pad force and poses to a rerun viewer (extra 'view')")(f)
    f = click.option("--video", type=click.Path(dir_okay=False, path_type=Path),
                     help="simulator, lock-step: render the slave, mop and desk to this .mp4 (extra 'video') "
                     "or .gif at 30 fps")(f)
    return f


def live_view(view: bool, view_save: Path | None, period: float) -> Any:
    """The LiveView listener the options ask for, or None."""
    if not view and view_save is None:
        return None
    from kinova_bcil.tasks.liveview import LiveView

    return LiveView(period, spawn=view, save=view_save)


def close_view(lv: Any, saved: Path | None) -> None:
    """Finish a live view (None: nothing to do) and say what it sent."""
    if lv is None:
        return
    from kinova_bcil.tasks.liveview import ViewError

    try:
        c = lv.close()
    except ViewError as e:  # the run itself is done and recorded: the view's loss is reported, not fatal
        click.echo(f"live view: {e}", err=True)
        return
    where = f" to {saved}" if saved else ""
    dropped = f", {c['dropped']} dropped" if c["dropped"] else ""
    click.echo(f"live view: {c['sent']} snapshots sent{where}{dropped}", err=True)
