"""`bcil record`: demonstrations by bilateral teleoperation, saved as HDF5 episodes."""

from __future__ import annotations

import contextlib
import math
from pathlib import Path
from typing import Any

import click

from kinova_bcil.cli.common import (
    ProgressBars,
    bcil_errors,
    check_duration,
    check_two_arms,
    check_viz_outputs,
    close_view,
    config_file_options,
    config_inputs,
    field_option,
    is_sim,
    live_view,
    make_transport,
    realtime_option,
    seed_option,
    setup_from,
    stop_arms_on_signals,
    table,
    transport_options,
    viz_options,
)
from kinova_bcil.cli.params import Span
from kinova_bcil.config import MOP_LENGTH_RANGE
from kinova_bcil.drivers.sim.config import SimConfig
from kinova_bcil.errors import RecordingError
from kinova_bcil.fileio import HDF5, check_output
from kinova_bcil.tasks.demo.config import DemoConfig
from kinova_bcil.tasks.record import RecordPlan
from kinova_bcil.tasks.rig import REAL_ARM_DURATION

lo_, hi_ = MOP_LENGTH_RANGE
MOP_LENGTHS = Span(f"a length in metres ({lo_:g}-{hi_:g}), or LO:HI with LO <= HI", [MOP_LENGTH_RANGE])
REACH_GAP = Span("a gap in metres (0-0.1), or LO:HI with LO <= HI", [(0.0, 0.1)])
# the correlation time above 0 (the smallest positive float): a push that never decorrelates is no random push
SLAVE_PUSH = Span("STD:TIME, a force 0-50 N and a correlation time 0-60 s, or 0",
                  [(0.0, 50.0), (math.nextafter(0.0, 1.0), 60.0)], ordered=False, single=False, off=True,
                  metavar="STD:TIME")


def _range_text(r: tuple[float, float] | None) -> str:
    """A (LO, HI) pair as --reach-gap / --slave-push take it; None (none at all) as 0."""
    return "0" if r is None else f"{r[0]:g}:{r[1]:g}"


@click.command("record")
@transport_options("master", default_channel="master")
@transport_options("slave", default_channel="slave")
@click.option("--out", "out", required=True, type=click.Path(dir_okay=False), help="HDF5 episode file to write")
@click.option("--episodes", type=click.IntRange(1, 10000), default=1, show_default=True, help="number of episodes")
@field_option("--mop-length", model=SimConfig, field="mop_length", as_text=lambda v: f"{v:g}", type=MOP_LENGTHS,
              to_field=lambda r: r[0] if r[0] == r[1] else r,
              help="mop length (m): one value, or LO:HI spread over the episodes")
@click.option("--duration", type=float, default=None,
              help=f"episode length (s); default: the operator's script, on real arms {REAL_ARM_DURATION:g} s")
@click.option("--resume", is_flag=True, help="append to an existing file instead of refusing it")
@realtime_option
@seed_option("seed of the simulated operators", RecordPlan)
@field_option("--reach-gap", model=DemoConfig, field="posture_clearance", as_text=_range_text, type=REACH_GAP,
              help="simulator: where each operator ends its reach, the pad this far above the desk (m): one value, "
              "or LO:HI drawn per episode; it then presses down until it feels the desk, as the policy must")
@field_option("--slave-push", model=DemoConfig, field="slave_push", as_text=_range_text, type=SLAVE_PUSH,
              help="simulator: a random push on the slave's grasp point during each episode, STD:TIME (N per axis, "
              "correlation time s), or 0 for none. The operator then pulls a slave pushed off its path back, "
              "which the demonstrations must show for a policy to recover in play")
