"""Shared pieces of the thin CLI: error handling, config loading from options, table printing."""

from __future__ import annotations

import functools
import math
import signal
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
        f = click.option(f"--{p}bitrate", f"{k}bitrate", type=click.IntRange(1, 10_000_000), default=1_000_000,
                         show_default=True, help="nominal bitrate (bit/s)")(f)
        f = click.option(f"--{p}channel", f"{k}channel", default=default_channel, show_default=True,
                         help="interface channel (can0, PCAN_USBBUS1, the simulated arm's name, or a real Gen2's "
                         "serial for kinova-usb / kinova-api)")(f)
        f = click.option(f"--{p}interface", f"{k}interface", default="kinova-sim", show_default=True,
                         help="kinova-sim (simulator), kinova-usb (a Gen2's actuators over the SDK's RS-485, 4 ms), "
                         "kinova-api (a Gen2's base, velocity API, 10 ms), or a python-can interface")(f)
        return f

    return deco


# The simulated mop's handle range (m), drivers.sim.config.SimConfig.mop_length; a real mop is recorded the same way.
MOP_LENGTH_RANGE = (0.3, 0.7)
LONGEST_RUN = 3600.0  # s: the longest teleop, record or play run one command takes
SHORTEST_RUN = 0.01  # s: ten 1 ms cycles; below it a run (an episode) would hold no sample


def check_number(value: float, option: str, lo: float, hi: float, unit: str, lo_open: bool = False) -> float:
    """`value` if finite and within [lo, hi] ((lo, hi] with lo_open), else click.BadParameter naming the option."""
    ok = math.isfinite(value) and (lo < value if lo_open else lo <= value) and value <= hi
    if not ok:
        lo_text = f"above {lo:g}" if lo_open else f"at least {lo:g}"
        raise click.BadParameter(f"{value!r} {unit}: give a number {lo_text} and at most {hi:g} {unit}",
                                 param_hint=option)
    return value


def check_mop_length(value: float, option: str = "--mop-length") -> float:
    return check_number(value, option, *MOP_LENGTH_RANGE, "m")


def check_duration(value: float | None, option: str = "--duration") -> float | None:
    """A run length (s): finite, SHORTEST_RUN to LONGEST_RUN; None (the default script) passes."""
    return None if value is None else check_number(value, option, SHORTEST_RUN, LONGEST_RUN, "s")


def check_two_arms(master: TransportConfig, slave: TransportConfig) -> None:
    """Refuse one arm (interface and channel) given for both roles: the master would be its own slave."""
    if master.interface == slave.interface and master.channel == slave.channel:
        raise click.UsageError(
            f"--master-channel and --slave-channel both name {master.interface}/{master.channel}: "
            "one arm cannot be master and slave; give each role its own arm"
        )


class Terminated(KeyboardInterrupt):
    """SIGTERM or SIGHUP, raised in the main thread so that every `finally` that stops an arm runs, as for Ctrl-C."""

    def __init__(self, signum: int) -> None:
        super().__init__(signum)
        self.signum = signum


def stop_arms_on_signals(f: F) -> F:
    """For commands that move an arm: SIGTERM and SIGHUP end the run as Ctrl-C does (arms stopped, files closed),
    then one line and exit code 128 + the signal's number."""

    @functools.wraps(f)
    def wrapper(*a: Any, **kw: Any) -> Any:
        def handler(signum: int, frame: Any) -> None:
            for s in wanted:  # a second signal must not cut short the stop this one starts
                signal.signal(s, signal.SIG_IGN)
            raise Terminated(signum)

        wanted = [s for s in (getattr(signal, "SIGTERM", None), getattr(signal, "SIGHUP", None)) if s is not None]
        try:
            old = {s: signal.signal(s, handler) for s in wanted}
        except ValueError:  # not the main thread (a test runner's worker): keep the default handlers
            old = {}
        try:
            return f(*a, **kw)
        except Terminated as e:
            name = signal.Signals(e.signum).name
            click.echo(f"{name}: arms stopped, files closed", err=True)
            sys.exit(128 + e.signum)
        finally:
            for s, h in old.items():
                signal.signal(s, h)

    return wrapper  # type: ignore[return-value]


def make_transport(interface: str, channel: str, bitrate: int, fd: bool) -> TransportConfig:
    """The transport of one arm; kinova-usb and kinova-api take --sdk-dir / --confirm-rs485 from the context."""
    if interface not in ("kinova-usb", "kinova-api"):
        return TransportConfig(interface=interface, channel=channel, bitrate=bitrate, fd=fd)
    ctx = click.get_current_context(silent=True)
    opts = ctx.meta.get(_SDK_META, {}) if ctx is not None else {}
    kw: dict[str, Any] = {"sdk_dir": opts["sdk_dir"]} if opts.get("sdk_dir") else {}
    if interface == "kinova-usb":
        kw["confirm_rs485"] = bool(opts.get("confirm_rs485"))
    # an RS485_Message is one whole 16-byte message: the CAN FD framing, never the classic split in two halves
    return TransportConfig(interface=interface, channel=channel, bitrate=bitrate, fd=True, kwargs=kw)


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
