"""The six simulated actuators of one arm: their commands, the loop each mode runs, their drive torque and torque
sensors.

The model mirrors what the host sees on the real arm: each joint's 1 kHz loop turns the host's commands into motor
torque, saturated at the torque limit. In velocity mode (a simulator facility) and idle, a PI servo on the velocity
error plus the model's gravity torque; in position mode, a PID loop toward each joint's target; in torque mode, the
commanded torque. The torque sensor sits on the motor side: it reads the drive torque, so at rest it shows the
gravity torque plus the load.

Each mode is a small class behind one interface (`ActuatorMode`: `enter` on a switch to it, `tick` for one loop
tick); `ActuatorBank` keeps what they share and runs the active one's tick. The per-joint commands, the servo state
and the constants (`Gains`) are Python lists: the bus sets a command one joint at a time, six times a period, a list
item costs a fifth of a numpy element, and the loops run their six joints on plain floats.
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from collections.abc import Callable
from dataclasses import dataclass
from typing import ClassVar, Literal

import numpy as np
import numpy.typing as npt

from kinova_bcil.drivers.sim import native
from kinova_bcil.drivers.sim.config import SimConfig
from kinova_bcil.drivers.sim.plant import Plant
from kinova_bcil.types import N_JOINTS, Vec6

Mode = Literal["idle", "velocity", "position", "torque"]
MODES: tuple[Mode, ...] = ("idle", "velocity", "position", "torque")
# Speed below which a braking joint counts as stopped and its servo latches the angle (rad/s).
BRAKE_RELEASE = 1e-4
_ZEROS: list[float] = [0.0] * N_JOINTS
_NOT_BRAKING: list[bool] = [False] * N_JOINTS


@dataclass(frozen=True)
class Gains:
    """The actuators' constants, each derived once from the configuration, in the plain-float lists the loops read
    (the compiled position loop takes them as they are). Not to be changed in place."""

    kv: list[float]  # the velocity servo's gain, bandwidth x joint inertia (Nm s/rad); the position loop's Kd
    ki_tick: list[float]  # the servo's integral gain, servo_integral x Kv, times the tick period (Nm/rad)
    kp: list[float]  # the position loop's Kp = servo_integral x Kv (Nm/rad)
    ki_pos_tick: list[float]  # its integral gain, position_integral x Kp, times the tick period (Nm/rad)
    torque_limit: list[float]  # Nm
    velocity_limit: list[float]  # rad/s
    coulomb: list[float]  # Coulomb friction (Nm)
    inv_tick: float  # the loop's tick rate (1/s)
    inv_vc: float  # the inverse of the smooth Coulomb model's velocity scale (s/rad)

    @classmethod
    def of(cls, cfg: SimConfig) -> Gains:
        # Kp = servo_integral Kv and Kd = Kv make the position loop the velocity servo fed with the target's rate:
        # the same response wherever neither saturates (docs/safety.md, "simulated actuators").
        tick = cfg.control_period / cfg.actuator_ticks
        kv = cfg.servo_bandwidth * np.asarray(cfg.joint_inertia, dtype=np.float64)
        kp = cfg.servo_integral * kv
        return cls(kv=kv.tolist(), ki_tick=(cfg.servo_integral * kv * tick).tolist(), kp=kp.tolist(),
                   ki_pos_tick=(cfg.position_integral * kp * tick).tolist(),
                   torque_limit=cfg.arm.arr("torque_limit").tolist(),
                   velocity_limit=cfg.arm.arr("velocity_limit").tolist(), coulomb=cfg.arr("coulomb").tolist(),
                   inv_tick=1.0 / tick, inv_vc=1.0 / cfg.coulomb_velocity)


class ActuatorMode(ABC):
    """One mode of the six actuators: what a switch to it does, and one tick of their loops in it."""

    name: ClassVar[Mode]

    def __init__(self, bank: ActuatorBank) -> None:
        self._bank = bank

    def enter(self, t: float) -> None:  # noqa: B027 - most modes need nothing on a switch
        """The bank switches to this mode at time `t` (s), its velocity commands and watchdog feeds cleared."""

    @abstractmethod
    def tick(self, t: float) -> None:
        """One loop tick in the period starting at `t` (s): the drive torques into the bank's `drive` and `ctrl`
        and the friction into its `friction`, to hold over the tick's physics."""


