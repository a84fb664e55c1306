"""The paper's experiment: the slave mops on its own (network or motion-copying replay), and what it measures.

A run builds the slave's simulated world (mop length, optional length change), drives it with `run_play`, keeps a
trace of what matters for the metrics and the figures, and can record the run in the episode schema.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import numpy.typing as npt

from kinova_bcil.config import TransportConfig
from kinova_bcil.errors import ConfigError
from kinova_bcil.recording.writer import RecordingFile
from kinova_bcil.runtime.loop import Listener, RunResult
from kinova_bcil.tasks.cycles import Predictor
from kinova_bcil.tasks.metrics import MoppingMetrics, StrokeMetrics, mopping_metrics, stroke_metrics
from kinova_bcil.tasks.mopping import build_world, check_change_time
from kinova_bcil.tasks.operator import OperatorConfig
from kinova_bcil.tasks.record import episode_attrs
from kinova_bcil.tasks.session import ControlSetup, host_gravity, run_play
from kinova_bcil.tasks.video import VideoSpec, recording_video, window_phase
from kinova_bcil.types import CycleSample

if TYPE_CHECKING:
    from kinova_bcil.tasks.spec import TaskSpec

Arr = npt.NDArray[np.float64]
# the world's signals a recorded play run keeps (the slave's world has no operator, so no hand force)
PLAY_EXTRAS = ("mop_length", "pad_force", "pad_force_tangential", "pad_x", "pad_y", "pad_z")


class Trace:
    """Preallocated per-cycle arrays of the signals the metrics and figures use."""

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


def stroke_window(op: OperatorConfig | None = None) -> tuple[float, float]:
    """The demonstrator's stroke phase in its script (s); the window a run is judged in is the task spec's."""
    o = op or OperatorConfig()
    return o.strokes_start, o.strokes_start + o.n_strokes * o.stroke_period


def play_run(
    setup: ControlSetup,
    mop_length: float,
    duration: float,
    predictor: Predictor | None = None,
    replay: tuple[Arr, Arr, Arr] | None = None,
    change: tuple[float, ...] | None = None,
    slave: TransportConfig | None = None,
    realtime: bool = False,
    listeners: Sequence[Listener] = (),
    label: str = "",
    window: tuple[float, float] | None = None,
    simulated: bool = True,
    blend_in: float = 1.0,
    video: VideoSpec | None = None,
    force_channel: bool = True,
    *,
    record: RecordingFile | None = None,
    seed: int = -1,
    notes: str = "",
    kind: str | None = None,
    task: TaskSpec | None = None,
) -> PlayReport:
    """One autonomous run on the slave; on the simulator the mopping world is built for it (and, with `video`,
    filmed). With `record`, the run is also the next episode of that file: `bcil play --record` and the demo's
    play stage both record through here.

    :param setup: the slave's controller, calibration, loop and arm limits.
    :param mop_length: the mop's handle, grasp point to pad (m).
    :param duration: run length (s of loop time).
    :param predictor: the policy that predicts the master's response; or give `replay` instead.
    :param replay: a recorded master response (theta rad, dtheta rad/s, tau Nm, each (N, 6)) played open loop.
    :param change: (t s, length m[, ramp s]): the simulated handle changes length during the run.
    :param slave: the slave's transport; default the simulated slave.
    :param realtime: pace to the wall clock; False steps the simulator as fast as it goes.
    :param listeners: called with each cycle's sample (after the trace and the episode's recorder).
    :param label: the run's name, also the recorded episode's `operator` attribute.
    :param window: (start s, end s) where the task metrics are taken; default the task spec's stroke window.
    :param simulated: build the mopping world (False: real arms).
    :param blend_in: s over which the target moves from the slave's own response to the prediction.
    :param video: film the simulated slave (None: no video).
    :param force_channel: False drops the law's force term (position form, for a predictor of the slave's own
        response: the conventional-IL baseline).
    :param record: the open episode file to record the run into, or None.
    :param seed: the recorded episode's `seed` attribute (-1: none).
    :param notes: the recorded episode's `notes` attribute.
    :param kind: the recorded episode's `kind` attribute; None keeps the writer's default.
    :param task: the task spec whose stroke detection and force limits the metrics take (None: the default).
    :returns: the run's PlayReport (result, task metrics, trace).
    :raises ConfigError: a change that starts at or after the run's end.
    :raises RecordingError: the episode could not be begun or finished; the run's own errors pass through, and
        the episode then ends incomplete.
    """
    from kinova_bcil.tasks.spec import load_task

    spec = task or load_task()
    window = window or spec.stroke_window
    if change is not None:
        try:
            check_change_time(change[0], duration)
        except ValueError as e:
            raise ConfigError(f"{label or 'play'}: {e}") from None
    ep = None
    if record is not None:
        attrs = episode_attrs(setup, mop_length, label, seed, duration)
        attrs["notes"] = notes
        if kind is not None:
            attrs["kind"] = kind
        ep = record.begin_episode(attrs, extras=list(PLAY_EXTRAS))
        listeners = [ep, *listeners]
    tcfg = slave or TransportConfig(channel="slave")
    result: RunResult | None = None
    try:
        world = (build_world(mop_length, with_master=False, slave_channel=tcfg.channel,
                             control_period=setup.loop.control_period) if simulated else None)
        if world is not None and change is not None:
            world.schedule_length_change(*change)
        trace = Trace(round(duration / setup.loop.control_period) + 1)
        try:
            play_setup = replace(setup, gravity=host_gravity(tcfg.channel, mop_length, calibration=setup.calibration))
            phase = window_phase(window)
            with recording_video(video, world.slave if world else None, phase, label, realtime) as vid:
                result = run_play(
                    tcfg, play_setup, duration, predictor=predictor, replay=replay, realtime=realtime,
                    listeners=[trace, *listeners, *([vid] if vid else [])], extras=world.extras if world else None,
                    blend_in=blend_in, force_channel=force_channel,
                )
        finally:
            if world is not None:
                world.release()
    finally:
        if ep is not None:
            ep.end(completed=bool(result and result.completed))
    tr = trace.trimmed()
    m = mopping_metrics(tr.t, tr.pad_force, tr.pad_xy, window, contact_force=spec.contact_force,
                        safe_force=spec.safe_force)
    strokes = stroke_metrics(tr.t, tr.pad_force, tr.pad_xy, window, hysteresis=spec.stroke_hysteresis,
                             contact_force=spec.contact_force, smooth=spec.stroke_smoothing)
    clipped = int(getattr(predictor, "out_of_range_count", 0))
    return PlayReport(label, mop_length, change, result, m, tr, result.refused_predictions, clipped, strokes,
                      video.path if video else None)


def replay_arrays(path: Path | str, episode: int) -> tuple[Arr, Arr, Arr, float]:
    """The recorded master response (theta, dtheta, tau) of one episode, and its mop length."""
    from kinova_bcil.errors import LearningError, RecordingError
    from kinova_bcil.recording.admit import arm_features
    from kinova_bcil.recording.reader import read_episodes

    eps = read_episodes(path, include_incomplete=True)
    if not 0 <= episode < len(eps):
        raise RecordingError(f"{path}: no episode {episode} (the file has {len(eps)})")
    ep = eps[episode]
    try:  # the check every data set's episodes pass: a NaN torque would otherwise stop the arm mid-run
        arm_features(ep.master, f"episode {ep.name} master")
    except LearningError as e:
        raise RecordingError(f"{path}: {e}; refused for replay") from None
    check_motion(str(path), ep.name, ep.master.theta, ep.control_period, ep.attrs.get("arm"))
    return ep.master.theta, ep.master.dtheta, ep.master.tau, float(ep.mop_length)


# a recorded step may exceed the speed limit by this factor (a stale cycle's catch-up, measurement noise), no more
REPLAY_STEP_FACTOR = 2.0


def check_motion(path: str, name: str, theta: Arr, period: float, arm: Any) -> None:
    """Refuse a recorded motion with a step no arm could make: a jump faster than REPLAY_STEP_FACTOR times the
    speed limit (rows a failed write left as zeros, an edited file), or a non-finite angle. RecordingError."""
    from kinova_bcil.config import ArmConfig, default_arm
    from kinova_bcil.errors import RecordingError

    try:
        limits = ArmConfig.model_validate(arm).arr("velocity_limit") if isinstance(arm, dict) else None
    except Exception:  # an old or foreign file's arm record: the defaults bound it
        limits = None
    vmax = limits if limits is not None else default_arm().arr("velocity_limit")
    if theta.size == 0:
        raise RecordingError(f"{path}: episode {name} holds no samples to replay")
    if not np.isfinite(theta).all():
        raise RecordingError(f"{path}: episode {name} holds non-finite joint angles; refused for replay")
    if theta.shape[0] < 2:
        return
    speed = np.abs(np.diff(theta, axis=0)) / period
    over = speed > REPLAY_STEP_FACTOR * vmax
    if over.any():
        i, j = np.argwhere(over)[0]
        raise RecordingError(
            f"{path}: episode {name} jumps by {abs(theta[i + 1, j] - theta[i, j]):.3f} rad on joint {j} in one "
            f"sample (row {i + 1}), {speed[i, j]:.1f} rad/s against a {vmax[j]:.2f} rad/s limit: no demonstration "
            "moves like that; refused for replay"
        )


def amplitude(x: Arr) -> float:
    """Robust peak-to-peak amplitude: the 2nd to 98th percentile range."""
    if x.size == 0:
        return float("nan")
    lo, hi = np.percentile(x, [2, 98])
    return float(hi - lo)
