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


_SDK_META = "kinova_sdk"


def _keep_sdk_option(ctx: click.Context, param: click.Parameter, value: Any) -> Any:
    ctx.meta.setdefault(_SDK_META, {})[param.name] = value
    return value


def _sdk_options(f: F) -> F:
    """--sdk-dir and --confirm-rs485, once per command, for the arms reached through Kinova's SDK. Kept in the
    context (not passed to the command), so commands need no new parameters; make_transport reads them."""
    if any(getattr(p, "name", "") == "sdk_dir" for p in getattr(f, "__click_params__", [])):
        return f
    f = click.option("--confirm-rs485", is_flag=True, expose_value=False, callback=_keep_sdk_option,
                     help="kinova-usb: confirm that activating RS-485 switches the arm's base off (joystick, API, "
                     "its protections) until the arm is power-cycled")(f)
    f = click.option("--sdk-dir", type=click.Path(file_okay=False), expose_value=False, callback=_keep_sdk_option,
                     help="kinova-usb / kinova-api: folder of Kinova's SDK libraries (default: $KINOVA_SDK_DIR, "
                     "then the loader path)")(f)
    return f


def transport_options(prefix: str = "", default_channel: str = "slave") -> Callable[[F], F]:
    """--interface/--channel/--bitrate/--fd (optionally prefixed, e.g. --master-interface), and once per command
    --sdk-dir/--confirm-rs485 for arms reached through Kinova's SDK."""
    p = f"{prefix}-" if prefix else ""
    k = f"{prefix}_" if prefix else ""

    def deco(f: F) -> F:
        f = _sdk_options(f)
        f = click.option(f"--{p}fd/--{p}no-fd", f"{k}fd", default=True, show_default=True,
                         help="CAN FD frames (off: classic CAN, messages split in two frames)")(f)
        f = click.option(f"--{p}bitrate", f"{k}bitrate", type=int, default=1_000_000, show_default=True,
                         help="nominal bitrate (bit/s)")(f)
        f = click.option(f"--{p}channel", f"{k}channel", default=default_channel, show_default=True,
                         help="interface channel (can0, PCAN_USBBUS1, the simulated arm's name, or a real Gen2's "
                         "serial for kinova-usb / kinova-api)")(f)
        f = click.option(f"--{p}interface", f"{k}interface", default="kinova-sim", show_default=True,
                         help="kinova-sim (simulator), kinova-usb (a Gen2's actuators over the SDK's RS-485, 4 ms), "
                         "kinova-api (a Gen2's base, velocity API, 10 ms), or a python-can interface")(f)
        return f

    return deco


def make_transport(interface: str, channel: str, bitrate: int, fd: bool) -> TransportConfig:
    """The transport of one arm; kinova-usb and kinova-api take --sdk-dir / --confirm-rs485 from the context."""
    if interface not in ("kinova-usb", "kinova-api"):
        return TransportConfig(interface=interface, channel=channel, bitrate=bitrate, fd=fd)
    ctx = click.get_current_context(silent=True)
    opts = ctx.meta.get(_SDK_META, {}) if ctx is not None else {}
    kw: dict[str, Any] = {"sdk_dir": opts["sdk_dir"]} if opts.get("sdk_dir") else {}
    if interface == "kinova-usb":
        kw["confirm_rs485"] = bool(opts.get("confirm_rs485"))
    # RS-485 carries 16-byte messages: one command per joint, never a 32-byte group frame
    return TransportConfig(interface=interface, channel=channel, bitrate=bitrate, fd=True, group_commands=False,
                           kwargs=kw)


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