class IdleMode(ActuatorMode):
    """The brake: the servo holds zero velocity."""

    name = "idle"

    def enter(self, t: float) -> None:
        self._bank.brake(np.ones(N_JOINTS, dtype=bool))

    def tick(self, t: float) -> None:
        self._bank.servo(_ZEROS, None)


class VelocityMode(ActuatorMode):
    """The servo follows velocity commands (a simulator facility: a Gen2 actuator has no velocity command); a joint
    whose command went stale brakes (the arm-side watchdog)."""

    name = "velocity"

    def __init__(self, bank: ActuatorBank) -> None:
        super().__init__(bank)
        self.commands: list[float] = [0.0] * N_JOINTS  # rad/s, clamped to the speed limits

    def tick(self, t: float) -> None:
        b = self._bank
        fresh, last, timeout = b.fresh, b.last_cmd, b.watchdog_timeout
        if t - min(last) > timeout:  # some joint's command may have gone stale
            stale = [f and (t - lc) > timeout for f, lc in zip(fresh, last, strict=True)]
            if any(stale):
                st = np.array(stale)
                b.watchdog_trips += st
                fresh = b.fresh = [f and not x for f, x in zip(fresh, stale, strict=True)]
                b.brake(st)
        cmd = self.commands
        b.servo(cmd if all(fresh) else [c if f else 0.0 for c, f in zip(cmd, fresh, strict=True)], None)


class PositionMode(ActuatorMode):
    """The actuators' PID position loop toward each joint's target, held when commands stop (the bus's mode, as on
    a real Gen2), with the target's rate as the derivative's reference."""

    name = "position"

    def __init__(self, bank: ActuatorBank) -> None:
        super().__init__(bank)
        self.loop = native.position_loop()  # the compiled loop, else the Python one: one interface, the same bits
        self.targets: list[float] = [0.0] * N_JOINTS  # rad; the bus holds this list and writes into it
        self.prev: list[float] = [0.0] * N_JOINTS  # the targets at the last tick, for the derivative's reference
        self.integral: list[float] = [0.0] * N_JOINTS  # Nm
        self._g = bank.g if bank.ff else None  # the gravity feedforward, or none

    def enter(self, t: float) -> None:
        self.hold()
        self._bank.last_cmd = [t] * N_JOINTS

    def hold(self) -> None:
        """Targets at the present angles: what an actuator does when its position loop takes over."""
        self.targets[:] = self._bank.q.tolist()  # in place: the bus holds the list
        self.prev = list(self.targets)
        self.integral = [0.0] * N_JOINTS

    def tick(self, t: float) -> None:
        b, k = self._bank, self._bank.gains
        self.loop(b.q, b.dq, self._g, self.targets, self.prev, self.integral, k.kp, k.kv, k.ki_pos_tick,
                  k.torque_limit, k.coulomb, k.inv_tick, k.inv_vc, b.saturations, b.drive, b.ctrl, b.friction)


class TorqueMode(ActuatorMode):
    """The drive applies the commanded torque (a joint without a fresh command runs the braking servo), and falls
    back to holding its position `torque_revert` s after the last torque command, as Gen2 actuators do."""

    name = "torque"

    def __init__(self, bank: ActuatorBank) -> None:
        super().__init__(bank)
        self.commands: list[float] = [0.0] * N_JOINTS  # Nm, clamped to the torque limits
        self.reverts = 0  # times the actuators fell back to holding position after the commands stopped

    def enter(self, t: float) -> None:
        b = self._bank
        b.position.hold()
        b.last_cmd = [t] * N_JOINTS

    def tick(self, t: float) -> None:
        b = self._bank
        if t - min(b.last_cmd) > b.torque_revert:
            # the actuators leave torque mode when its commands stop, and hold where they are
            self.reverts += 1
            b.activate(b.position)
            b.position.hold()
            b.position.tick(t)
            return
        b.servo(_ZEROS, self.commands)


