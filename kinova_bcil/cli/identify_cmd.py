"""`bcil identify`: read gravity at rest over static poses, excite each joint, fit the gravity base parameters and
J, D, Fc, write a calibration YAML."""

from __future__ import annotations

import math
import sys
from pathlib import Path
from typing import TYPE_CHECKING, Any

import click
from pydantic import ValidationError

from kinova_bcil.calibration.excitation import ExcitationSpec
from kinova_bcil.calibration.poses import PoseSpec
from kinova_bcil.calibration.session import identify_run
from kinova_bcil.cli.common import (
    Terminated,
    bcil_errors,
    check_number,
    field_option,
    load_arm,
    load_calibration,
    load_loop,
    make_transport,
    realtime_option,
    seed_option,
    stop_arms_on_signals,
    table,
    transport_options,
)
from kinova_bcil.drivers.sim.config import SimConfig
from kinova_bcil.errors import BcilError, ConfigError, OutputError
from kinova_bcil.types import N_JOINTS

if TYPE_CHECKING:
    from kinova_bcil.calibration.excitation import ExcitationSpec
    from kinova_bcil.calibration.poses import PoseSpec
    from kinova_bcil.config import ArmConfig

DEFAULT_NOISE = 0.05  # Nm: simulated torque-sensor noise, on unless asked otherwise
MAX_NOISE = 10.0  # Nm: beyond this the simulated sensor says nothing about the joint
SIM_MOP_CLEAR = (0.0, -0.2, 0.3, 0.0, 0.0, 0.0)  # rad from home: the shoulder and elbow lift a mop off the desk


def parse_joints(text: str) -> list[int]:
    """'all', 'none' or a comma list such as '0,1,2' -> sorted distinct joint indices."""
    if text.strip().lower() == "all":
        return list(range(N_JOINTS))
    if text.strip().lower() == "none":
        return []
    try:
        joints = sorted({int(x) for x in text.split(",") if x.strip()})
    except ValueError:
        raise ConfigError(f"--joints: expected 'all', 'none' or indices like 0,1,2, got '{text}'") from None
    bad = [j for j in joints if not 0 <= j < N_JOINTS]
    if not joints or bad:
        raise ConfigError(f"--joints: joints are 0..{N_JOINTS - 1}, got '{text}'")
    return joints


def confirm_motion(channel: str, interface: str, poses: PoseSpec, joints: list[int], spec: ExcitationSpec,
                   arm: ArmConfig) -> None:
    """Ask before a real arm moves: what it will do, within which bounds; one line and no motion without a
    terminal to ask on (scripts pass --yes) or when the answer is no."""
    if not getattr(sys.stdin, "isatty", lambda: False)():
        raise click.ClickException("bcil identify moves a real arm and asks first: run it from a terminal, or pass "
                                   "--yes (scripts)")
    # the plan's peak speed is this fraction of the limit by construction, each plan checked against the limits
    frac = max(poses.speed_fraction, spec.speed_fraction if joints else 0.0)
    vmax = frac * max(arm.velocity_limit)
    excite = (f", then joint(s) {', '.join(map(str, joints))} one at a time for {spec.duration:g} s each"
              if joints else "")
    question = (f"Arm {channel} ({interface}) will move: {poses.poses} static poses within {poses.reach:g} rad of "
                f"where it stands{excite}, at most {100 * frac:.0f}% of each joint's speed limit "
                f"(up to {math.degrees(vmax):.0f} deg/s). Clear the space around it, keep the power switch in reach. "
                "Move it?")
    if not click.confirm(question, default=False):
        raise click.ClickException("not confirmed: nothing moved, nothing written")


@click.command("identify")
@transport_options(default_channel="identify")
@click.option("--joints", default="all", show_default=True,
              help="joints whose J, D, Fc to identify: 'all', 'none' (gravity only) or e.g. 0,1,2")
@field_option("--poses", model=PoseSpec, field="poses", type=int, help="static poses gravity is read at (1)")
@field_option("--reach", model=PoseSpec, field="reach", type=float,
              help="largest turn of any joint from the start pose while visiting the poses (rad)")
@click.option("--tool", type=click.Choice(["none", "mop"]), default="none", show_default=True,
              help="what the hand holds during identification (kept in the calibration)")
@field_option("--mop-length", model=SimConfig, field="mop_length", type=float,
              help="that mop's length, grasp point to pad tip (m); --tool mop only")
