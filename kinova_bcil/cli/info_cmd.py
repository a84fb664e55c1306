"""`bcil info`: connect through the configured transport and show the arm's joints, state and limits."""

from __future__ import annotations

import math

import click

from kinova_bcil.cli.common import bcil_errors, load_arm, load_calibration, make_transport, table, transport_options
from kinova_bcil.drivers.gravity import ArmGravity, calibration_mass_params
from kinova_bcil.drivers.kinova_gen2 import KinovaGen2

_DEG = 180.0 / math.pi


@click.command("info")
@transport_options()
@click.option("--arm", "arm_file", type=click.Path(dir_okay=False), help="arm limits YAML (default: data/)")
@click.option("--calibration", "calibration_file", type=click.Path(dir_okay=False),
              help="calibration YAML whose identified gravity gives tau_gf (default: Table I, the nominal model)")
@bcil_errors
def info(interface: str, channel: str, bitrate: int, fd: bool, arm_file: str | None,
         calibration_file: str | None) -> None:
    """Connect to one arm and list its joints with their state and limits."""
    arm_cfg = load_arm(arm_file)
    cal = load_calibration(calibration_file)
    pi, source = calibration_mass_params(cal)
    tcfg = make_transport(interface, channel, bitrate, fd)
    with KinovaGen2(tcfg, arm_cfg, gravity=ArmGravity(mass_params=pi)) as arm:
        status = arm.status()
        state = arm.read()
        click.echo(f"arm {arm_cfg.name} on interface '{interface}', channel '{channel}' "
                   f"({'CAN FD' if fd else 'classic CAN'}, {bitrate} bit/s): {len(status)} joints answered")
        rows = []
        for j in range(6):
            lo, hi = arm_cfg.joint_lower[j], arm_cfg.joint_upper[j]
            rng = "continuous" if hi - lo > 100 else f"{lo * _DEG:.0f}..{hi * _DEG:.0f}"
            rows.append([
                j, f"{state.theta[j] * _DEG:.2f}", f"{state.dtheta[j] * _DEG:.3f}", f"{state.tau_raw[j]:.3f}",
                f"{state.tau[j]:.3f}", rng, f"{arm_cfg.velocity_limit[j] * _DEG:.0f}", f"{arm_cfg.torque_limit[j]:.0f}",
                f"{status[j].values[0]:.2f}",
            ])
        click.echo(table(
            ["joint", "theta deg", "dtheta deg/s", "tau Nm", "tau_gf Nm", "range deg", "vmax deg/s", "tmax Nm",
             "current A"],
            rows))
        click.echo(f"gravity (tau_gf = tau - gravity, bare hand): {source}")