@config_file_options
@click.option("--quiet", is_flag=True, help="no per-episode lines")
@viz_options
@bcil_errors
@stop_arms_on_signals
def record(master_interface: str, master_channel: str, master_bitrate: int, master_fd: bool,
           slave_interface: str, slave_channel: str, slave_bitrate: int, slave_fd: bool, out: str, episodes: int,
           mop_length: tuple[float, float], duration: float | None, resume: bool, realtime: bool, seed: int,
           reach_gap: tuple[float, float], slave_push: tuple[float, float] | None, gains_file: str | None,
           calibration_file: str | None, loop_file: str | None,
           arm_file: str | None, quiet: bool, video: Path | None = None, view: bool = False,
           view_save: Path | None = None) -> None:
    """Record demonstrations: each episode is a teleoperation run saved in the HDF5 file OUT.

    On the simulator a simulated operator demonstrates the mopping strokes, varying stroke length, period and
    pressing force by seed. With real arms the command prompts between episodes.
    """
    from kinova_bcil.recording.reader import verify_file
    from kinova_bcil.tasks.record import record_simulated, spread_lengths

    path = Path(out)
    lengths = spread_lengths(*mop_length, episodes)
    check_duration(duration)
    setup = setup_from(gains_file, calibration_file, loop_file, arm_file)
    from kinova_bcil.tasks.video import VideoRecorder, checked_spec, phase_text, recording_video

    # every check that can fail happens before an arm moves
    inputs = config_inputs(gains_file, calibration_file, loop_file, arm_file)
    check_output(path, HDF5, "--out", inputs)
    check_viz_outputs(video, view_save, inputs, [("--out", path)])
    spec = checked_spec(video, realtime, is_sim(master_interface, slave_interface))
    if path.exists():
        if not resume:
            raise RecordingError(f"{path}: file exists; pass --resume to append episodes, or choose another --out")
        verify_file(path)  # refuses a file of another format, an unknown version, links into other files
    master = make_transport(master_interface, master_channel, master_bitrate, master_fd)
    slave = make_transport(slave_interface, slave_channel, slave_bitrate, slave_fd)
    check_two_arms(master, slave)
    if not is_sim(master_interface, slave_interface):
        _record_real(path, episodes, lengths, duration, resume, realtime, setup, master, slave, quiet)
        return
    plan = RecordPlan(path, episodes, lengths, duration, seed, resume, realtime, clearance=reach_gap,
                      slave_push=slave_push)

    current = [0]
    bars = ProgressBars(enabled=False) if quiet else ProgressBars()  # an ETA over the episodes on a terminal

    def started(i: int, length: float) -> None:
        current[0] = i
        if not quiet:
            bars.line(f"episode {i}: mop {length * 1000:.0f} mm ...")

    rows: list[list[Any]] = []

    def done(r: Any) -> None:
        rt = r.stats.get("realtime_factor", 0.0)
        rows.append([r.name, f"{r.mop_length:.3f}", r.samples, "yes" if r.completed else "NO",
                     f"{100 * r.contact_share:.1f}", f"{r.rms_error_max:.2e}", f"{rt:.1f}",
                     int(r.recorder.get("max_queue_depth", 0)), int(r.recorder.get("queue_full_events", 0))])
        if not quiet:
            bars.line(f"  {r.name}: {r.samples} samples, {r.reason}")
        bars.tick("episodes", len(rows), episodes)

    films: list[VideoRecorder] = []  # one video of all episodes, bound to each episode's slave in turn

    def filmed(world: Any) -> None:
        title = f"episode {current[0]}, mop {world.slave.mop_length * 1000:.0f} mm"
        if not films:
            film = stack.enter_context(recording_video(spec, world.slave, phase_text(world.operator.cfg), title,
                                                       realtime))
            assert film is not None
            films.append(film)
        else:
            films[0].bind(world.slave, title, phase_text(world.operator.cfg))

    listeners = [lambda s: films[0](s)] if spec else []
    lv = live_view(view, view_save, setup.loop.control_period)
    if lv is not None:
        listeners.append(lv)
    with contextlib.ExitStack() as stack:
        try:
            reports = record_simulated(plan, setup, master, slave, listeners, on_episode=started, on_done=done,
                                       on_world=filmed if spec else None)
        finally:
            close_view(lv, view_save)
            bars.close()
    click.echo(table(["episode", "mop m", "samples", "completed", "contact %", "rms err rad", "x realtime",
                      "max queue", "queue full"], rows))
    click.echo(f"wrote {len(reports)} episode(s) to {path}")
    if video:
        click.echo(f"wrote the video to {video}")


def _record_real(path: Path, episodes: int, lengths: list[float], duration: float | None, resume: bool, realtime: bool,
                 setup: Any, master: Any, slave: Any, quiet: bool) -> None:
    """Real arms: a person teleoperates; between episodes Enter starts, r re-records the last, q quits.
    Ctrl-C during an episode ends it early (kept, marked incomplete)."""
    from kinova_bcil.tasks.record import record_real
    from kinova_bcil.tasks.session import StatusLine, format_faults

    if not realtime:
        raise click.UsageError("real arms need --realtime: lock-step timing exists only on the simulator")
    person = click.prompt("demonstrator's name", default="operator")

    def ask(i: int, n: int, length: float) -> str:
        return str(click.prompt(f"episode {i + 1}/{n} at mop {length:.3f} m: [Enter] start, r re-record the last, "
                                "q quit", default="", show_default=False))

    plan = RecordPlan(path, episodes, lengths, duration, resume=resume, realtime=True)
    reports = record_real(plan, setup, master, slave, ask, person, [StatusLine(lambda s: click.echo(s, err=True))],
                          say=lambda line: click.echo(line, err=True))
    for r in reports:  # whether the loop held its period: on real arms the one sign of a slow link or host
        s = r.stats
        click.echo(f"{r.name}: {r.samples} samples, {r.reason}; {int(s.get('overruns', 0))} overruns, period error "
                   f"p99 {s.get('period_error_p99_us', float('nan')):.0f} us; {format_faults(r.faults)}")
    click.echo(f"wrote {len(reports)} episode(s) to {path}")

