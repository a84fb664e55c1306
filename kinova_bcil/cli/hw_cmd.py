"""`bcil hw`: the first connection to a real Gen2 through Kinova's SDK: probe, zero-torque, jog, check."""

from __future__ import annotations

import math
import sys

import click

from kinova_bcil.cli.common import (
    bcil_errors,
    field_option,
    load_calibration,
    load_loop,
    realtime_options,
    stop_arms_on_signals,
    table,
)
from kinova_bcil.config import MOP_LENGTH_RANGE
from kinova_bcil.drivers.sim.config import SimConfig

_SDK_DIR = click.option("--sdk-dir", type=click.Path(file_okay=False), default=None,
                        help="folder of Kinova's SDK libraries (default: $KINOVA_SDK_DIR, then the loader path)")
_SERIAL = click.option("--serial", required=True, help="the arm's serial number (bcil hw probe lists it)")


@click.group("hw")
def hw() -> None:
    """A real arm's first connection: probe (read-only), zero-torque, jog, and check (before every run).
    docs/hardware.md has the steps."""


@hw.command("probe")
@_SDK_DIR
def probe_cmd(sdk_dir: str | None) -> None:
    """Read-only: the SDK's library, RS-485 flavour and API version, each arm's serial, model, firmware and
    joint angles. Moves nothing and leaves the arm in its normal mode."""
    from kinova_bcil.drivers.kinova_sdk.binding import LibraryNotFound, NoDevice, meaning
    from kinova_bcil.tasks.hw import probe

    try:
        rep = probe(sdk_dir)
    except NoDevice as e:
        click.echo(f"no Kinova arm found: Kinova error {e.code}, {meaning(e.code)}", err=True)
        sys.exit(2)
    except LibraryNotFound as e:
        raise click.ClickException(str(e)) from None
    click.echo(f"library: {rep.library}")
    click.echo(f"RS-485 calls: {rep.flavour}")
    click.echo(f"API version: {rep.api_version}")
    click.echo(table(["serial", "model", "firmware", "joint angles (deg)"],
                     [[d.serial, d.model, d.firmware, " ".join(f"{t:.1f}" for t in d.theta_deg)]
                      for d in rep.devices]))


@hw.command("zero-torque")
@_SDK_DIR
@_SERIAL
@click.option("--yes", is_flag=True, help="do not ask for confirmation")
@bcil_errors
def zero_torque_cmd(sdk_dir: str | None, serial: str, yes: bool) -> None:
    """Zero the six torque sensors. The arm must be in the candle pose (straight up, every joint at 180 deg), at
    rest and touching nothing: the present torque of each joint becomes its zero."""
    from kinova_bcil.tasks.hw import zero_torque

    if not yes:
        click.confirm(f"Arm {serial} is in the candle pose, at rest, touching nothing; zero its torque sensors?",
                      abort=True)
    theta = zero_torque(serial, sdk_dir)
    click.echo(f"zeroed the torque sensors of arm {serial} at joint angles (deg) "
               f"{' '.join(f'{t:.1f}' for t in theta)}")


@hw.command("jog")
@_SDK_DIR
@_SERIAL
@click.option("--joint", type=click.IntRange(1, 6), required=True, help="joint to move, 1 (base) to 6 (wrist)")
@click.option("--angle", type=float, default=5.0, show_default=True, help="how far (deg, at most 15)")
@click.option("--speed", type=float, default=3.0, show_default=True, help="top speed (deg/s, at most 10)")
@click.option("--loop", "loop_file", type=click.Path(dir_okay=False), help="loop timing YAML (default: 10 ms)")
@realtime_options(True, "pace to the wall clock (a real arm), or as fast as a simulated one answers")
@click.option("--yes", is_flag=True, help="do not ask for confirmation")
@bcil_errors
@stop_arms_on_signals
def jog_cmd(sdk_dir: str | None, serial: str, joint: int, angle: float, speed: float, loop_file: str | None,
            realtime: bool, yes: bool) -> None:
    """Move one joint slowly through the high-level API (the base's protections on), then stop: the check before
    closing any loop that the arm moves the way the host thinks it does."""
    from kinova_bcil.config import LoopConfig, default_path, load_yaml
    from kinova_bcil.tasks.hw import jog

    loop = load_loop(loop_file) if loop_file else load_yaml(default_path("loop_api_10ms.yaml"), LoopConfig)
    if not yes:
        click.confirm(f"Move joint {joint} of arm {serial} by {angle:g} deg at {speed:g} deg/s? "
                      "Keep the power switch in reach.", abort=True)
    start, end = jog(serial, sdk_dir, joint, angle, speed, loop, realtime)
    click.echo(f"joint {joint}: {start:.2f} -> {end:.2f} deg (asked {angle:+g})")


@hw.command("check")
@_SDK_DIR
@_SERIAL
@click.option("--calibration", "calibration_file", type=click.Path(dir_okay=False),
              help="calibration YAML whose identified gravity the run will use (default: the nominal model)")
@click.option("--tool", type=click.Choice(["none", "mop"]), default="none", show_default=True,
              help="what the arm holds: the bare hand (master) or the mop (slave)")
@field_option("--mop-length", model=SimConfig, field="mop_length", type=click.FloatRange(*MOP_LENGTH_RANGE),
              help="the mop's length, grasp point to pad (m)")
@bcil_errors
def check_cmd(sdk_dir: str | None, serial: str, calibration_file: str | None, tool: str, mop_length: float) -> None:
    """Before a run, with the arm at rest in its start pose: its torque sensors' offsets and the gravity model's
    residual there. Moves nothing; one line per problem, with what to do, and exit status 1."""
    from typing import Literal, cast

    from kinova_bcil.drivers.gravity import ArmGravity
    from kinova_bcil.tasks.hw import check_at_rest

    cal = load_calibration(calibration_file)  # without a file, Table I's: the nominal gravity model
    model = ArmGravity.from_calibration(cal, cast(Literal["none", "mop"], tool), mop_length)
    rep = check_at_rest(serial, sdk_dir, model)
    click.echo(table(["joint", "angle (deg)", "torque (Nm)", "gravity model (Nm)", "residual (Nm)"],
                     [[str(j + 1), f"{math.degrees(rep.theta[j]):.1f}", f"{rep.tau_raw[j]:+.2f}",
                       f"{rep.gravity[j]:+.2f}", f"{rep.residual[j]:+.2f}"] for j in range(6)]))
    checked = ", ".join(str(j + 1) for j in rep.unloaded)
    click.echo(f"torque offsets checked on joint(s) {checked or 'none'} (gravity hardly loads them in this pose)")
    if not rep.ok:
        for line in rep.problems:
            click.echo(line, err=True)
        sys.exit(1)
    click.echo("ok: offsets and the gravity model within bounds at this pose")
