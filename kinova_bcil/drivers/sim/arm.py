"""One simulated Kinova Gen2 arm: MuJoCo physics, the actuators' own velocity servo, torque sensors, watchdog.

The actuator model mirrors what the host sees on the real arm: it sends joint velocity commands, and each joint's
1 kHz loop turns them into motor torque (PI on the velocity error plus the model's gravity torque, saturated at the
torque limit). The torque sensor sits on the motor side: it reads the drive torque, so at rest it shows the
gravity torque plus the load; `tau` removes the model's gravity torque (the tool is a configured payload).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any, Literal

import numpy as np
import numpy.typing as npt

from kinova_bcil.drivers.sim import native
from kinova_bcil.drivers.sim.config import SimConfig
from kinova_bcil.drivers.sim.contact import MOP_LENGTH_MAX, MOP_LENGTH_MIN, ToolContact
from kinova_bcil.drivers.sim.plant import Plant, Vec3
from kinova_bcil.types import N_JOINTS, Vec6

# the names others import from here, the mop's length range among them (it lives with the tool's contact now)
__all__ = ["BRAKE_RELEASE", "MOP_LENGTH_MAX", "MOP_LENGTH_MIN", "Hook", "Mode", "SimArm", "Vec3"]

Mode = Literal["idle", "velocity", "position", "torque"]
_MODES = ("idle", "velocity", "position", "torque")
Hook = Callable[["SimArm"], Any]

# Speed below which a braking joint counts as stopped and its servo latches the angle (rad/s).
BRAKE_RELEASE = 1e-4
_ZEROS: list[float] = [0.0] * N_JOINTS
_NOT_BRAKING: list[bool] = [False] * N_JOINTS
_DEG6 = np.full(N_JOINTS, 180.0 / math.pi)


class SimArm:
    """A simulated 6-DOF arm advanced one control period at a time by `step()`."""

    def __init__(self, cfg: SimConfig | None = None) -> None:
        self.cfg = cfg if cfg is not None else SimConfig()
        c = self.cfg
        self.plant = p = Plant(c)
        self.model, self.data = p.model, p.data
        self.period = c.control_period
        # the actuators' loops tick `_ticks` times a control period (once at the 1 ms default), each tick
        # the plant's `substeps` physics steps: the loop's own 1 kHz whatever the host's period
        self._ticks = c.actuator_ticks
        self._tick_period = c.control_period / self._ticks
        self._inv_tick = 1.0 / self._tick_period
        self._kv = c.servo_bandwidth * np.asarray(c.joint_inertia, dtype=np.float64)
        self._ki = c.servo_integral * self._kv
        # The actuators' position loop (position mode): PID on the angle error, with the target's rate as the
        # derivative's reference. Kp = servo_integral Kv and Kd = Kv make it the velocity servo above fed with the
        # target's rate: the same response wherever neither saturates (docs/safety.md, "simulated actuators").
        self._kp_pos = c.servo_integral * self._kv
        self._ki_pos = c.position_integral * self._kp_pos
        self._torque_revert = c.torque_revert
        self._tlim = c.arm.arr("torque_limit")
        self._vlim = c.arm.arr("velocity_limit")
        self._vlim_l: list[float] = self._vlim.tolist()
        self._tlim_l: list[float] = self._tlim.tolist()
        self._fc = c.arr("coulomb")
        self._inv_vc = 1.0 / c.coulomb_velocity
        self._noise_std = c.arr("sensor_noise")
        self._noisy = bool(np.any(self._noise_std > 0))
        self._offset = c.arr("sensor_offset")
        self._rng = np.random.default_rng(c.seed)
        self._ff = 1.0 if c.gravity_feedforward else 0.0
        self._timeout = c.watchdog_timeout

        # the plant's views, read every tick
        self._qpos, self._qvel, self._ctrl, self._qfrc = p.qpos, p.qvel, p.ctrl, p.friction
        self.contact = ToolContact(c, p)

        self._hooks: list[Hook] = []
        self._mode: Mode = "idle"
        self._k = 0
        # The per-joint command and servo state is kept in Python lists: the bus sets it one joint at a time, six
        # times a period, a list item costs a fifth of a numpy element, and step() runs the servo on floats.
        self._cmd: list[float] = [0.0] * N_JOINTS
        self._pos_cmd: list[float] = [0.0] * N_JOINTS
        self._pos_prev: list[float] = [0.0] * N_JOINTS  # the target at the last step, for the derivative's reference
        self._pos_integral: list[float] = [0.0] * N_JOINTS
        self._kp_pos_l: list[float] = self._kp_pos.tolist()
        self._ki_pos_t: list[float] = (self._ki_pos * self._tick_period).tolist()
        self.torque_reverts = 0  # times torque mode fell back to holding position after its commands stopped
        self._tau_cmd: list[float] = [0.0] * N_JOINTS
        self._last_cmd: list[float] = [0.0] * N_JOINTS
        self._fresh: list[bool] = [False] * N_JOINTS
        self._braking: list[bool] = [False] * N_JOINTS
        self._integral: list[float] = [0.0] * N_JOINTS
        # the servo's constants as lists: step() runs its six joints as plain floats (see there)
        self._kv_l: list[float] = self._kv.tolist()
        self._ki_t: list[float] = (self._ki * self._tick_period).tolist()
        self._fc_l: list[float] = self._fc.tolist()
        self._drive = np.zeros(N_JOINTS)
        self._loop = native.position_loop()  # the compiled position loop, else the Python one
        self._drive_sum = np.zeros(N_JOINTS)
        self._tau_raw = np.zeros(N_JOINTS)
        self._g = p.gravity
        self.watchdog_trips_per_joint = np.zeros(N_JOINTS, dtype=np.int64)
        self.saturations = np.zeros(N_JOINTS, dtype=np.int64)
        self.reset(c.initial_pose)

    # --- state and time -------------------------------------------------------------------------------
    def reset(self, theta: npt.ArrayLike | None = None) -> None:
        """Put the arm at rest at `theta` (rad; default the configured initial pose), servo state cleared."""
        q = np.asarray(self.cfg.initial_pose if theta is None else theta, dtype=np.float64)
        if q.shape != (N_JOINTS,):
            raise ValueError(f"theta needs shape (6,), got {q.shape}")
        self.plant.reset(q, self._k * self.period)
        self._integral = [0.0] * N_JOINTS
        self._cmd = [0.0] * N_JOINTS
        self._fresh = [False] * N_JOINTS
        self._braking = [False] * N_JOINTS
        self._hold_here()
        self._drive[:] = self._ff * self._g
        self._read_sensor()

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
        return self._mode

    def set_mode(self, mode: str) -> None:
        """idle: the brake, the servo holds zero velocity; velocity: the servo follows velocity commands (a
        simulator facility: a Gen2 actuator has no velocity command); position: the actuators' PID position loop
        toward each joint's target, held when commands stop (the bus's mode, as on a real Gen2); torque: the drive
        applies the commanded torque, and falls back to holding its position `torque_revert` s after the last
        torque command."""
        if mode not in _MODES:
            raise ValueError(f"mode must be one of {_MODES}, got {mode!r}")
        if mode != self._mode:
            self._cmd = [0.0] * N_JOINTS
            self._fresh = [False] * N_JOINTS
            if mode in ("position", "torque"):
                self._hold_here()
                self._last_cmd = [self._k * self.period] * N_JOINTS
            if mode == "idle":
                self._brake(np.ones(N_JOINTS, dtype=bool))
        self._mode = mode  # type: ignore[assignment]

    @property
    def position_targets(self) -> list[float]:
        """The six actuators' position targets (rad), the list their loops read each period: the bus writes a
        checked, finite target into it directly."""
        return self._pos_cmd

    def _hold_here(self) -> None:
        """Position targets at the present angles: what an actuator does when its position loop takes over."""
        self._pos_cmd[:] = self._qpos.tolist()  # in place: the bus holds the list
        self._pos_prev = list(self._pos_cmd)
        self._pos_integral = [0.0] * N_JOINTS

    def _brake(self, joints: npt.NDArray[np.bool_]) -> None:
        # Braking re-anchors the servo where the joint stops, as a position-based actuator latches its angle on
        # a stop: the integral (the position error it had built, i.e. the friction or contact load it was
        # holding while moving) is dropped, so the joint stops at the proportional rate instead of unwinding
        # the integral slowly. Gravity stays held by the feedforward.
        # Until the joint has come to rest the integral stays frozen, or it would pull the joint back to where the
        # brake engaged.
        # A joint already at rest keeps its integral: it is holding a load, and dropping it would let it sag.
        moving = joints & (np.abs(self._qvel) > 0.01)
        if self._ff:
            self._integral = [0.0 if m else i for i, m in zip(self._integral, moving.tolist(), strict=True)]
        self._braking = (np.array(self._braking) | moving).tolist()

    def set_velocity_command(self, joint: int, dtheta_cmd: float) -> None:
        """Velocity command for one joint (rad/s), clamped to its speed limit; feeds the watchdog."""
        if not 0 <= joint < N_JOINTS:
            raise IndexError(f"joint {joint} out of range 0..5")
        v = float(dtheta_cmd)
        if v != v:  # NaN
            v = 0.0
        lim = self._vlim_l[joint]
        self._cmd[joint] = lim if v > lim else (-lim if v < -lim else v)
        self._last_cmd[joint] = self._k * self.period
        self._fresh[joint] = True
        if self._mode == "velocity":
            self._braking[joint] = False

    def _feed(self, joint: int) -> None:
        self._last_cmd[joint] = self._k * self.period
        self._fresh[joint] = True
        if self._mode != "idle":
            self._braking[joint] = False

    def set_position_command(self, joint: int, theta_cmd: float) -> None:
        """Position target for one joint (rad), used in position mode; a NaN holds the present angle."""
        if not 0 <= joint < N_JOINTS:
            raise IndexError(f"joint {joint} out of range 0..5")
        v = float(theta_cmd)
        self._pos_cmd[joint] = float(self._qpos[joint]) if v != v else v
        self._feed(joint)

    def set_torque_command(self, joint: int, tau_cmd: float) -> None:
        """Motor torque command for one joint (Nm), used in torque mode, clamped to the limit; feeds the watchdog."""
        if not 0 <= joint < N_JOINTS:
            raise IndexError(f"joint {joint} out of range 0..5")
        v = 0.0 if math.isnan(float(tau_cmd)) else float(tau_cmd)
        lim = self._tlim_l[joint]
        self._tau_cmd[joint] = min(max(v, -lim), lim)
        self._feed(joint)

    @property
    def watchdog_timeout(self) -> float:
        """Time without a command after which a joint brakes (s)."""
        return self._timeout

    @watchdog_timeout.setter
    def watchdog_timeout(self, value: float) -> None:
        if not value > 0:
            raise ValueError("watchdog timeout must be positive")
        self._timeout = float(value)

    def set_velocity_commands(self, dtheta_cmd: npt.ArrayLike, scale: float = 1.0) -> None:
        """All six velocity commands at once (rad/s, times `scale`: the bus passes deg/s and pi/180), each joint's
        exactly as set_velocity_command takes it."""
        if not (type(dtheta_cmd) is list or type(dtheta_cmd) is tuple) or len(dtheta_cmd) != N_JOINTS:
            arr = np.asarray(dtheta_cmd, dtype=np.float64)
            for i in range(N_JOINTS):
                self.set_velocity_command(i, float(arr[i]) * scale)
            return
        # set_velocity_command's body for the six joints in one call: the group command lands here every period
        t = self._k * self.period
        lims, cmd, last, fresh = self._vlim_l, self._cmd, self._last_cmd, self._fresh
        for j in range(N_JOINTS):
            v = float(dtheta_cmd[j] * scale)
            if v != v:  # NaN
                v = 0.0
            lim = lims[j]
            cmd[j] = lim if v > lim else (-lim if v < -lim else v)
            last[j] = t
            fresh[j] = True
        if self._mode == "velocity":
            self._braking[:] = _NOT_BRAKING

    def step(self) -> None:
        """Advance exactly one control period: hooks, then the actuators' loops and the physics, one loop tick at a
        time (`actuator_period`, 1 ms: a single tick at the 1 ms default) toward the targets held over the period."""
        if self._hooks:
            for fn in tuple(self._hooks):
                fn(self)
        if self._ticks == 1:
            self._tick()
        else:
            self._ticks_of_period()
        self._k += 1

    def _ticks_of_period(self) -> None:
        """The period's actuator ticks, as a Gen2 runs its 1 kHz loop between the host's commands. The position
        loop's derivative reference is the target's rate over the period (its change since the last period's),
        held for every tick: taken between ticks, a held target's change would be one kick `_ticks` times larger.
        The torque reported is the drive torque's mean over the period's ticks (see docs/actuators.md)."""
        pcs, prev = self._pos_cmd, self._pos_prev
        lead = [(pc - p) / self._ticks for pc, p in zip(pcs, prev, strict=True)]  # rate x tick period
        mean = self._drive_sum
        mean[:] = 0.0
        for _ in range(self._ticks):
            prev[:] = [pc - d for pc, d in zip(pcs, lead, strict=True)]
            self._tick()
            mean += self._drive
        np.multiply(mean, 1.0 / self._ticks, out=self._drive)
        self._read_sensor()

    def _tick(self) -> None:
        """One tick of the actuators' loops (mode, watchdog, servo or position loop) and its physics substeps."""
        mode = self._mode
        if mode == "position":  # the bus's mode, every tick of a teleoperation: nothing else to look at
            self._position_loop()
            return
        t = self._k * self.period
        if mode == "torque" and t - min(self._last_cmd) > self._torque_revert:
            # the actuators leave torque mode when its commands stop, and hold where they are
            self.torque_reverts += 1
            self._mode = "position"
            self._hold_here()
            self._position_loop()
            return
        dq = self._qvel.tolist()
        fresh = self._fresh
        # The servo runs on plain floats, joint by joint: on (6,) arrays each numpy call costs about as much as
        # the whole arithmetic of one joint, and this is a large part of a lock-step cycle.
        cmd: list[float]
        if mode != "idle":
            last = self._last_cmd
            if mode == "velocity" and t - min(last) > self._timeout:  # some joint's command may have gone stale
                stale = [f and (t - lc) > self._timeout for f, lc in zip(fresh, last, strict=True)]
                if any(stale):
                    st = np.array(stale)
                    self.watchdog_trips_per_joint += st
                    fresh = self._fresh = [f and not x for f, x in zip(fresh, stale, strict=True)]
                    self._brake(st)
            if mode == "velocity":
                cmd = self._cmd if all(fresh) else [c if f else 0.0 for c, f in zip(self._cmd, fresh, strict=True)]
            else:
                cmd = _ZEROS
        else:
            cmd = _ZEROS
        g = self._g.tolist() if self._ff else _ZEROS
        integ = self._integral
        kv, kit, tl = self._kv_l, self._ki_t, self._tlim_l
        braking = self._braking
        any_braking = True in braking
        torque = mode == "torque"
        fc, inv_vc, tanh = self._fc_l, self._inv_vc, math.tanh
        u_out = [0.0] * N_JOINTS
        friction = [0.0] * N_JOINTS
        for j in range(N_JOINTS):
            q = dq[j]
            e = cmd[j] - q
            u = kv[j] * e + integ[j] + g[j]
            lim = tl[j]
            if u > lim or u < -lim:
                self.saturations[j] += 1
                # Conditional integration: a saturated joint stops winding up in the direction it saturates.
                if (e > 0.0) == (u > 0.0):
                    e = 0.0
                u = lim if u > 0.0 else -lim
            if any_braking and braking[j]:
                if abs(q) > BRAKE_RELEASE:
                    e = 0.0
                else:
                    braking[j] = False
            if torque and fresh[j]:
                # a torque-controlled joint applies its command; a stale one falls back to the braking servo
                u = self._tau_cmd[j]
                e = 0.0
            i = integ[j] + kit[j] * e
            integ[j] = lim if i > lim else (-lim if i < -lim else i)
            u_out[j] = u
            # smooth Coulomb friction against motion, held over the period like the servo torque
            friction[j] = -fc[j] * tanh(q * inv_vc)
        self._apply(u_out, friction)

    def _position_loop(self) -> None:
        """One tick of the six actuators' PID position loops (`position_loop.PositionLoop`: the compiled loop or
        the Python one, the same arithmetic to the bit), then the physics."""
        self._loop(self._qpos, self._qvel, self._g if self._ff else None, self._pos_cmd, self._pos_prev,
                   self._pos_integral, self._kp_pos_l, self._kv_l, self._ki_pos_t, self._tlim_l, self._fc_l,
                   self._inv_tick, self._inv_vc, self.saturations, self._drive, self._ctrl, self._qfrc)
        self._advance()

    def _apply(self, u_out: list[float], friction: list[float]) -> None:
        """Hold the drive torques and friction over the tick and advance the physics by it."""
        self._drive[:] = u_out
        self._ctrl[:] = self._drive
        self._qfrc[:] = friction
        self._advance()

    def _advance(self) -> None:
        """The tick's physics, with the drive torques (`_drive`, `_ctrl`) and friction in place."""
        contact = self.contact
        if contact.wrench_on:
            contact.apply_wrench()
        self.plant.step()
        self._read_sensor()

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

    def _read_sensor(self) -> None:
        np.add(self._drive, self._offset, out=self._tau_raw)
        if self._noisy:
            self._tau_raw += self._rng.normal(0.0, 1.0, N_JOINTS) * self._noise_std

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
        return self._drive.copy()

    @property
    def integral(self) -> Vec6:
        return np.array(self._integral)

    @property
    def watchdog_trips(self) -> int:
        """Times a joint's command went stale and the watchdog braked it."""
        return int(self.watchdog_trips_per_joint.sum())

    def add_hook(self, fn: Hook) -> None:
        """Call `fn(arm)` at the start of every step (world scripts, the simulated operator)."""
        self._hooks.append(fn)

    def remove_hook(self, fn: Hook) -> None:
        if fn in self._hooks:
            self._hooks.remove(fn)
