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
    check_viz_outputs,
    close_view,
    common_run_options,
    config_inputs,
    is_sim,
    live_view,
    make_transport,
    print_summary,
    seed_option,
    setup_from,
    stop_arms_on_signals,
    transport_options,
    viz_options,
)
from kinova_bcil.tasks.metrics import TrackingMonitor
from kinova_bcil.tasks.operator import OperatorConfig
from kinova_bcil.tasks.rig import REAL_ARM_DURATION


@click.command("teleop")
@transport_options("master", default_channel="master")
@transport_options("slave", default_channel="slave")
@common_run_options
@seed_option("seed of the simulated operator", OperatorConfig)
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
    from kinova_bcil.tasks.rig import Rig
    from kinova_bcil.tasks.session import StatusLine
    from kinova_bcil.tasks.video import checked_spec, phase_text, recording_video

    check_mop_length(mop_length)
    check_duration(duration)
    setup = setup_from(gains_file, calibration_file, loop_file, arm_file)
    check_viz_outputs(video, view_save, config_inputs(gains_file, calibration_file, loop_file, arm_file))
    sim = is_sim(master_interface, slave_interface)
    spec = checked_spec(video, realtime, sim)
    master = make_transport(master_interface, master_channel, master_bitrate, master_fd)
    slave = make_transport(slave_interface, slave_channel, slave_bitrate, slave_fd)
    check_two_arms(master, slave)
    op = OperatorConfig(seed=seed)
    rig = (Rig.simulated(setup, mop_length, op, master=master, slave=slave) if sim
           else Rig.real(slave, master, setup, mop_length))
    with rig:
        if duration is None:
            duration = op.duration if sim else REAL_ARM_DURATION
        monitor = TrackingMonitor()
        listeners: list[Any] = [monitor]
        if not quiet:
            listeners.append(StatusLine(lambda s: click.echo(s, err=True), 2.0, setup.loop.control_period))
        lv = live_view(view, view_save, setup.loop.control_period)
        try:
            if lv is not None:
                listeners.append(lv)
            with recording_video(spec, rig.world.slave if rig.world else None, phase_text(op),
                                 "teleoperation", realtime) as vid:
                result = rig.teleop(duration, realtime=realtime, listeners=[*listeners, *([vid] if vid else [])])
        finally:
            close_view(lv, view_save)
    print_summary(result, monitor)
    if video:
        click.echo(f"wrote the video to {video}")
    if not np.isfinite(result.stats.get("work_median_us", 0.0)):
        raise click.ClickException("no cycle ran")
