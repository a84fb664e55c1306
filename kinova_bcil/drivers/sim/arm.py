"""One simulated Kinova Gen2 arm: the facade the simulated bus, the registry and the worlds drive.

It composes three parts and runs the control period: the plant (`plant.Plant`, MuJoCo model and data, gravity),
the six actuators (`actuators.ActuatorBank`: commands, the active mode's loop, drive torque, torque sensors) and
what touches the tool (`contact.ToolContact`: the pad on the desk, an external wrench). A period is the hooks (world
scripts, the simulated operator), then the actuators' loop ticks, each followed by the tick's physics. The reported
`tau` removes the model's gravity torque from the sensor's reading (the tool is a configured payload).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import numpy as np
import numpy.typing as npt

from kinova_bcil.drivers.sim.actuators import BRAKE_RELEASE, ActuatorBank, Mode
from kinova_bcil.drivers.sim.config import SimConfig
from kinova_bcil.drivers.sim.contact import MOP_LENGTH_MAX, MOP_LENGTH_MIN, ToolContact
from kinova_bcil.drivers.sim.plant import Plant, Vec3
from kinova_bcil.types import N_JOINTS, Vec6

# the names others import from here, some of which live with the parts now
__all__ = ["BRAKE_RELEASE", "MOP_LENGTH_MAX", "MOP_LENGTH_MIN", "Hook", "Mode", "SimArm", "Vec3"]

Hook = Callable[["SimArm"], Any]
_DEG6 = np.full(N_JOINTS, 180.0 / math.pi)


class SimArm:
    """A simulated 6-DOF arm advanced one control period at a time by `step()`."""

    def __init__(self, cfg: SimConfig | None = None) -> None:
        self.cfg = cfg if cfg is not None else SimConfig()
        c = self.cfg
        self.plant = p = Plant(c)
        self.model, self.data = p.model, p.data
        self.contact = ToolContact(c, p)
        self.actuators = a = ActuatorBank(c, p)
        self.period = c.control_period
        # the actuators' loops tick `_ticks` times a control period (once at the 1 ms default), each tick the
        # plant's `substeps` physics steps: the loop's own 1 kHz whatever the host's period
        self._ticks = c.actuator_ticks
        # the buffers state() and the bus read every period (never reallocated): one attribute look-up each
        self._qpos, self._qvel, self._g, self._tau_raw = p.qpos, p.qvel, p.gravity, a.tau_raw
        self._hooks: list[Hook] = []
        self._k = 0
        self.reset(c.initial_pose)

    # --- state and time -------------------------------------------------------------------------------
    def reset(self, theta: npt.ArrayLike | None = None) -> None:
        """Put the arm at rest at `theta` (rad; default the configured initial pose), servo state cleared."""
        q = np.asarray(self.cfg.initial_pose if theta is None else theta, dtype=np.float64)
        if q.shape != (N_JOINTS,):
            raise ValueError(f"theta needs shape (6,), got {q.shape}")
        self.plant.reset(q, self._k * self.period)
        self.actuators.reset()

    @property
    def step_count(self) -> int:
        """Control periods advanced since the start."""
        return self._k

    @property
    def time(self) -> float:
        """Simulated time (s): whole control periods since the start."""
        return self._k * self.period

    @property
    def mode(self) -> Mode:
        return self.actuators.mode

    def set_mode(self, mode: str) -> None:
        """idle: the brake, the servo holds zero velocity; velocity: the servo follows velocity commands (a
        simulator facility: a Gen2 actuator has no velocity command); position: the actuators' PID position loop
        toward each joint's target, held when commands stop (the bus's mode, as on a real Gen2); torque: the drive
        applies the commanded torque, and falls back to holding its position `torque_revert` s after the last
        torque command."""
        self.actuators.set_mode(mode, self._k * self.period)

    @property
    def position_targets(self) -> list[float]:
        """The six actuators' position targets (rad), the list their loops read each period: the bus writes a
        checked, finite target into it directly."""
        return self.actuators.position.targets

    def set_velocity_command(self, joint: int, dtheta_cmd: float) -> None:
        """Velocity command for one joint (rad/s), clamped to its speed limit; feeds the watchdog."""
        self.actuators.set_velocity_command(joint, dtheta_cmd, self._k * self.period)

    def set_position_command(self, joint: int, theta_cmd: float) -> None:
        """Position target for one joint (rad), used in position mode; a NaN holds the present angle."""
        self.actuators.set_position_command(joint, theta_cmd, self._k * self.period)

    def set_torque_command(self, joint: int, tau_cmd: float) -> None:
        """Motor torque command for one joint (Nm), used in torque mode, clamped to the limit; feeds the watchdog."""
        self.actuators.set_torque_command(joint, tau_cmd, self._k * self.period)

    @property
    def watchdog_timeout(self) -> float:
        """Time without a command after which a joint brakes (s)."""
        return self.actuators.watchdog_timeout

    @watchdog_timeout.setter
    def watchdog_timeout(self, value: float) -> None:
        if not value > 0:
            raise ValueError("watchdog timeout must be positive")
        self.actuators.watchdog_timeout = float(value)

    def set_velocity_commands(self, dtheta_cmd: npt.ArrayLike, scale: float = 1.0) -> None:
        """All six velocity commands at once (rad/s, times `scale`: the bus passes deg/s and pi/180), each joint's
        exactly as set_velocity_command takes it."""
        self.actuators.set_velocity_commands(dtheta_cmd, scale, self._k * self.period)

    def step(self) -> None:
        """Advance exactly one control period: hooks, then the actuators' loops and the physics, one loop tick at a
        time (`actuator_period`, 1 ms: a single tick at the 1 ms default) toward the targets held over the period."""
        if self._hooks:
            for fn in tuple(self._hooks):
                fn(self)
        t = self._k * self.period
        if self._ticks == 1:
            a = self.actuators
            a.tick(t)
            self._physics()
            a.read_sensor()
        else:
            self.actuators.run_ticks(t, self._ticks, self._physics)
        self._k += 1

    def _physics(self) -> None:
        """One tick's physics, the drive torques and friction in place: the held wrench, then the plant."""
        contact = self.contact
        if contact.wrench_on:
            contact.apply_wrench()
        self.plant.step()

    def run(self, n: int) -> None:
        """`n` control periods."""
        for _ in range(n):
            self.step()

    def state(self) -> tuple[Vec6, Vec6, Vec6, Vec6]:
        """(theta rad, dtheta rad/s, tau_raw Nm, tau Nm): fresh float64 (6,) arrays.

        tau_raw is the sensor (drive torque + noise + offset); tau = tau_raw - gravity torque of the model at the
        current pose, the torque the joint exerts on the outside world.
        """
        theta = self._qpos.copy()
        return theta, self._qvel.copy(), self._tau_raw.copy(), self._tau_raw - self._g

    def wire_readings(self) -> tuple[list[float], list[float], list[float], list[float]]:
        """What the six actuators report, in their own units: theta (deg), dtheta (deg/s), tau_raw and tau (Nm);
        the same values as state(), straight from the buffers into floats for the bus."""
        return (
            (self._qpos * _DEG6).tolist(),
            (self._qvel * _DEG6).tolist(),
            self._tau_raw.tolist(),
            (self._tau_raw - self._g).tolist(),
        )

    def sensor_arrays(self) -> tuple[Vec6, Vec6, Vec6]:
        """theta (rad), dtheta (rad/s) and the torque sensor's reading (Nm): the arm's own buffers, not copies,
        valid until the next step; for the bus, which turns them into frames at once."""
        return self._qpos, self._qvel, self._tau_raw

    def wire_values(self) -> tuple[list[float], list[float], list[float]]:
        """What a Gen2 actuator reports of its state, in its own units: theta (deg), dtheta (deg/s), the torque
        sensor's reading (Nm, gravity in it)."""
        return (self._qpos * _DEG6).tolist(), (self._qvel * _DEG6).tolist(), self._tau_raw.tolist()

    # --- world ---------------------------------------------------------------------------------------
    @property
    def mop_length(self) -> float:
        """Grasp point to pad tip (m); 0 without a mop."""
        return self.contact.mop_length

    def set_mop_length(self, length: float) -> None:
        """Change the handle length live: the pad moves along the approach axis, the handle's mass spreads."""
        self.contact.set_mop_length(length)

    def set_external_force(self, f_world: npt.ArrayLike) -> None:
        """A force (N, world frame) at the grasp point, held until changed; zeros removes it."""
        self.contact.set_wrench(f_world, (0.0, 0.0, 0.0))

    def set_external_wrench(self, f_world: npt.ArrayLike, torque_world: npt.ArrayLike) -> None:
        """A force (N) at the grasp point and a torque (Nm) on the hand, world frame, held until changed."""
        self.contact.set_wrench(f_world, torque_world)

    @property
    def external_force(self) -> Vec3:
        return self.contact.external_force

    def ee_position(self) -> Vec3:
        """Grasp point (m, world)."""
        return self.plant.ee_xpos.copy()

    def ee_rotation(self) -> npt.NDArray[np.float64]:
        """Orientation of the end-effector frame (3,3); column 2 is the approach axis."""
        return self.plant.ee_xmat.copy()

    def ee_velocity(self) -> Vec3:
        """Linear velocity of the grasp point (m/s, world)."""
        return self.ee_twist()[0].copy()

    def ee_twist(self) -> tuple[Vec3, Vec3]:
        """(linear m/s, angular rad/s) velocity of the end-effector frame, world, from one evaluation."""
        return self.plant.ee_twist()

    def ee_angular_velocity(self) -> Vec3:
        """Angular velocity of the end-effector frame (rad/s, world)."""
        return self.ee_twist()[1].copy()

    def pad_position(self) -> Vec3:
        """Centre of the pad's working face, the tip (m, world)."""
        return self.contact.pad_position()

    def contact_force(self) -> Vec3:
        """Force of the desk on the pad (N, world), summed over the contact points."""
        return self.contact.contact_force()

    def in_contact(self) -> bool:
        return self.contact.in_contact()

    def pad_jacobian(self) -> npt.NDArray[np.float64]:
        """Translational Jacobian (3,6) of the pad's contact point (force-weighted, else the tip) wrt theta."""
        return self.contact.pad_jacobian()

    # --- ground truth --------------------------------------------------------------------------------
    @property
    def qpos(self) -> Vec6:
        return self._qpos.copy()

    @property
    def qvel(self) -> Vec6:
        return self._qvel.copy()

    @property
    def armature(self) -> Vec6:
        """Reflected rotor inertia per joint (kg m^2)."""
        return self.plant.armature.copy()

    def mass_matrix(self) -> npt.NDArray[np.float64]:
        """Joint-space mass matrix of the arm's joints at the current pose (6,6), armature included."""
        return self.plant.mass_matrix()

    def gravity_torque(self) -> Vec6:
        """Gravity torque of the model (tool included) at the current pose (Nm)."""
        return self._g.copy()

    @property
    def drive_torque(self) -> Vec6:
        """Torque the actuators delivered over the last period (Nm; the mean of its loop ticks), before sensor noise
        and offset."""
        return self.actuators.drive.copy()

    @property
    def integral(self) -> Vec6:
        return np.array(self.actuators.integral)

    @property
    def saturations(self) -> npt.NDArray[np.int64]:
        """Loop ticks each joint's drive torque hit its limit."""
        return self.actuators.saturations

    @property
    def watchdog_trips_per_joint(self) -> npt.NDArray[np.int64]:
        return self.actuators.watchdog_trips

    @property
    def watchdog_trips(self) -> int:
        """Times a joint's command went stale and the watchdog braked it."""
        return int(self.actuators.watchdog_trips.sum())

    @property
    def torque_reverts(self) -> int:
        """Times torque mode fell back to holding position after its commands stopped."""
        return self.actuators.torque.reverts

    def add_hook(self, fn: Hook) -> None:
        """Call `fn(arm)` at the start of every step (world scripts, the simulated operator)."""
        self._hooks.append(fn)

    def remove_hook(self, fn: Hook) -> None:
        if fn in self._hooks:
            self._hooks.remove(fn)
