"""Recording demonstrations: teleoperation episodes written as HDF5, one after another, never lost.

Each episode opens the arms, runs teleoperation with the recorder as a listener, and ends the episode as completed
only when the run reached its duration. A fault or Ctrl-C ends the episode as incomplete (everything flushed so far
stays on disk) and stops the arms; earlier episodes are untouched. Each episode's attributes end with `faults`
(the runner's and both drivers' fault counters, docs/safety.md) and `end_reason`; the `stale` extra marks the
cycles the runner held.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

from kinova_bcil.config import TransportConfig
from kinova_bcil.recording.writer import RecordingFile
from kinova_bcil.runtime.loop import Listener, Runner, RunResult
from kinova_bcil.tasks.cycles import Predictor, ShareSchedule
from kinova_bcil.tasks.metrics import TrackingMonitor
from kinova_bcil.tasks.mopping import MoppingWorld, build_world, demo_operators
from kinova_bcil.tasks.operator import OperatorConfig
from kinova_bcil.tasks.session import ControlSetup, host_gravity, run_teleop


def parse_range(spec: str) -> tuple[float, float] | None:
    """'A' -> (A, A); 'LO:HI' -> (LO, HI); None when spec is neither."""
    try:
        parts = [float(x) for x in spec.split(":")]
    except ValueError:
        return None
    if len(parts) == 1:
        return parts[0], parts[0]
    return (parts[0], parts[1]) if len(parts) == 2 else None


def parse_lengths(spec: str, n: int) -> list[float]:
    """'0.48' -> n times 0.48; '0.46:0.55' -> n values spread evenly over the range (m)."""
    r = parse_range(spec)
    if r is None:
        raise ValueError(f"mop length '{spec}' is neither a number nor a range LO:HI (m)")
    lo, hi = r
    if not (math.isfinite(lo) and math.isfinite(hi)):
        raise ValueError(f"mop length '{spec}': give finite lengths (m)")
    if lo > hi:
        raise ValueError(f"mop length '{spec}': LO must not exceed HI")
    if ":" not in spec:
        return [lo] * n
    if n == 1:
        return [0.5 * (lo + hi)]
    return [lo + (hi - lo) * i / (n - 1) for i in range(n)]


@dataclass
class EpisodeReport:
    name: str
    mop_length: float
    completed: bool
    reason: str
    samples: int
    stats: dict[str, float]
    recorder: dict[str, float]
    rms_error_max: float
    contact_share: float
    faults: dict[str, int] = field(default_factory=dict)


@dataclass
class RecordPlan:
    out: Path
    episodes: int
    mop_lengths: list[float]
    duration: float | None = None  # s; None: the operator's script length
    seed: int = 0
    resume: bool = False
    realtime: bool = False
    operator: OperatorConfig = field(default_factory=OperatorConfig)
    operators: list[OperatorConfig] | None = None  # one per episode; None: demo_operators(episodes, seed, operator)
    clearance: tuple[float, float] | None = None  # m: the reach gap drawn per episode (see demo_operators)
    # (std N, correlation time s) of a random push on the slave during each episode (MoppingWorld.push_slave)
    slave_push: tuple[float, float] | None = None
    # (policy, share, name): DAgger demonstrations, the slave following share x the policy's prediction of the
    # master (tasks.cycles.SharedCycle); name (its checkpoint) goes into each episode's `policy` attribute
    shared: tuple[Predictor, float | ShareSchedule, str] | None = None
    # sha256 of the shared policy's checkpoint file, into each episode's `policy_sha256`: which weights led it,
    # whatever the file's name (a retrained model keeps its name)
    shared_sha256: str | None = None


# the push's random stream: the episode's operator seed, offset so that it is not the operator's own (tremor) stream
PUSH_SEED_OFFSET = 7


def episode_attrs(setup: ControlSetup, mop_length: float, operator: dict[str, Any] | str, seed: int,
                  duration: float) -> dict[str, Any]:
    """An episode's attributes from its run (software_version and start_time are the writer's to set)."""
    return {
        "control_period": setup.loop.control_period,
        "mop_length": mop_length,
        "operator": json.dumps(operator) if isinstance(operator, dict) else operator,
        "seed": seed,
        "gains": setup.gains.model_dump(mode="json"),
        "calibration": setup.calibration.model_dump(mode="json"),
        "loop": setup.loop.model_dump(mode="json"),
        "arm": setup.arm.model_dump(mode="json"),
        "planned_duration": duration,
        "cmd_unit": {"velocity": "rad/s", "position": "rad", "torque": "Nm"}[setup.gains.mode],
    }


def record_simulated(
    plan: RecordPlan,
    setup: ControlSetup,
    master: TransportConfig,
    slave: TransportConfig,
    listeners: Sequence[Listener] = (),
    on_episode: Callable[[int, float], None] | None = None,
    on_done: Callable[[EpisodeReport], None] | None = None,
    on_world: Callable[[MoppingWorld], None] | None = None,
) -> list[EpisodeReport]:
    """Record `plan.episodes` demonstrations on the simulator, each with its own operator settings and seed;
    `on_world` sees each episode's world before its run (a video binds to its slave)."""
    ops = (plan.operators if plan.operators is not None
           else demo_operators(plan.episodes, plan.seed, plan.operator, plan.clearance))
    if len(ops) != plan.episodes or len(plan.mop_lengths) != plan.episodes:
        raise ValueError("RecordPlan needs one mop length and one operator per episode")
    reports: list[EpisodeReport] = []
    with RecordingFile(plan.out, resume=plan.resume) as rec:
        first = rec.episodes_before
        for i, (length, op) in enumerate(zip(plan.mop_lengths, ops, strict=True)):
            duration = plan.duration if plan.duration is not None else op.duration
            if on_episode:
                on_episode(first + i, length)
            world = build_world(length, op, master_channel=master.channel, slave_channel=slave.channel,
                                control_period=setup.loop.control_period)
            ep_setup = replace(setup, gravity=host_gravity(slave.channel, length, master.channel, setup.calibration))
            attrs = episode_attrs(setup, length, op.model_dump(mode="json"), op.seed, duration)
            if plan.slave_push is not None:
                world.push_slave(*plan.slave_push, seed=op.seed + PUSH_SEED_OFFSET)
                attrs["slave_push"] = list(plan.slave_push)
            if plan.shared is not None:
                attrs["policy"] = plan.shared[2]
                if plan.shared_sha256 is not None:
                    attrs["policy_sha256"] = plan.shared_sha256
                attrs.update(ShareSchedule.of(plan.shared[1]).attrs())
            if on_world:
                try:
                    on_world(world)
                except BaseException:
                    world.release()
                    raise
            monitor = TrackingMonitor()
            ep = rec.begin_episode(attrs, extras=[*sorted(world.extras()), "stale"])
            result: RunResult | None = None
            holder: list[Runner] = []
            end_reason = "interrupted"
            try:
                result = run_teleop(master, slave, ep_setup, duration, plan.realtime, [ep, monitor, *listeners],
                                    extras=world.extras, on_runner=holder.append,
                                    shared=None if plan.shared is None else plan.shared[:2])
                end_reason = result.reason
            except BaseException as exc:
                end_reason = f"{type(exc).__name__}: {exc}"
                raise
            finally:
                # an exception (fault, Ctrl-C) ends the episode as incomplete; its flushed part stays on disk
                faults = holder[0].fault_counts() if holder else {}
                stats = ep.end(completed=bool(result and result.completed),
                               attrs={"faults": faults, "end_reason": end_reason})
                world.release()
            report = EpisodeReport(
                ep.name, length, result.completed, result.reason, stats.samples_recorded, result.stats,
                {k: float(v) for k, v in stats.as_dict().items()}, float(monitor.rms_error().max()),
                monitor.contact / max(monitor.n, 1), result.faults,
            )
            reports.append(report)
            if on_done:
                on_done(report)
    return reports
