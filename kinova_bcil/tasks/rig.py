"""A Rig: the arms of a run (a master and a slave, or the slave alone), simulated or real, with what they come with.

One object owns what a run of teleoperation, recording or play needs besides the controller's settings: the arms'
transports, the simulated world they stand in (none for real arms), the host's gravity model of each arm with its
tool (keyed by the Rig's own transports, so no channel can miss its model), the world's signals (`extras`) and the
listeners of every run. Task code and the CLI build a Rig and call `teleop`, `record` or `play`; only the Rig
builds the simulated world (`tasks.mopping`) and releases it (`close`, or leaving its `with` block).

    with Rig.simulated(mop_length=0.50) as rig:       # the mopping world, a simulated operator on the master
        rig.record("demos.h5", duration=30.0)          # one teleoperated episode appended to the file
    with Rig.simulated(mop_length=0.50, with_master=False) as rig:
        report = rig.play("model/", duration=74.0)      # the slave alone, the policy in the master's place
"""

from __future__ import annotations

import json
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from types import TracebackType
from typing import TYPE_CHECKING, Any

import numpy as np
import numpy.typing as npt

from kinova_bcil.config import MOP_LENGTH, CalibrationConfig, TransportConfig
from kinova_bcil.errors import ConfigError
from kinova_bcil.recording.writer import RecordingFile
from kinova_bcil.runtime.loop import Listener, Runner, RunResult
from kinova_bcil.tasks.cycles import ExtrasFn, Predictor, ShareSchedule
from kinova_bcil.tasks.metrics import (
    MoppingMetrics,
    StrokeMetrics,
    TrackingMonitor,
    mopping_metrics,
    stroke_metrics,
)
from kinova_bcil.tasks.mopping import MoppingWorld, build_world, check_change_time
from kinova_bcil.tasks.operator import OperatorConfig
from kinova_bcil.tasks.session import ControlSetup, host_gravity, run_play, run_teleop
from kinova_bcil.tasks.video import VideoSpec, recording_video, window_phase
from kinova_bcil.types import CycleSample

if TYPE_CHECKING:
    from kinova_bcil.tasks.spec import TaskSpec

Arr = npt.NDArray[np.float64]
SIM_INTERFACE = "kinova-sim"
# s: a teleoperation or episode on real arms when no length is given (no operator's script ends it)
REAL_ARM_DURATION = 60.0
# the world's signals a recorded play run keeps (the slave's world has no operator, so no hand force)
PLAY_EXTRAS = ("mop_length", "pad_force", "pad_force_tangential", "pad_x", "pad_y", "pad_z")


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


class Trace:
    """Preallocated per-cycle arrays of the signals a play run's metrics and figures use."""

    def __init__(self, n: int) -> None:
        self.n = 0
        self.t = np.zeros(n)
        self.theta_s = np.zeros((n, 6))
        self.tau_s = np.zeros((n, 6))
        self.theta_m = np.zeros((n, 6))
        self.tau_m = np.zeros((n, 6))
        self.pad_force = np.zeros(n)
        self.pad_xy = np.zeros((n, 2))
        self.mop_length = np.zeros(n)

    def __call__(self, s: CycleSample) -> None:
        i = self.n
        if i >= len(self.t):
            return
        self.t[i] = s.t
        self.theta_s[i] = s.slave.state.theta
        self.tau_s[i] = s.slave.state.tau
        self.theta_m[i] = s.master.state.theta
        self.tau_m[i] = s.master.state.tau
        e = s.extras
        self.pad_force[i] = e.get("pad_force", 0.0)
        self.pad_xy[i, 0] = e.get("pad_x", 0.0)
        self.pad_xy[i, 1] = e.get("pad_y", 0.0)
        self.mop_length[i] = e.get("mop_length", 0.0)
        self.n = i + 1

    def trimmed(self) -> Trace:
        out = Trace(0)
        for k, v in vars(self).items():
            if isinstance(v, np.ndarray):
                setattr(out, k, v[: self.n])
        out.n = self.n
        return out


@dataclass
class PlayReport:
    label: str
    mop_length: float
    change: tuple[float, ...] | None  # (t s, length m[, ramp s])
    result: RunResult
    metrics: MoppingMetrics  # over the stroke window, as the task spec measures
    trace: Trace
    refused: int = 0
    clipped: int = 0  # network steps whose input lay beyond the training range and was clipped (policy runs)
    strokes: StrokeMetrics = field(default_factory=StrokeMetrics)  # the strokes one by one
    video: Path | None = None  # the run's video, when one was asked for