@field_option("--duration", model=ExcitationSpec, field="duration", type=float, help="excitation per joint (s)")
@field_option("--speed-fraction", model=ExcitationSpec, field="speed_fraction", type=float,
              help="peak excitation speed as a fraction of the speed limit (1)")
@click.option("--out", "out_file", type=click.Path(dir_okay=False), required=True, help="calibration YAML to write")
@seed_option("seed of the simulated sensor noise", SimConfig)
@click.option("--noise", type=float, default=DEFAULT_NOISE, show_default=True,
              help="simulated torque-sensor noise std (Nm); kinova-sim only")
@field_option("--cutoff", model=identify_run, field="cutoff", type=float,
              help="zero-phase low-pass and pseudo-derivative cut-off (rad/s)")
@realtime_option
@click.option("--calibration", "calibration_file", type=click.Path(dir_okay=False),
              help="nominal calibration shown beside the result and kept for joints not identified (default: Table I)")
@click.option("--loop", "loop_file", type=click.Path(dir_okay=False), help="loop timing YAML")
@click.option("--arm", "arm_file", type=click.Path(dir_okay=False), help="arm limits YAML")
@click.option("--quiet", is_flag=True, help="no progress bar")
@click.option("--force", is_flag=True, help="replace an existing file at --out that is not a calibration YAML")
@click.option("--yes", is_flag=True, help="a real arm: do not ask before it moves (for scripts)")
@bcil_errors
@stop_arms_on_signals
def identify(interface: str, channel: str, bitrate: int, fd: bool, joints: str, poses: int, reach: float,
             tool: str, mop_length: float, duration: float, speed_fraction: float, out_file: str, seed: int,
             noise: float, cutoff: float, realtime: bool, calibration_file: str | None, loop_file: str | None,
             arm_file: str | None, quiet: bool, force: bool = False, yes: bool = False) -> None:
    """Identify the arm's gravity model and each joint's inertia J, viscous and Coulomb friction.

    The arm first visits --poses static poses within --reach of where it stands (joint 0 still, the hand and the
    tool never below their start height: start from a pose with room below and around), holding each still while
    the torques are read; the gravity base parameters fitted to them give a model valid in every pose. Then each
    selected joint in turn follows a smooth multi-sine velocity trajectory while the others hold. Every plan is
    checked against the speed, range and torque limits before anything moves; the file is written only when
    everything was fitted. On a real arm it asks first (--yes: not); run it there with --realtime.
    """
    from kinova_bcil.calibration.session import identify_gravity, run_excitation, to_calibration
    from kinova_bcil.config import CalibrationConfig, describe_validation, save_yaml, yaml_kind
    from kinova_bcil.fileio import check_output

    out = Path(out_file)
    # before the arm moves: a run that cannot be saved, or would be saved over an input, is not started
    try:
        check_output(out, yaml_kind(CalibrationConfig, "a calibration YAML"), "--out",
                     [("the --calibration it starts from", calibration_file), ("the --loop file", loop_file),
                      ("the --arm file", arm_file)], force)
    except OutputError as e:
        raise click.ClickException(f"cannot write the calibration: {e}") from None
    ids = parse_joints(joints)
    arm = load_arm(arm_file)
    loop = load_loop(loop_file)
    nominal = load_calibration(calibration_file)
    check_number(mop_length, "--mop-length", 0.0, 2.0, "m", lo_open=True)
    try:
        spec = ExcitationSpec.model_validate({"duration": duration, "speed_fraction": speed_fraction})
        pose_spec = PoseSpec.model_validate({"poses": poses, "reach": reach,
                                             "tool_length": mop_length if tool == "mop" else 0.0})
    except ValidationError as e:
        option = "--" + str(e.errors()[0]["loc"][0]).replace("_", "-")
        raise ConfigError(f"{option}: {describe_validation(e).split(': ', 1)[1]}") from None
    # the filter's cut-off below the Nyquist frequency of the loop: checked now, not after the arm has moved
    check_number(cutoff, "--cutoff", 0.0, math.pi / loop.control_period, "rad/s", lo_open=True)
    check_number(noise, "--noise", 0.0, MAX_NOISE, "Nm")
    transport = make_transport(interface, channel, bitrate, fd)
    if interface != "kinova-sim" and not yes:  # a simulated arm moves nothing in the room: no question
        confirm_motion(channel, interface, pose_spec, ids, spec, arm)
    extras: dict[str, Any] = {"interface": interface, "channel": channel, "realtime": realtime, "cutoff_rad_s": cutoff}
    held = (tool, mop_length if tool == "mop" else None)
    world = None
    if interface == "kinova-sim":
        from kinova_bcil.drivers.sim import registry

        world = registry.get(channel)
        if world is None:  # a test or a task may have built the world already; otherwise the bare arm
            # the simulator's home rests a mop's pad on the desk; a user starts identification clear of it
            start = list(arm.home) if tool == "none" else [h + d for h, d in zip(arm.home, SIM_MOP_CLEAR, strict=True)]
            world = registry.create(channel, SimConfig(arm=arm, tool=tool, mop_length=mop_length,
                                                       sensor_noise=[noise] * N_JOINTS, seed=seed,
                                                       control_period=loop.control_period, initial_pose=start))
        if (world.cfg.tool, world.cfg.mop_length if world.cfg.tool == "mop" else None) != held:
            held_sim = "no tool" if world.cfg.tool == "none" else f"a {world.cfg.mop_length:g} m mop"
            raise ConfigError(f"--tool {tool}: the simulated arm on channel '{channel}' holds {held_sim}; "
                              "say what it holds")
        extras["sim"] = {"sensor_noise_Nm": list(world.cfg.sensor_noise), "seed": world.cfg.seed}

    last = [-1, -1]  # joint, percent shown

    def progress(joint: int, done: int, total: int) -> None:
        if quiet:
            return
        pct = 100 * done // max(total, 1)
        if [joint, pct] != last:
            last[:] = [joint, pct]
            bar = "#" * (pct // 5)
            what = "poses  " if joint < 0 else f"joint {joint}"
            click.echo(f"\r{what} [{bar:<20}] {pct:3d}%", nl=pct == 100, err=True)

    try:
        session = run_excitation(transport, ids, spec, arm, loop, realtime, progress, poses=pose_spec)
        gravity = identify_gravity(session)
        fits = identify_run(session, cutoff, gravity=gravity.torque)
        cal = to_calibration(session, fits, nominal, arm.name, extras, gravity, held)
    except Terminated:
        raise
    except KeyboardInterrupt:
        click.echo("\ninterrupted: arm stopped, nothing written", err=True)
        raise SystemExit(130) from None
    except BcilError as e:
        raise click.ClickException(f"{e} (arm stopped, nothing written)") from None
    earlier = out.is_file() and out.stat().st_size > 0  # said below: a calibration is never replaced silently
    try:
        save_yaml(cal, out)
    except OSError as e:  # a full disk, a folder gone read-only during the run
        raise click.ClickException(f"cannot write the calibration {out}: {e.strerror or e} (arm stopped)") from None
    rows = []
    for f in fits:
        i = f.joint
        rows.append([i, f"{f.J:.4g} ± {f.stderr['J']:.2g}", nominal.inertia[i], f"{f.D:.3g} ± {f.stderr['D']:.2g}",
                     f"{f.Fc:.3g} ± {f.stderr['Fc']:.2g}", f"{f.r2:.5f}", f.residual_rms, f.n_samples])
    if rows:
        click.echo(table(["joint", "J kg m^2", "J nominal", "D Nm s/rad", "Fc Nm", "R^2", "rms Nm", "samples"],
                         rows))
    names = {"D": ("viscous friction", "Nm s/rad"), "Fc": ("Coulomb friction", "Nm")}
    for f in fits:
        for p, free in f.held_at_zero.items():
            what, unit = names[p]
            click.echo(f"warning: joint {f.joint}: {what} fitted below zero ({free:.3g} ± {f.stderr[p]:.2g} {unit}), "
                       f"held at 0 and the rest refitted; a longer --duration pins it down", err=True)
    held_text = "bare hand" if tool == "none" else f"mop {mop_length:g} m"
    click.echo(f"gravity: {len(gravity.values)} base parameters over {gravity.n_poses} static poses ({held_text}), "
               f"residual {gravity.residual_rms:.4f} Nm rms, condition number {gravity.cond:.3g}")
    click.echo(f"{'replaced the earlier calibration' if earlier else 'wrote'} {out} ({gravity.n_poses} poses, "
               f"{sum(r.theta.shape[0] for r in session.recordings)} excitation samples, {session.wall:.1f} s)")
