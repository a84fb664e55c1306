"""The mopping world of the paper's experiment, built in the simulator, and the signals it reports.

The slave holds a mop over a desk (pad compliant like a sponge), the master has no tool, and a simulated operator
acts on the master. In the package only a Rig (`tasks.rig`) builds and releases this world; tests may build it
directly. The control code still reaches the arms only through the transport (`kinova-sim` channels).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from kinova_bcil.config import MOP_LENGTH
from kinova_bcil.drivers.sim import registry
from kinova_bcil.drivers.sim.arm import SimArm
from kinova_bcil.drivers.sim.config import SimConfig
from kinova_bcil.tasks.operator import OperatorConfig, SimulatedOperator

MOP_RANGE = (0.46, 0.55)  # m, grasp point to pad, as the task asks
# Physics step of the simulated arms at any control period: the 1 ms default's two substeps, two per tick of the
# actuators' own 1 kHz loop when the host runs at 4 ms (RS-485) or 10 ms (API).
PHYSICS_STEP = 0.0005  # s


def sim_timing(control_period: float) -> dict[str, Any]:
    """SimConfig fields that make a simulated arm advance `control_period` (s) a step, in PHYSICS_STEP substeps."""
    return {"control_period": control_period, "substeps": max(2, round(control_period / PHYSICS_STEP))}


@dataclass
class MoppingWorld:
    master: SimArm | None
    slave: SimArm
    operator: SimulatedOperator | None
    master_channel: str
    slave_channel: str
    length_changes: list[tuple[float, float]] = field(default_factory=list)  # (t, L) applied during the run

    def extras(self) -> dict[str, float]:
        """Ground-truth task signals for the recorder: the desk's force on the pad, and where the pad is."""
        f = self.slave.contact_force()
        p = self.slave.pad_position()
        out = {
            "pad_force": float(f[2]),
            "pad_force_tangential": float(np.hypot(f[0], f[1])),
            "pad_x": float(p[0]),
            "pad_y": float(p[1]),
            "pad_z": float(p[2]),
            "mop_length": float(self.slave.mop_length),
        }
        if self.operator is not None:
            hf = self.operator.last_force
            out["hand_fx"], out["hand_fy"], out["hand_fz"] = float(hf[0]), float(hf[1]), float(hf[2])
        return out

    def pad_force(self) -> dict[str, float]:
        """Only the desk's normal force on the pad (N): what a live run's monitor and status line use, without the
        rest of extras()'s signals (a fifth of a lock-step cycle)."""
        return {"pad_force": float(self.slave.contact_force()[2])}

    def schedule_length_change(self, t: float, length: float, ramp: float = 3.0) -> None:
        """Change the mop's length from loop time t (s) to `length` (m) over `ramp` seconds, as in the paper's last
        experiment. The handle telescopes in 10 ms steps: an instant 5 cm jump would put the pad inside the desk,
        which no real mop does."""
        state: dict[str, float] = {}
        step_every = 10  # control periods between length steps

        def hook(arm: SimArm) -> None:
            if state.get("done") or arm.time < t:
                return
            if "from" not in state:
                state["from"] = arm.mop_length
                state["k"] = 0
            state["k"] += 1
            if (state["k"] - 1) % step_every:
                return
            a = min(1.0, (arm.time - t) / ramp) if ramp > 0 else 1.0
            arm.set_mop_length(state["from"] + a * (length - state["from"]))
            if a >= 1.0:
                state["done"] = 1.0
                self.length_changes.append((arm.time, length))

        self.slave.add_hook(hook)

    def push_slave(self, std: float, time_constant: float, seed: int, every: int = 5) -> None:
        """Push the slave's grasp point with a slowly varying random force for the rest of the run: on each axis of
        the world frame an Ornstein-Uhlenbeck process of standard deviation `std` (N) and correlation time
        `time_constant` (s), updated every `every` control periods and held in between.

        This is noise injected into the demonstrations (DART, Laskey et al. 2017). Played back, a policy drifts off
        the demonstrated motion, and a demonstration in which nothing ever pushes the slave off it shows no way
        back; with the push the operator, holding the master, pulls both arms back through the coupling, and the
        network learns that correction. In play nothing pushes."""
        if std < 0 or time_constant <= 0 or every < 1:
            raise ValueError("push_slave needs std >= 0 (N), time_constant > 0 (s) and every >= 1")
        rng = np.random.default_rng(seed)
        f = np.zeros(3)
        count = [0]
        dt = every * self.slave.period
        # the exact discretisation would be exp(-dt/tc); at dt/tc = 0.005 the first-order step is within 1e-5
        decay, kick = dt / time_constant, std * np.sqrt(2.0 * dt / time_constant)

        def hook(arm: SimArm) -> None:
            count[0] += 1
            if (count[0] - 1) % every:
                return
            f[:] = f - f * decay + kick * rng.standard_normal(3)
            arm.set_external_force(f)

        self.slave.add_hook(hook)

    def release(self) -> None:
        registry.release(self.slave_channel)
        if self.master is not None:
            registry.release(self.master_channel)


