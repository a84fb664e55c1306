"""`bcil teleop`: four-channel bilateral teleoperation between a master and a slave arm."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import click
import numpy as np

from kinova_bcil.cli.common import (
    bcil_errors,
    check_duration,
    check_mop_length,
    check_two_arms,
    close_view,
    live_view,
    load_arm,
    load_calibration,
    load_gains,
    load_loop,
    make_transport,
    stop_arms_on_signals,
    table,
    transport_options,
    viz_options,
)
from kinova_bcil.runtime.loop import RunResult
from kinova_bcil.tasks.metrics import TrackingMonitor
from kinova_bcil.tasks.operator import OperatorConfig
from kinova_bcil.tasks.session import ControlSetup


def common_run_options(f: Any) -> Any:
    """Options shared by teleop, record and play."""
    for opt in reversed([
        click.option("--mop-length", type=float, default=0.48, show_default=True,
                     help="simulated mop length, grasp point to pad (m)"),
        click.option("--duration", type=float, default=None, help="run length (s); default: the operator's script"),
        click.option("--realtime/--lockstep", default=False, show_default=True,
                     help="pace to the wall clock, or step the simulator as fast as possible"),
        click.option("--gains", "gains_file", type=click.Path(dir_okay=False), help="gains YAML (default: Table II)"),
        click.option("--calibration", "calibration_file", type=click.Path(dir_okay=False),
                     help="calibration YAML (default: Table I)"),
        click.option("--loop", "loop_file", type=click.Path(dir_okay=False), help="loop timing YAML"),
        click.option("--arm", "arm_file", type=click.Path(dir_okay=False), help="arm limits YAML"),
        click.option("--quiet", is_flag=True, help="no live status line"),
    ]):
        f = opt(f)
    return f


def setup_from(gains_file: str | None, calibration_file: str | None, loop_file: str | None,
               arm_file: str | None) -> ControlSetup:
    return ControlSetup(load_gains(gains_file), load_calibration(calibration_file), load_loop(loop_file),
                        load_arm(arm_file))


def is_sim(*interfaces: str) -> bool:
    return all(i == "kinova-sim" for i in interfaces)


def print_summary(result: RunResult, monitor: TrackingMonitor | None = None) -> None:
    s = result.stats
    click.echo(f"run {'completed' if result.completed else 'ended'}: {result.reason}; "
               f"{result.cycles} cycles, {result.missed} missed replies ridden through")
    keys = ["work_median_us", "work_p99_us", "work_max_us", "period_error_median_us", "period_error_p99_us",
            "overruns", "overruns_per_min", "wall_s", "realtime_factor"]
    click.echo(table(["cycle statistic", "value"], [[k, float(s.get(k, float("nan")))] for k in keys]))
    from kinova_bcil.tasks.session import format_faults

    click.echo(format_faults(result.faults))
    if monitor is not None and monitor.n:
        e, f = monitor.rms_error(), monitor.rms_force_sum()
        click.echo(table(["joint", "rms theta_m-theta_s rad", "max |err| rad", "rms tau_m+tau_s Nm"],
                         [[j, float(e[j]), float(monitor.err_max[j]), float(f[j])] for j in range(6)]))
        click.echo(f"pad on the desk {100 * monitor.contact / monitor.n:.1f}% of the run")


@click.command("teleop")
@transport_options("master", default_channel="master")
@transport_options("slave", default_channel="slave")
@common_run_options
@click.option("--seed", type=int, default=0, show_default=True, help="seed of the simulated operator")
@viz_options
@bcil_errors
@stop_arms_on_signals
def teleop(master_interface: str, master_channel: str, master_bitrate: int, master_fd: bool,
           slave_interface: str, slave_channel: str, slave_bitrate: int, slave_fd: bool,
           mop_length: float, duration: float | None, realtime: bool, gains_file: str | None,
           calibration_file: str | None, loop_file: str | None, arm_file: str | None, quiet: bool,
           seed: int, video: Path | None = None, view: bool = False, view_save: Path | None = None) -> None:
    """Four-channel bilateral teleoperation: the slave follows the master, the master feels the slave's contact.

    On the simulator (both interfaces kinova-sim) a simulated operator moves the master through the paper's
    mopping strokes while the slave holds a mop over a desk.
    """
    from kinova_bcil.tasks.mopping import build_world
    from kinova_bcil.tasks.session import StatusLine, host_gravity, run_teleop
    from kinova_bcil.tasks.video import checked_spec, phase_text, recording_video

    check_mop_length(mop_length)
    check_duration(duration)
    setup = setup_from(gains_file, calibration_file, loop_file, arm_file)
    setup.gravity = host_gravity(slave_channel, mop_length, master_channel)
    spec = checked_spec(video, realtime, is_sim(master_interface, slave_interface))
    master = make_transport(master_interface, master_channel, master_bitrate, master_fd)
    slave = make_transport(slave_interface, slave_channel, slave_bitrate, slave_fd)
    check_two_arms(master, slave)
    world = None
    op = OperatorConfig(seed=seed)
    if is_sim(master_interface, slave_interface):
        world = build_world(mop_length, op, master_channel=master_channel, slave_channel=slave_channel,
                            control_period=setup.loop.control_period)
    if duration is None:
        duration = op.duration if world is not None else 60.0
    monitor = TrackingMonitor()
    listeners: list[Any] = [monitor]
    if not quiet:
        listeners.append(StatusLine(lambda s: click.echo(s, err=True), 2.0, setup.loop.control_period))
    lv = live_view(view, view_save, setup.loop.control_period)
    try:
        if lv is not None:
            listeners.append(lv)
        with recording_video(spec, world.slave if world else None, phase_text(op),
                             "teleoperation", realtime) as vid:
            result = run_teleop(master, slave, setup, duration, realtime, [*listeners, *([vid] if vid else [])],
                                extras=world.pad_force if world else None)
    finally:
        close_view(lv, view_save)
        if world is not None:
            world.release()
    print_summary(result, monitor)
    if video:
        click.echo(f"wrote the video to {video}")
    if not np.isfinite(result.stats.get("work_median_us", 0.0)):
        raise click.ClickException("no cycle ran")