def _policy(policy: Predictor | str | Path) -> Predictor:
    """A policy as a run plays it: a training folder or checkpoint is loaded on the fast backend, its recurrent
    half deferred to the next cycle (as `bcil play` and the demo do)."""
    if not isinstance(policy, str | Path):
        return policy
    from kinova_bcil.learning.policy import Policy

    return Policy.load(policy, backend="fast", deferred=True)


class Rig:
    """The arms of a run with their world, gravity models and listeners; build it with `Rig.simulated` or
    `Rig.real`, use it as a context manager (the simulated world is released on the way out).

    Runs on one Rig follow each other: a simulated world carries on from where the last run left it (a length
    change stays scheduled), so a run that must start fresh at the home pose gets a Rig of its own."""

    def __init__(self, setup: ControlSetup, slave: TransportConfig, master: TransportConfig | None = None,
                 mop_length: float = MOP_LENGTH, world: MoppingWorld | None = None,
                 listeners: Sequence[Listener] = ()) -> None:
        """Prefer `Rig.simulated` and `Rig.real`. `world`, when given, is the Rig's to release.

        :param setup: gains, calibration, loop and arm limits; its `gravity` is replaced by the Rig's models.
        :param mop_length: the slave's mop, grasp point to pad (m): the tool the slave's gravity model holds.
        :raises ConfigError: master and slave on one channel."""
        if master is not None and (master.interface, master.channel) == (slave.interface, slave.channel):
            raise ConfigError(f"master and slave are both {slave.interface} channel '{slave.channel}': "
                              "give the two arms different channels")
        self.slave = slave
        self.master = master
        self.mop_length = mop_length
        self.world = world
        self.listeners: list[Listener] = list(listeners)
        # the host's model of each arm with its tool, by the Rig's own channels: the slave's mop, the master bare
        self.gravity = host_gravity(slave.channel, mop_length, master.channel if master else None,
                                    setup.calibration)
        self.setup = replace(setup, gravity=self.gravity)  # a copy: the caller's setup is left as it was

    # ------------------------------------------------------------------------------------------------ building
    @classmethod
    def simulated(cls, setup: ControlSetup | None = None, mop_length: float = MOP_LENGTH,
                  operator: OperatorConfig | None = None, *, with_master: bool = True,
                  slave: TransportConfig | None = None, master: TransportConfig | None = None,
                  sim: dict[str, Any] | None = None, listeners: Sequence[Listener] = (),
                  calibration: CalibrationConfig | None = None) -> Rig:
        """The paper's mopping world in the simulator: the slave holds a mop of `mop_length` (m) over the desk and,
        `with_master`, a bare master moved by a simulated operator (`operator`, default OperatorConfig()).

        :param setup: default the demo's (Table II, the 1 ms loop) with `calibration` (default the paper's).
        :param slave, master: kinova-sim transports (default channels "slave" and "master"; kwargs such as
            `capture` or `faults` pass to the simulated bus).
        :param sim: SimConfig fields for both simulated arms (sensor noise, seed, ...).
        :raises ConfigError: a transport that is not the simulator's."""
        from kinova_bcil.config import paper_calibration

        setup = setup or ControlSetup.demo(calibration or paper_calibration())
        s = slave or TransportConfig(channel="slave")
        m = (master or TransportConfig(channel="master")) if with_master else None
        for role, t in (("slave", s), ("master", m)):
            if t is not None and t.interface != SIM_INTERFACE:
                raise ConfigError(f"Rig.simulated: the {role}'s interface is '{t.interface}', not "
                                  f"{SIM_INTERFACE}; use Rig.real for real arms")
        op = (operator or OperatorConfig()) if with_master else None
        if m is not None and m.channel == s.channel:
            raise ConfigError(f"master and slave are both {SIM_INTERFACE} channel '{s.channel}': "
                              "give the two arms different channels")
        world = build_world(mop_length, op, with_master=with_master, sim=sim,
                            master_channel=m.channel if m is not None else "master", slave_channel=s.channel,
                            control_period=setup.loop.control_period)
        try:
            return cls(setup, s, m, mop_length, world, listeners)
        except BaseException:
            world.release()
            raise

    @classmethod
    def real(cls, slave: TransportConfig, master: TransportConfig | None = None, setup: ControlSetup | None = None,
             mop_length: float = MOP_LENGTH, listeners: Sequence[Listener] = (),
             calibration: CalibrationConfig | None = None) -> Rig:
        """Real arms (or any transport: python-can interfaces, kinova-usb, kinova-api): no world, no task signals;
        the slave holds a mop of `mop_length` (m), which its gravity model includes.

        :param setup: default the demo's with `calibration` (default the paper's); real arms usually run the
            4 ms (RS-485) or 10 ms (API) loop, given in `setup.loop`."""
        from kinova_bcil.config import paper_calibration

        return cls(setup or ControlSetup.demo(calibration or paper_calibration()), slave, master, mop_length,
                   None, listeners)

    def close(self) -> None:
        """Release the simulated world (its channels free for the next Rig); a real Rig holds nothing between runs."""
        if self.world is not None:
            self.world.release()
            self.world = None

    def __enter__(self) -> Rig:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()

    # ------------------------------------------------------------------------------------------------ reading
    @property
    def operator(self) -> OperatorConfig | None:
        """The simulated operator's settings (None on real arms or without a master)."""
        op = self.world.operator if self.world is not None else None
        return op.cfg if op is not None else None

    def extras(self, full: bool = True) -> ExtrasFn | None:
        """The world's signals of each cycle: all of them (`full`: what a recording keeps) or only the pad's normal
        force (what the force guard and the status line use); None on real arms, which carry no pad sensor."""
        if self.world is None:
            return None
        return self.world.extras if full else self.world.pad_force

    def _duration(self, duration: float | None) -> float:
        if duration is not None:
            return duration
        if self.operator is None:
            raise ConfigError("give the run's duration (s): only a simulated operator has a script length")
        return self.operator.duration

    def _with_master(self, what: str) -> TransportConfig:
        if self.master is None:
            raise ConfigError(f"{what} needs a master arm: build the Rig with one")
        return self.master

    # ------------------------------------------------------------------------------------------------ runs
    def teleop(self, duration: float | None = None, *, realtime: bool = False, listeners: Sequence[Listener] = (),
               shared: tuple[Predictor, float | ShareSchedule] | None = None,
               on_runner: Callable[[Runner], None] | None = None, full_extras: bool = False) -> RunResult:
        """Teleoperate the slave from the master for `duration` s (default the simulated operator's script).

        :param shared: (policy, share): DAgger's mixed reference (`session.run_teleop`).
        :param full_extras: every world signal in each sample (default only the pad force: a cheaper cycle).
        :raises SafetyError: a bound was crossed (the arms are stopped first)."""
        master = self._with_master("teleoperation")
        return run_teleop(master, self.slave, self.setup, self._duration(duration), realtime,
                          [*listeners, *self.listeners], extras=self.extras(full_extras), on_runner=on_runner,
                          shared=shared)

    def record(self, out: RecordingFile | str | Path, duration: float | None = None, *,
               realtime: bool = False, listeners: Sequence[Listener] = (), operator: dict[str, Any] | str = "",
               seed: int | None = None, attrs: dict[str, Any] | None = None,
               shared: tuple[Predictor, float | ShareSchedule] | None = None) -> EpisodeReport:
        """Record one teleoperated episode into `out` (an open RecordingFile, or a path appended to).

        The episode ends completed only when the run reached its duration; a fault, Ctrl-C or SIGTERM ends it
        incomplete (what was flushed stays on disk), with the run's fault counters and end reason, and is raised.

        :param operator: the episode's `operator` attribute (default the simulated operator's settings, or
            "operator" on real arms); `seed` its `seed` (default the simulated operator's, or -1).
        :param attrs: more episode attributes (they win over the ones made here)."""
        master = self._with_master("recording")
        if not isinstance(out, RecordingFile):
            with RecordingFile(out, resume=True) as rec:
                return self.record(rec, duration, realtime=realtime, listeners=listeners, operator=operator,
                                   seed=seed, attrs=attrs, shared=shared)
        run_for = self._duration(duration)
        op = self.operator
        who: dict[str, Any] | str = operator or (op.model_dump(mode="json") if op is not None else "operator")
        ep_seed = seed if seed is not None else (op.seed if op is not None else -1)
        a = {**episode_attrs(self.setup, self.mop_length, who, ep_seed, run_for), **(attrs or {})}
        extras = self.extras(True)
        monitor = TrackingMonitor()
        ep = out.begin_episode(a, extras=None if extras is None else [*sorted(extras()), "stale"])
        result: RunResult | None = None
        holder: list[Runner] = []
        end_reason = "interrupted"
        try:
            result = run_teleop(master, self.slave, self.setup, run_for, realtime,
                                [ep, monitor, *listeners, *self.listeners], extras=extras,
                                on_runner=holder.append, shared=shared)
            end_reason = result.reason
        except BaseException as exc:
            end_reason = f"{type(exc).__name__}: {exc}"
            raise
        finally:
            # an exception (fault, Ctrl-C) ends the episode as incomplete; its flushed part stays on disk
            faults = holder[0].fault_counts() if holder else {}
            stats = ep.end(completed=bool(result and result.completed),
                           attrs={"faults": faults, "end_reason": end_reason})
        return EpisodeReport(
            ep.name, self.mop_length, result.completed, result.reason, stats.samples_recorded, result.stats,
            {k: float(v) for k, v in stats.as_dict().items()}, float(monitor.rms_error().max()),
            monitor.contact / max(monitor.n, 1), result.faults,
        )

    def play(
        self,
        policy: Predictor | str | Path | None = None,
        duration: float | None = None,
        *,
        replay: tuple[Arr, Arr, Arr] | None = None,
        change: tuple[float, ...] | None = None,
        realtime: bool = False,
        listeners: Sequence[Listener] = (),
        label: str = "",
        window: tuple[float, float] | None = None,
        blend_in: float = 1.0,
        video: VideoSpec | None = None,
        force_channel: bool = True,
        record: RecordingFile | None = None,
        seed: int = -1,
        notes: str = "",
        kind: str | None = None,
        task: TaskSpec | None = None,
    ) -> PlayReport:
        """One autonomous run on the slave: `policy` (a Predictor, or a training folder or checkpoint to load)
        predicts the master's response, or `replay` plays a recorded one open loop (the motion-copying baseline).

        :param duration: run length (s of loop time); default the task spec's play_duration.
        :param change: (t s, length m[, ramp s]): the simulated handle changes length during the run.
        :param window: (start s, end s) where the task metrics are taken; default the task spec's stroke window.
        :param blend_in: s over which the target moves from the slave's own response to the prediction.
        :param video: film the simulated slave (None: no video).
        :param force_channel: False drops the law's force term (the conventional-IL baseline's position form).
        :param record: the open episode file to record the run into; `seed`, `notes` and `kind` are its attributes,
            `label` its `operator`.
        :param task: the task spec whose stroke detection and force limits the metrics take (None: the default).
        :raises ConfigError: neither or both of policy and replay, or a change at or after the run's end.
        :raises RecordingError: the episode could not be begun or finished; the run's own errors pass through, and
            the episode then ends incomplete."""
        from kinova_bcil.tasks.spec import load_task

        if (policy is None) == (replay is None):
            raise ConfigError(f"{label or 'play'}: give a policy to play, or a recorded response to replay")
        spec = task or load_task()
        window = window or spec.stroke_window
        duration = spec.play_duration if duration is None else duration
        if change is not None:
            try:
                check_change_time(change[0], duration)
            except ValueError as e:
                raise ConfigError(f"{label or 'play'}: {e}") from None
            if self.world is not None:
                self.world.schedule_length_change(*change)
        predictor = None if policy is None else _policy(policy)
        ep = None
        if record is not None:
            attrs = episode_attrs(self.setup, self.mop_length, label, seed, duration)
            attrs["notes"] = notes
            if kind is not None:
                attrs["kind"] = kind
            ep = record.begin_episode(attrs, extras=list(PLAY_EXTRAS))
            listeners = [ep, *listeners]
        result: RunResult | None = None
        trace = Trace(round(duration / self.setup.loop.control_period) + 1)
        try:
            with recording_video(video, self.world.slave if self.world else None, window_phase(window), label,
                                 realtime) as vid:
                result = run_play(
                    self.slave, self.setup, duration, predictor=predictor, replay=replay, realtime=realtime,
                    listeners=[trace, *listeners, *self.listeners, *([vid] if vid else [])],
                    extras=self.extras(True), blend_in=blend_in, force_channel=force_channel,
                )
        finally:
            if ep is not None:
                ep.end(completed=bool(result and result.completed))
        tr = trace.trimmed()
        m = mopping_metrics(tr.t, tr.pad_force, tr.pad_xy, window, contact_force=spec.contact_force,
                            safe_force=spec.safe_force)
        strokes = stroke_metrics(tr.t, tr.pad_force, tr.pad_xy, window, hysteresis=spec.stroke_hysteresis,
                                 contact_force=spec.contact_force, smooth=spec.stroke_smoothing)
        clipped = int(getattr(predictor, "out_of_range_count", 0))
        return PlayReport(label, self.mop_length, change, result, m, tr, result.refused_predictions, clipped,
                          strokes, video.path if video else None)
