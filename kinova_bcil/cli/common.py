"""Shared pieces of the thin CLI: error handling, config loading from options, table printing."""

from __future__ import annotations

import contextlib
import dataclasses
import functools
import inspect
import math
import os
import sys
import warnings
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import Any, Literal, TypeVar, get_args, get_origin

import click
from pydantic import BaseModel

from kinova_bcil.cli.params import Interface
from kinova_bcil.config import (
    MOP_LENGTH_RANGE,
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
from kinova_bcil.drivers.sim.config import SimConfig
from kinova_bcil.errors import BcilError
from kinova_bcil.fileio import DISK_FULL_ERRNOS
from kinova_bcil.interrupt import Terminated, end_stragglers, signals_as_interrupts, stop_line
from kinova_bcil.runtime import rt
from kinova_bcil.runtime.loop import RunResult
from kinova_bcil.tasks.metrics import TrackingMonitor
from kinova_bcil.tasks.rig import REAL_ARM_DURATION
from kinova_bcil.tasks.session import ControlSetup, format_faults

F = TypeVar("F", bound=Callable[..., Any])


# commands that move arms (simulated or real): an interruption stops them, and the message says so
ARM_COMMANDS = frozenset({"identify", "teleop", "record", "play", "demo"})
DEBUG_ENV = "BCIL_DEBUG"


def debug_enabled(ctx: click.Context | None = None) -> bool:
    """--debug on the group, or BCIL_DEBUG set to anything but empty/0/false."""
    if ctx is not None and ctx.find_root().params.get("debug"):
        return True
    return os.environ.get(DEBUG_ENV, "").strip().lower() not in ("", "0", "false", "no")


def set_stage(ctx: click.Context, stage: str) -> None:
    """Name the stage a long command is in, for the one-line report of an unexpected error."""
    ctx.find_root().meta["bcil.stage"] = stage


def _hint(e: BaseException) -> str:
    """What to try for an unexpected exception, by its kind."""
    text = str(e).lower()
    if isinstance(e, MemoryError) or "out of memory" in text:
        return "lower --batch-size or the model size"
    if isinstance(e, OSError):
        return "check the path, its permissions and the free disk space"
    if "cuda" in text:
        return "try --device cpu"
    if "onednn" in text or "primitive" in text or "bfloat16" in text:
        return "try --precision float32"
    return "check the inputs"


def unexpected_error_line(e: BaseException, command: str | None, stage: str | None) -> str:
    """One line for an exception no layer turned into a BcilError: where, what, what to try, how to see more."""
    where = f"bcil {command or ''}".strip() + (f" ({stage})" if stage else "")
    first = (str(e).strip().splitlines() or [""])[0]
    if isinstance(e, OSError) and e.strerror:
        first = f"{e.filename + ': ' if e.filename else ''}{e.strerror}"
    what = f"{type(e).__name__}: {first}" if first else type(e).__name__
    return (f"{where}: unexpected {what}; {_hint(e)}; rerun with --debug (or {DEBUG_ENV}=1) for the traceback "
            "to report")


@contextlib.contextmanager
def cli_warnings(enabled: bool = True) -> Iterator[None]:
    """Python warnings raised while a command runs, in the CLI's voice: `warning: <message>` on stderr, once per
    distinct message, without the source path and line (they name the package's insides, not what the user gave).
    The warning filters stay as they are (-W, PYTHONWARNINGS); `enabled` False leaves Python's own display."""
    if not enabled:
        yield
        return
    seen: set[str] = set()

    def show(message: Warning | str, category: type[Warning], filename: str, lineno: int, file: Any = None,
             line: str | None = None) -> None:
        text = str(message).strip()
        if text not in seen:
            seen.add(text)
            click.echo(f"warning: {text}", err=True)

    with warnings.catch_warnings():  # restores showwarning on the way out, and forgets what was shown before
        warnings.showwarning = show
        yield


class BcilGroup(click.Group):
    """Turns every project error into one line and a non-zero exit, any other exception into one line naming the
    command and its stage (the traceback with --debug), Ctrl-C into exit code 130, SIGTERM and SIGHUP into the
    same stop as Ctrl-C, then one line and exit code 143 / 129 (128 + the signal's number), and warnings into
    `warning: ...` lines (cli_warnings; Python's own with --debug)."""

    def invoke(self, ctx: click.Context) -> Any:
        ctx.with_resource(cli_warnings(enabled=not debug_enabled(ctx)))  # until the command's context closes
        try:
            with signals_as_interrupts():  # for every command: each one's `finally`s run as for Ctrl-C
                return super().invoke(ctx)
        except BcilError as e:
            raise click.ClickException(str(e)) from None
        except Terminated as e:
            end_stragglers()
            click.echo(stop_line(e.signum, arms=ctx.invoked_subcommand in ARM_COMMANDS), err=True)
            sys.exit(128 + e.signum)
        except KeyboardInterrupt:
            stopped = ctx.invoked_subcommand in ARM_COMMANDS
            click.echo("interrupted: arms stopped" if stopped else "interrupted", err=True)
            sys.exit(130)
        except (click.exceptions.ClickException, click.exceptions.Exit, click.exceptions.Abort):
            raise
        except Exception as e:
            if debug_enabled(ctx):
                raise
            if isinstance(e, OSError) and e.errno in DISK_FULL_ERRNOS:  # no layer caught it: still not "unexpected"
                where = f"{e.filename}: " if e.filename else ""
                raise click.ClickException(f"bcil {ctx.invoked_subcommand}: {where}{os.strerror(e.errno)}: free "
                                           "some space, or write to another disk") from None
            stage = ctx.meta.get("bcil.stage")
            raise click.ClickException(unexpected_error_line(e, ctx.invoked_subcommand, stage)) from None


class ProgressBars:
    """Progress bars with an ETA (tqdm) on stderr when it is a terminal; otherwise plain lines only.

    `tick(what, done, total)` drives one bar per kind (epochs, batches, episodes, runs): a bar opens at its first
    tick, closes when done reaches total, and reopens when a new round starts. `line` prints above the bars.
    """

    def __init__(self, enabled: bool | None = None, file: Any = None) -> None:
        self.file = file if file is not None else sys.stderr
        self.enabled = bool(getattr(self.file, "isatty", lambda: False)()) if enabled is None else enabled
        self.bars: dict[str, Any] = {}

    def line(self, text: str) -> None:
        if self.enabled:
            from tqdm import tqdm

            tqdm.write(text, file=self.file)
        else:
            click.echo(text, file=self.file)

    def tick(self, what: str, done: int, total: int) -> None:
        if not self.enabled or total <= 0:
            return
        from tqdm import tqdm

        bar = self.bars.get(what)
        if bar is None or bar.total != total or done < bar.n:
            if bar is not None:
                bar.close()
            bar = self.bars[what] = tqdm(total=total, initial=done, desc=what, file=self.file, leave=False,
                                         position=len(self.bars), dynamic_ncols=True)
        bar.update(done - bar.n)
        if done >= total:
            bar.close()
            del self.bars[what]

    def close(self) -> None:
        for bar in self.bars.values():
            bar.close()
        self.bars.clear()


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
        f = field_option(f"--{p}fd/--{p}no-fd", f"{k}fd", model=TransportConfig, field="fd",
                         help="CAN FD frames (off: classic CAN, messages split in two frames)")(f)
        f = field_option(f"--{p}bitrate", f"{k}bitrate", model=TransportConfig, field="bitrate",
                         type=click.IntRange(1, 10_000_000))(f)
        f = click.option(f"--{p}channel", f"{k}channel", default=default_channel, show_default=True,
                         help="interface channel (can0, PCAN_USBBUS1, the simulated arm's name, or a real Gen2's "
                         "serial for kinova-usb / kinova-api)")(f)
        f = field_option(f"--{p}interface", f"{k}interface", model=TransportConfig, field="interface",
                         type=Interface(),
                         help="kinova-sim (simulator), kinova-usb (a Gen2's actuators over the SDK's RS-485, 4 ms), "
                         "kinova-api (a Gen2's base, velocity API, 10 ms), or a python-can interface")(f)
        return f

    return deco


LONGEST_RUN = 3600.0  # s: the longest teleop, record or play run one command takes
SHORTEST_RUN = 0.01  # s: ten 1 ms cycles; below it a run (an episode) would hold no sample


class FieldOption(click.Option):
    """An option field_option made: it keeps the config field its default is, and how the command's value (click's
    conversion of the text) becomes the field's, so a test can check every such default against its field."""

    def __init__(self, *param_decls: Any, source: tuple[Any, str], to_field: Callable[[Any], Any] | None = None,
                 **attrs: Any) -> None:
        super().__init__(*param_decls, **attrs)
        self.source = source
        self.to_field: Callable[[Any], Any] = to_field if to_field is not None else (lambda v: v)


def field_default(model: Any, field: str) -> tuple[Any, str | None, Any]:
    """The default, description and annotation of `model`'s `field`: a pydantic model's, a dataclass's, or a
    function's keyword parameter (where the value goes when no config holds it)."""
    if isinstance(model, type) and issubclass(model, BaseModel):
        info = model.model_fields[field]
        return info.get_default(call_default_factory=True), info.description, info.annotation
    if dataclasses.is_dataclass(model):
        f = next(f for f in dataclasses.fields(model) if f.name == field)
        default = f.default_factory() if f.default is dataclasses.MISSING else f.default  # type: ignore[operator]
        return default, None, f.type
    p = inspect.signature(model).parameters[field]
    return p.default, None, p.annotation


def field_option(*param_decls: str, model: Any, field: str, as_text: Callable[[Any], str] | None = None,
                 to_field: Callable[[Any], Any] | None = None, **attrs: Any) -> Callable[[F], F]:
    """A click option mirroring `model`'s `field` (a pydantic model, a dataclass or a function's parameter): the
    field's default (shown in --help) and, unless `help` is given, its description, so a command and the config it
    fills cannot drift apart. A Literal field is a click.Choice.

    :param as_text: for an option the command parses itself (e.g. "LO:HI"): the field's default as that text
    :param to_field: the option's value (after click's conversion) as the field's, when they differ in kind
    :param attrs: click.option's other arguments (type, metavar, multiple, ...); `default` is refused: it is the
        field's
    """
    if "default" in attrs:
        raise TypeError(f"field_option {param_decls}: the default is {model.__qualname__}.{field}'s, give none")
    default, description, annotation = field_default(model, field)
    attrs["default"] = as_text(default) if as_text is not None else default
    attrs.setdefault("help", description)
    attrs.setdefault("show_default", attrs["default"] is not None)
    if "type" not in attrs and get_origin(annotation) is Literal:
        attrs["type"] = click.Choice([str(a) for a in get_args(annotation)])
    return click.option(*param_decls, cls=FieldOption, source=(model, field), to_field=to_field, **attrs)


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


def stop_arms_on_signals(f: F) -> F:
    """For commands that move an arm, also when run outside the group: SIGTERM and SIGHUP end the run as Ctrl-C
    does (arms stopped, files closed), then one line and exit code 128 + the signal's number."""

    @functools.wraps(f)
    def wrapper(*a: Any, **kw: Any) -> Any:
        try:
            with signals_as_interrupts():
                return f(*a, **kw)
        except Terminated as e:
            end_stragglers()
            click.echo(stop_line(e.signum, arms=True), err=True)
            sys.exit(128 + e.signum)

    return wrapper  # type: ignore[return-value]


def config_file_options(f: F) -> F:
    """--gains, --calibration, --loop, --arm: the YAML files of a run's ControlSetup (setup_from reads them)."""
    for opt in reversed([
        click.option("--gains", "gains_file", type=click.Path(dir_okay=False), help="gains YAML (default: Table II)"),
        click.option("--calibration", "calibration_file", type=click.Path(dir_okay=False),
                     help="calibration YAML (default: Table I)"),
        click.option("--loop", "loop_file", type=click.Path(dir_okay=False), help="loop timing YAML"),
        click.option("--arm", "arm_file", type=click.Path(dir_okay=False), help="arm limits YAML"),
    ]):
        f = opt(f)
    return f


SEED_MAX = 2**32 - 1  # every seed (numpy's legacy one too) is a uint32; the recording stores it as int64


def seed_option(help: str, model: Any, field: str = "seed") -> Callable[[F], F]:
    """--seed, range-checked before anything moves: a seed HDF5 cannot store would fail only at the episode's
    write, after the arms ran. Its default is that of the config field (`model`'s `field`) it fills."""
    return field_option("--seed", model=model, field=field, type=click.IntRange(0, SEED_MAX),
                        help=f"{help} (0 to {SEED_MAX})")


task_option = click.option("--task", "task_file", type=click.Path(dir_okay=False), default=None,
                           help="task spec YAML: the pass mark runs are judged by (default: data/task_mopping.yaml)")
mop_length_option = field_option("--mop-length", model=SimConfig, field="mop_length", type=float,
                                 help="simulated mop length, grasp point to pad (m)")
_RT_META = "bcil.rt"


def _keep_rt_option(ctx: click.Context, param: click.Parameter, value: Any) -> Any:
    if param.name == "cpu" and value is not None:
        try:
            rt.check_cpu(value)
        except rt.RealtimeError as e:
            raise click.BadParameter(str(e).split(": ", 1)[1], param_hint="--cpu") from None
    ctx.meta.setdefault(_RT_META, {})[param.name] = value
    return value


_REALTIME_HELP = "pace to the wall clock, or step the simulator as fast as possible"


def realtime_options(default: bool = False, help: str = _REALTIME_HELP) -> Callable[[F], F]:
    """--realtime/--lockstep, and the control thread's real-time settings with --realtime (runtime/rt.py):
    --rt-priority, --cpu, --require-rt, kept in the context and applied by every Runner of the command."""

    def deco(f: F) -> F:
        @functools.wraps(f)
        def wrapper(*a: Any, **kw: Any) -> Any:
            o = click.get_current_context().meta.get(_RT_META, {})
            settings = rt.RtSettings.full(o.get("rt_priority", rt.DEFAULT_PRIORITY), o.get("cpu"),
                                          bool(o.get("require_rt")))
            if kw.get("realtime"):
                try:
                    rt.preflight(settings)  # --require-rt refuses before any arm is connected
                except rt.RealtimeError as e:
                    raise click.ClickException(str(e)) from None
            with rt.using(settings):
                return f(*a, **kw)

        g: Any = wrapper
        g = click.option("--require-rt", is_flag=True, expose_value=False, callback=_keep_rt_option,
                         help="with --realtime: refuse to run when SCHED_FIFO or memory locking is refused "
                         "(default: one line, then the run at normal priority)")(g)
        g = click.option("--cpu", type=click.IntRange(0), default=None, expose_value=False, callback=_keep_rt_option,
                         help="with --realtime: pin the control thread to this core")(g)
        g = field_option("--rt-priority", model=rt.RtSettings.full, field="priority",
                         type=click.IntRange(0, rt.MAX_PRIORITY), expose_value=False, callback=_keep_rt_option,
                         help="with --realtime: SCHED_FIFO priority of the control thread alone (0: normal "
                         "scheduling); memory is locked and the GC kept out of the loop either way")(g)
        g = click.option("--realtime/--lockstep", default=default, show_default=True, help=help)(g)
        return g

    return deco


realtime_option = realtime_options()


def common_run_options(f: F) -> F:
    """--mop-length, --duration, --realtime, the config files and --quiet: the options of teleop."""
    f = click.option("--quiet", is_flag=True, help="no live status line")(f)
    f = config_file_options(f)
    f = realtime_option(f)
    f = click.option("--duration", type=float, default=None,
                     help=f"run length (s); default: the operator's script, on real arms {REAL_ARM_DURATION:g} s")(f)
    return mop_length_option(f)


def setup_from(gains_file: str | None, calibration_file: str | None, loop_file: str | None,
               arm_file: str | None) -> ControlSetup:
    """The ControlSetup of the config-file options; each file missing takes its default (the paper's tables)."""
    return ControlSetup(load_gains(gains_file), load_calibration(calibration_file), load_loop(loop_file),
                        load_arm(arm_file))


def is_sim(*interfaces: str) -> bool:
    """True when every interface is the simulator's (then the mopping world is built for the run)."""
    return all(i == "kinova-sim" for i in interfaces)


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


OutputPaths = Sequence[tuple[str, str | os.PathLike[str] | None]]


def config_inputs(gains_file: str | None, calibration_file: str | None, loop_file: str | None,
                  arm_file: str | None) -> list[tuple[str, str | None]]:
    """The config files of config_file_options as inputs for fileio.check_output: no output may be written there."""
    return [("the --gains file", gains_file), ("the --calibration file", calibration_file),
            ("the --loop file", loop_file), ("the --arm file", arm_file)]


def check_viz_outputs(video: Path | None, view_save: Path | None, inputs: OutputPaths,
                      others: OutputPaths = ()) -> None:
    """--video and --view-save checked as every output is (fileio.check_output), before the run: neither one of
    its `inputs`, nor a file of another kind (no --force: a run's side files never replace one), nor one of its
    `others` outputs ((option, path) pairs)."""
    from kinova_bcil.fileio import GIF, MP4, RRD, check_output, check_outputs_differ

    check_outputs_differ([*others, ("--video", video), ("--view-save", view_save)])
    if video is not None and video.suffix.lower() in (".mp4", ".gif"):  # another suffix: video.check_target says
        check_output(video, GIF if video.suffix.lower() == ".gif" else MP4, "--video", inputs)
    if view_save is not None:
        check_output(view_save, RRD, "--view-save", inputs)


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


def print_summary(result: RunResult, monitor: TrackingMonitor | None = None) -> None:
    """The run's outcome, cycle timing and fault counters (and, with a monitor, the tracking table) on stdout."""
    s = result.stats
    click.echo(f"run {'completed' if result.completed else 'ended'}: {result.reason}; "
               f"{result.cycles} cycles, {result.missed} missed replies ridden through")
    keys = ["work_median_us", "work_p99_us", "work_max_us", "period_error_median_us", "period_error_p99_us",
            "period_error_max_us", "overruns", "overruns_per_min", "wall_s", "realtime_factor"]
    click.echo(table(["cycle statistic", "value"], [[k, float(s.get(k, float("nan")))] for k in keys]))
    click.echo(format_faults(result.faults))
    if result.realtime:
        click.echo(result.realtime)
    if monitor is not None and monitor.n:
        e, f = monitor.rms_error(), monitor.rms_force_sum()
        click.echo(table(["joint", "rms theta_m-theta_s rad", "max |err| rad", "rms tau_m+tau_s Nm"],
                         [[j, float(e[j]), float(monitor.err_max[j]), float(f[j])] for j in range(6)]))
        click.echo(f"pad on the desk {100 * monitor.contact / monitor.n:.1f}% of the run")
