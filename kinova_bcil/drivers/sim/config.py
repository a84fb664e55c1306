"""Parameters of the simulated Kinova Gen2 arm and its world (the slave's mop and desk).

Every field carries its unit. Limits (joint range, speed, torque) are the arm's own, taken from `ArmConfig`.
"""

from __future__ import annotations

from typing import Literal

from pydantic import Field, field_validator, model_validator

from kinova_bcil.config import MOP_LENGTH, MOP_LENGTH_RANGE, ArmConfig, Model, Six
from kinova_bcil.drivers.model import ACTUATOR_PERIOD, MOP_MASS, PAD_MASS, PAD_THICKNESS

# Table I of the paper (kg m^2); kept here literally so the simulator does not depend on a calibration file.
TABLE_I_INERTIA = [0.939, 1.32, 1.32, 0.363, 0.196, 0.246]


def _default_arm() -> ArmConfig:
    # model_validate rather than ArmConfig(): mypy (without the pydantic plugin) cannot see positional defaults.
    return ArmConfig.model_validate({})


def _default_home() -> list[float]:
    return list(_default_arm().home)


class SimConfig(Model):
    """One simulated arm: timing, velocity servo, friction, torque sensor, tool and desk."""

    arm: ArmConfig = Field(default_factory=_default_arm, description="limits of the arm (rad, rad/s, Nm)")
    control_period: float = Field(default=0.001, gt=0, le=0.02, description="control period, one step() (s)")
    substeps: int = Field(
        default=2, ge=1, le=50,
        description="physics substeps per control period (1), at least one per actuator loop tick",
    )
    actuator_period: float = Field(
        default=ACTUATOR_PERIOD, gt=0, le=0.01,
        description="period of the actuators' own position loop (s): a Gen2 runs it at 1 kHz whatever the host's "
        "period, so a longer control period is that many ticks toward the held target",
    )
    joint_inertia: Six = Field(
        default=TABLE_I_INERTIA,
        description="target diagonal of the joint-space mass matrix at home, Table I (kg m^2); "
        "sets the armature (reflected rotor inertia) and scales the servo gain",
    )
    link_mass_scale: Six = Field(
        default=[1.0] * 6, description="each link's mass as a multiple of the nominal (1): an arm whose masses "
        "differ from the host's nominal model, for identification",
    )
    min_armature: float = Field(default=0.005, gt=0, description="smallest armature any joint gets (kg m^2)")
    servo_bandwidth: float = Field(
        default=80.0, gt=0, description="velocity servo bandwidth: Kv_i = bandwidth * J_i (rad/s)"
    )
    servo_integral: float = Field(
        default=20.0, ge=0, description="corner of the servo's integral action: Ki_i = servo_integral * Kv_i (rad/s)"
    )
    position_integral: float = Field(
        default=0.0, ge=0, le=50.0,
        description="corner of the actuators' position-loop integral: Ki_i = position_integral * Kp_i (rad/s); 0 "
        "matches the velocity servo's response (the gravity feedforward holds the static load)",
    )
    torque_revert: float = Field(
        default=0.2, gt=0, le=1.0, description="torque mode falls back to holding position this long after the "
        "last torque command (s), as Gen2 actuators do over RS-485",
    )
    gravity_feedforward: bool = Field(default=True, description="servo adds the model's gravity torque (on/off)")
    viscous: Six = Field(default=[0.2, 0.2, 0.2, 0.05, 0.05, 0.05], description="viscous joint friction (Nm s/rad)")
    coulomb: Six = Field(default=[0.2, 0.2, 0.2, 0.05, 0.05, 0.05], description="Coulomb joint friction (Nm)")
    coulomb_velocity: float = Field(
        default=0.01, gt=0, description="velocity scale of the smooth Coulomb model Fc*tanh(dtheta/v) (rad/s)"
    )
    sensor_noise: Six = Field(default=[0.0] * 6, description="torque sensor noise standard deviation (Nm)")
    sensor_offset: Six = Field(default=[0.0] * 6, description="torque sensor constant offset (Nm)")
    seed: int = Field(default=0, description="seed of the sensor noise generator (1)")
    watchdog_timeout: float = Field(
        default=0.05, gt=0, description="arm-side watchdog: brake when no command arrived for this long (s)"
    )
    initial_pose: Six = Field(default_factory=_default_home, description="joint angles at start (rad)")
    tool: Literal["none", "mop"] = Field(default="mop", description="tool in the hand: none (master) or mop (slave)")
    mop_length: float = Field(
        default=MOP_LENGTH, ge=MOP_LENGTH_RANGE[0], le=MOP_LENGTH_RANGE[1],
        description="grasp point to pad tip along the approach axis (m)",
    )
    mop_mass: float = Field(default=MOP_MASS, gt=0, le=2.0, description="mass of the mop handle (kg)")
    pad_mass: float = Field(default=PAD_MASS, gt=0, le=1.0, description="mass of the mop pad (kg)")
    handle_radius: float = Field(default=0.012, gt=0, le=0.05, description="radius of the mop handle (m)")
    pad_size: tuple[float, float, float] = Field(
        default=(0.12, 0.08, PAD_THICKNESS), description="pad box, full length x width x thickness (m)"
    )
    pad_stiffness: float = Field(default=3000.0, gt=0, description="stiffness of the sponge pad (N/m)")
    pad_damping: float = Field(default=20.0, ge=0, description="damping of the sponge pad (N s/m)")
    pad_travel: float = Field(default=0.03, gt=0, description="how far the sponge can be compressed (m)")
    pad_friction: float = Field(default=0.4, ge=0, le=3.0, description="pad-desk sliding friction coefficient (1)")
    desk_height: float = Field(default=-0.12, description="z of the desk top in the arm's base frame (m)")
    desk_position: tuple[float, float] = Field(default=(0.45, -0.04), description="x, y of the desk centre (m)")
    desk_size: tuple[float, float] = Field(default=(1.0, 0.8), description="desk top, full length x width (m)")
    desk_thickness: float = Field(default=0.04, gt=0, description="thickness of the desk top (m)")

    @field_validator("pad_size")
    @classmethod
    def _pad(cls, v: tuple[float, float, float]) -> tuple[float, float, float]:
        if any(x <= 0 for x in v):
            raise ValueError("pad_size must be positive")
        return v

    @field_validator("link_mass_scale")
    @classmethod
    def _scale(cls, v: list[float]) -> list[float]:
        if any(not 0.5 <= x <= 2.0 for x in v):
            raise ValueError("link_mass_scale must lie in [0.5, 2] on every link")
        return v

    @field_validator("desk_size")
    @classmethod
    def _desk(cls, v: tuple[float, float]) -> tuple[float, float]:
        if any(x <= 0 for x in v):
            raise ValueError("desk_size must be positive")
        return v

    @model_validator(mode="after")
    def _consistent(self) -> SimConfig:
        if self.pad_size[2] >= self.mop_length / 2:
            raise ValueError("pad thickness must be well below the mop length")
        return self

    @property
    def actuator_ticks(self) -> int:
        """Actuator loop ticks per control period: the nearest whole number of actuator periods, at least one
        (each tick is control_period / ticks long: exactly actuator_period when the period is a multiple of it)."""
        return max(1, round(self.control_period / self.actuator_period))

    @property
    def tick_substeps(self) -> int:
        """Physics substeps per actuator tick: `substeps` spread over the ticks, never fewer than one a tick."""
        return -(-self.substeps // self.actuator_ticks)

    @property
    def dt(self) -> float:
        """Physics time step (s)."""
        return self.control_period / (self.actuator_ticks * self.tick_substeps)
