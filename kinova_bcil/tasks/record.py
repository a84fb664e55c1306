"""Recording demonstrations: teleoperation episodes written as HDF5, one after another, never lost.

Each episode opens the arms, runs teleoperation with the recorder as a listener, and ends the episode as completed
only when the run reached its duration. A fault or Ctrl-C ends the episode as incomplete (everything flushed so far
stays on disk) and stops the arms; earlier episodes are untouched. Each episode's attributes end with `faults`
(the runner's and both drivers' fault counters, docs/safety.md) and `end_reason`; the `stale` extra marks the
cycles the runner held.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

from kinova_bcil.config import TransportConfig
from kinova_bcil.interrupt import Terminated
from kinova_bcil.recording.writer import RecordingFile
from kinova_bcil.runtime.loop import Listener
from kinova_bcil.tasks.cycles import Predictor, ShareSchedule
from kinova_bcil.tasks.mopping import MoppingWorld, demo_operators
from kinova_bcil.tasks.operator import OperatorConfig
from kinova_bcil.tasks.rig import REAL_ARM_DURATION, Rig
from kinova_bcil.tasks.rig import EpisodeReport as EpisodeReport  # re-exported: what a recorded episode reports
from kinova_bcil.tasks.rig import episode_attrs as episode_attrs  # re-exported: an episode's attributes
from kinova_bcil.tasks.session import ControlSetup


def spread_lengths(lo: float, hi: float, n: int) -> list[float]:
    """n lengths spread evenly over lo..hi, both ends included (m); one alone is the middle; lo == hi: n times lo."""
    if n == 1:
        return [0.5 * (lo + hi)]
    return [lo + (hi - lo) * i / (n - 1) for i in range(n)]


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
            with Rig.simulated(setup, length, op, master=master, slave=slave, listeners=listeners) as rig:
                assert rig.world is not None
                attrs: dict[str, object] = {}
                if plan.slave_push is not None:
                    rig.world.push_slave(*plan.slave_push, seed=op.seed + PUSH_SEED_OFFSET)
                    attrs["slave_push"] = list(plan.slave_push)
                if plan.shared is not None:
                    attrs["policy"] = plan.shared[2]
                    if plan.shared_sha256 is not None:
                        attrs["policy_sha256"] = plan.shared_sha256
                    attrs.update(ShareSchedule.of(plan.shared[1]).attrs())
                if on_world:
                    on_world(rig.world)
                report = rig.record(rec, duration, realtime=plan.realtime, attrs=attrs,
                                    shared=None if plan.shared is None else plan.shared[:2])
            reports.append(report)
            if on_done:
                on_done(report)
    return reports


Ask = Callable[[int, int, float], str]  # (episode index, of how many, mop length m) -> "", "r" or "q"


def record_real(plan: RecordPlan, setup: ControlSetup, master: TransportConfig, slave: TransportConfig,
                ask: Ask, person: str = "operator", listeners: Sequence[Listener] = (),
                say: Callable[[str], None] = print) -> list[EpisodeReport]:
    """Record demonstrations on real arms: a person teleoperates, `ask` is asked before each episode ("" starts
    it, "r" re-records the last, "q" quits). Each episode's slave gravity model holds the mop of that episode's
    length, as teleop and play do, so recorded and played tau_s agree at a pose. Ctrl-C during an episode ends it
    early (kept, marked incomplete) and goes on to the next; SIGTERM, SIGHUP and faults end it and are raised.

    :param person: the episodes' `operator` attribute.
    :param say: where the lines between episodes go."""
    if len(plan.mop_lengths) != plan.episodes:
        raise ValueError("RecordPlan needs one mop length per episode")
    duration = plan.duration if plan.duration is not None else REAL_ARM_DURATION
    reports: list[EpisodeReport] = []
    with RecordingFile(plan.out, resume=plan.resume) as rec:
        i = 0
        while i < plan.episodes:
            key = ask(i, plan.episodes, plan.mop_lengths[i]).strip().lower()
            if key == "q":
                break
            if key == "r" and i > 0:
                i -= 1
                say("re-recording: the new episode is written after the old one, whose notes say so")
            rig = Rig.real(slave, master, setup, plan.mop_lengths[i], listeners)
            try:
                reports.append(rig.record(rec, duration, realtime=plan.realtime, operator=person, seed=-1))
            except Terminated:
                raise
            except KeyboardInterrupt:
                say("episode ended early")
            i += 1
    return reports