def check_change_time(t: float, duration: float) -> None:
    """ValueError unless a length change at loop time t (s) starts before the run of `duration` s ends: one set at
    or after the end never happens, and the run would still be reported as one with a change."""
    if not t < duration:
        raise ValueError(f"the length change at t = {t:g} s starts at or after the run's end at {duration:g} s, "
                         "so it would never happen")


def build_world(
    mop_length: float = MOP_LENGTH,
    operator: OperatorConfig | None = None,
    with_master: bool = True,
    sim: dict[str, Any] | None = None,
    master_channel: str = "master",
    slave_channel: str = "slave",
    control_period: float | None = None,
) -> MoppingWorld:
    """Create the simulated slave (with mop) and, for teleoperation, the master with its operator.

    :param control_period: the loop's period (s), which each simulated step then lasts (None: SimConfig's 1 ms)"""
    overrides = ({} if control_period is None else sim_timing(control_period)) | dict(sim or {})
    slave = registry.create(slave_channel, SimConfig(tool="mop", mop_length=mop_length, **overrides))
    master: SimArm | None = None
    op: SimulatedOperator | None = None
    if with_master:
        master = registry.create(master_channel, SimConfig(tool="none", **overrides))
        if operator is not None:
            # the operator sees the slave's scene: where the desk top is and how long the mop is
            scfg = slave.cfg
            op = attach_operator(master, operator, desk_top=scfg.desk_height, mop_length=mop_length, slave=slave)
    return MoppingWorld(master, slave, op, master_channel, slave_channel)


def attach_operator(
    master: SimArm,
    cfg: OperatorConfig,
    desk_top: float | None = None,
    mop_length: float | None = None,
    slave: SimArm | None = None,
) -> SimulatedOperator:
    """Hook a simulated operator onto the master. What it sees of the slave's scene: desk_top and mop_length (m),
    from which it picks its posture (see `OperatorConfig.posture_clearance`), and, with `slave`, whether the pad
    is on the desk."""
    # The hand's wrench is recomputed every update_period and held in between: the master only moves through
    # the slow force channel, so a 5 ms hold changes nothing it feels, and the hook is a large part of a cycle.
    every = max(1, round(cfg.update_period / master.period))
    op = SimulatedOperator(
        cfg, master.ee_position(), master.ee_rotation(), master.period * every, desk_top=desk_top,
        mop_length=mop_length,
    )
    count = [0]

    def hook(arm: SimArm) -> None:
        count[0] += 1
        if (count[0] - 1) % every:
            return
        seen = None if slave is None else slave.in_contact()
        vel, omega = arm.ee_twist()
        f, torque = op.wrench(arm.time, arm.ee_position(), vel, arm.ee_rotation(), omega, seen)
        arm.set_external_wrench(f, torque)

    master.add_hook(hook)
    return op


def demo_operators(
    n: int,
    seed: int = 0,
    base: OperatorConfig | None = None,
    clearance: tuple[float, float] | None = None,
) -> list[OperatorConfig]:
    """Operator settings for n demonstrations: stroke length, period and pressing force vary with the seed.

    clearance (m, lowest and highest): where the operator ends its reach, the pad this far above the desk, drawn
    per demonstration (None: base.posture_clearance for all). A person does not judge the gap under a mop to the
    millimetre; stopping short and pressing down until the desk is felt is what the network must learn to do in
    play, where nothing tells it the mop's length before the pad touches.
    """
    rng = np.random.default_rng(seed)
    # a stream of its own, so the other variations stay those drawn without it
    gap = np.random.default_rng((seed, 1))
    b = base or OperatorConfig()
    out = []
    for i in range(n):
        update: dict[str, float | int] = {
            "stroke_length": float(b.stroke_length * rng.uniform(0.85, 1.15)),
            "stroke_period": float(b.stroke_period * rng.uniform(0.9, 1.1)),
            "press_force": float(b.press_force * rng.uniform(0.85, 1.15)),
            "seed": int(seed * 1000 + i),
        }
        if clearance is not None:
            update["posture_clearance"] = float(gap.uniform(clearance[0], clearance[1]))
        out.append(b.model_copy(update=update))
    return out


def spread_lengths(n: int, lo: float = MOP_RANGE[0], hi: float = MOP_RANGE[1]) -> list[float]:
    return [float(x) for x in (np.linspace(lo, hi, n) if n > 1 else [0.5 * (lo + hi)])]