class ActuatorBank:
    """The six actuators on one arm's plant: the state their modes share, the commands, the active mode's tick,
    the drive torque and the torque sensors."""

    def __init__(self, cfg: SimConfig, plant: Plant) -> None:
        # Fewer than 30 attributes (27): CPython 3.11 keeps an object's attribute reads fast up to 29, and the
        # loops read these every tick.
        self.gains = Gains.of(cfg)
        # the plant's views: the angles and speeds the loops read, the gravity torque, the torques they write
        self.q, self.dq, self.g = plant.qpos, plant.qvel, plant.gravity
        self.ctrl, self.friction = plant.ctrl, plant.friction
        self.ff = 1.0 if cfg.gravity_feedforward else 0.0  # the servo adds the model's gravity torque (or not)
        self.watchdog_timeout = cfg.watchdog_timeout  # s without a command after which a joint brakes
        self.torque_revert = cfg.torque_revert  # s
        self.last_cmd: list[float] = [0.0] * N_JOINTS  # when each joint's last command came (s)
        self.fresh: list[bool] = [False] * N_JOINTS  # each joint has a live command
        self.braking: list[bool] = [False] * N_JOINTS
        self.integral: list[float] = [0.0] * N_JOINTS  # the velocity servo's (Nm)
        self.drive: Vec6 = np.zeros(N_JOINTS)  # the drive torque of the last tick, or the period's mean (Nm)
        self._drive_sum = np.zeros(N_JOINTS)
        self.saturations = np.zeros(N_JOINTS, dtype=np.int64)  # ticks each joint's loop hit its torque limit
        self.watchdog_trips = np.zeros(N_JOINTS, dtype=np.int64)  # times each joint's command went stale
        # the torque sensors
        self.tau_raw: Vec6 = np.zeros(N_JOINTS)  # the reading (Nm): drive torque + noise + offset
        self._offset = cfg.arr("sensor_offset")
        noise = cfg.arr("sensor_noise")
        self._noise_std = noise if np.any(noise > 0) else None  # Nm, or none
        self._rng = np.random.default_rng(cfg.seed)
        self.idle, self.velocity = IdleMode(self), VelocityMode(self)
        self.position, self.torque = PositionMode(self), TorqueMode(self)
        self.mode: Mode = "idle"  # an attribute, not a property: the bus reads it six times a period
        self.tick: Callable[[float], None] = self.idle.tick  # the active mode's tick (see ActuatorMode.tick)

    def activate(self, mode: ActuatorMode) -> None:
        """Make `mode` the one that ticks (what else a switch does is `set_mode`'s)."""
        self.mode = mode.name
        self.tick = mode.tick

    def set_mode(self, mode: str, t: float) -> None:
        """Switch to `mode` at time `t` (s): the velocity commands and the watchdog's feeds are cleared, then the
        mode's own `enter`; the same mode again changes nothing."""
        if mode not in MODES:
            raise ValueError(f"mode must be one of {MODES}, got {mode!r}")
        new: ActuatorMode = getattr(self, mode)  # each mode is the attribute of its name
        if mode != self.mode:
            self.velocity.commands = [0.0] * N_JOINTS
            self.fresh = [False] * N_JOINTS
            new.enter(t)
        self.activate(new)

    def reset(self) -> None:
        """At rest where the plant is now: servo state and velocity commands cleared, the targets here, the drive
        torque the gravity feedforward."""
        self.integral = [0.0] * N_JOINTS
        self.velocity.commands = [0.0] * N_JOINTS
        self.fresh = [False] * N_JOINTS
        self.braking = [False] * N_JOINTS
        self.position.hold()
        self.drive[:] = self.ff * self.g
        self.read_sensor()

    # --- commands ------------------------------------------------------------------------------------
    def set_velocity_command(self, joint: int, dtheta_cmd: float, t: float) -> None:
        """Velocity command for one joint (rad/s) at time `t` (s), clamped to its speed limit; feeds the watchdog."""
        if not 0 <= joint < N_JOINTS:
            raise IndexError(f"joint {joint} out of range 0..5")
        v = float(dtheta_cmd)
        if v != v:  # NaN
            v = 0.0
        lim = self.gains.velocity_limit[joint]
        self.velocity.commands[joint] = lim if v > lim else (-lim if v < -lim else v)
        self.last_cmd[joint] = t
        self.fresh[joint] = True
        if self.mode == "velocity":
            self.braking[joint] = False

    def set_velocity_commands(self, dtheta_cmd: npt.ArrayLike, scale: float, t: float) -> None:
        """All six velocity commands at once (rad/s, times `scale`), each joint's as set_velocity_command takes it."""
        if not (type(dtheta_cmd) is list or type(dtheta_cmd) is tuple) or len(dtheta_cmd) != N_JOINTS:
            arr = np.asarray(dtheta_cmd, dtype=np.float64)
            for i in range(N_JOINTS):
                self.set_velocity_command(i, float(arr[i]) * scale, t)
            return
        # set_velocity_command's body for the six joints in one call: the group command lands here every period
        lims, cmd, last, fresh = self.gains.velocity_limit, self.velocity.commands, self.last_cmd, self.fresh
        for j in range(N_JOINTS):
            v = float(dtheta_cmd[j] * scale)
            if v != v:  # NaN
                v = 0.0
            lim = lims[j]
            cmd[j] = lim if v > lim else (-lim if v < -lim else v)
            last[j] = t
            fresh[j] = True
        if self.mode == "velocity":
            self.braking[:] = _NOT_BRAKING

    def set_position_command(self, joint: int, theta_cmd: float, t: float) -> None:
        """Position target for one joint (rad) at time `t` (s); a NaN holds the present angle."""
        if not 0 <= joint < N_JOINTS:
            raise IndexError(f"joint {joint} out of range 0..5")
        v = float(theta_cmd)
        self.position.targets[joint] = float(self.q[joint]) if v != v else v
        self._feed(joint, t)

    def set_torque_command(self, joint: int, tau_cmd: float, t: float) -> None:
        """Motor torque command for one joint (Nm) at time `t` (s), clamped to the limit; feeds the watchdog."""
        if not 0 <= joint < N_JOINTS:
            raise IndexError(f"joint {joint} out of range 0..5")
        v = 0.0 if math.isnan(float(tau_cmd)) else float(tau_cmd)
        lim = self.gains.torque_limit[joint]
        self.torque.commands[joint] = min(max(v, -lim), lim)
        self._feed(joint, t)

    def _feed(self, joint: int, t: float) -> None:
        self.last_cmd[joint] = t
        self.fresh[joint] = True
        if self.mode != "idle":
            self.braking[joint] = False

    # --- the loops -----------------------------------------------------------------------------------
    def brake(self, joints: npt.NDArray[np.bool_]) -> None:
        """Brake `joints` (a (6,) mask)."""
        # Braking re-anchors the servo where the joint stops, as a position-based actuator latches its angle on
        # a stop: the integral (the position error it had built, i.e. the friction or contact load it was
        # holding while moving) is dropped, so the joint stops at the proportional rate instead of unwinding
        # the integral slowly. Gravity stays held by the feedforward.
        # Until the joint has come to rest the integral stays frozen, or it would pull the joint back to where the
        # brake engaged.
        # A joint already at rest keeps its integral: it is holding a load, and dropping it would let it sag.
        moving = joints & (np.abs(self.dq) > 0.01)
        if self.ff:
            self.integral = [0.0 if m else i for i, m in zip(self.integral, moving.tolist(), strict=True)]
        self.braking = (np.array(self.braking) | moving).tolist()

    def servo(self, cmd: list[float], torque: list[float] | None) -> None:
        """One tick of the six velocity servos toward `cmd` (rad/s): PI on the velocity error plus the gravity
        feedforward, saturated at the torque limit; with `torque`, a joint with a fresh command applies it
        instead (torque mode), its servo's integral held. Braking joints latch once they stop."""
        # The servo runs on plain floats, joint by joint: on (6,) arrays each numpy call costs about as much as
        # the whole arithmetic of one joint.
        dq = self.dq.tolist()
        g = self.g.tolist() if self.ff else _ZEROS
        integ, fresh, braking = self.integral, self.fresh, self.braking
        any_braking = True in braking
        k = self.gains
        kv, kit, tl, fc, inv_vc, tanh = k.kv, k.ki_tick, k.torque_limit, k.coulomb, k.inv_vc, math.tanh
        saturations = self.saturations
        u_out = [0.0] * N_JOINTS
        friction = [0.0] * N_JOINTS
        for j in range(N_JOINTS):
            q = dq[j]
            e = cmd[j] - q
            u = kv[j] * e + integ[j] + g[j]
            lim = tl[j]
            if u > lim or u < -lim:
                saturations[j] += 1
                # Conditional integration: a saturated joint stops winding up in the direction it saturates.
                if (e > 0.0) == (u > 0.0):
                    e = 0.0
                u = lim if u > 0.0 else -lim
            if any_braking and braking[j]:
                if abs(q) > BRAKE_RELEASE:
                    e = 0.0
                else:
                    braking[j] = False
            if torque is not None and fresh[j]:
                # a torque-controlled joint applies its command; a stale one falls back to the braking servo
                u = torque[j]
                e = 0.0
            i = integ[j] + kit[j] * e
            integ[j] = lim if i > lim else (-lim if i < -lim else i)
            u_out[j] = u
            # smooth Coulomb friction against motion, held over the tick like the servo torque
            friction[j] = -fc[j] * tanh(q * inv_vc)
        self.drive[:] = u_out
        self.ctrl[:] = self.drive
        self.friction[:] = friction

    def run_ticks(self, t: float, ticks: int, physics: Callable[[], None]) -> None:
        """A control period of `ticks` loop ticks, `physics` after each, as a Gen2 runs its 1 kHz loop between the
        host's commands. The position loop's derivative reference is the target's rate over the period (its change
        since the last period's), held for every tick: taken between ticks, a held target's change would be one
        kick `ticks` times larger. The torque reported is the drive torque's mean over the period's ticks (see
        docs/actuators.md)."""
        pos = self.position
        # the lists as they are now: a revert to position mode during the period starts a new `prev`, and the
        # derivative's reference is then the held target itself
        pcs, prev = pos.targets, pos.prev
        lead = [(pc - p) / ticks for pc, p in zip(pcs, prev, strict=True)]  # rate x tick period
        mean = self._drive_sum
        mean[:] = 0.0
        for _ in range(ticks):
            prev[:] = [pc - d for pc, d in zip(pcs, lead, strict=True)]
            self.tick(t)
            physics()
            self.read_sensor()
            mean += self.drive
        np.multiply(mean, 1.0 / ticks, out=self.drive)
        self.read_sensor()

    def read_sensor(self) -> None:
        """The torque sensors' reading of the drive torque now, with their offset and noise."""
        np.add(self.drive, self._offset, out=self.tau_raw)
        if self._noise_std is not None:
            self.tau_raw += self._rng.normal(0.0, 1.0, N_JOINTS) * self._noise_std
