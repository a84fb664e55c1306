"""The paper's experiment: the slave mops on its own (network or motion-copying replay), and what it measures.

A run builds the slave's simulated world (mop length, optional length change), drives it with `run_play`, keeps a
trace of what matters for the metrics and the figures, and can record the run in the episode schema.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from kinova_bcil.config import TransportConfig
from kinova_bcil.runtime.loop import Listener, Runner, RunResult
from kinova_bcil.tasks.cycles import Predictor
from kinova_bcil.tasks.metrics import MoppingMetrics, mopping_metrics
from kinova_bcil.tasks.mopping import build_world
from kinova_bcil.tasks.operator import OperatorConfig
from kinova_bcil.tasks.session import ControlSetup, host_gravity, run_play
from kinova_bcil.tasks.video import VideoSpec, recording_video, window_phase
from kinova_bcil.types import CycleSample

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
    metrics: MoppingMetrics
    trace: Trace
    refused: int = 0
    clipped: int = 0  # network steps whose input lay beyond the training range and was clipped (policy runs)
    video: Path | None = None  # the run's video, when one was asked for


def stroke_window(op: OperatorConfig | None = None) -> tuple[float, float]:
    """The demonstrations' stroke phase (s): where the metrics are taken, in play as in teleoperation."""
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
) -> PlayReport:
    """One autonomous run on the slave; on the simulator the mopping world is built for it (and, with `video`,
    filmed)."""
    tcfg = slave or TransportConfig(channel="slave")
    world = (build_world(mop_length, with_master=False, slave_channel=tcfg.channel,
                         control_period=setup.loop.control_period) if simulated else None)
    if world is not None and change is not None:
        world.schedule_length_change(*change)
    trace = Trace(round(duration / setup.loop.control_period) + 1)
    holder: dict[str, Any] = {}

    def keep(r: Runner) -> None:
        holder["runner"] = r

    try:
        play_setup = replace(setup, gravity=host_gravity(tcfg.channel, mop_length))
        phase = window_phase(window or stroke_window())
        with recording_video(video, world.slave if world else None, phase, label, realtime) as vid:
            result = run_play(
                tcfg, play_setup, duration, predictor=predictor, replay=replay, realtime=realtime,
                listeners=[trace, *listeners, *([vid] if vid else [])], extras=world.extras if world else None,
                on_runner=keep, blend_in=blend_in,
            )
    finally:
        if world is not None:
            world.release()
    tr = trace.trimmed()
    m = mopping_metrics(tr.t, tr.pad_force, tr.pad_xy, window or stroke_window())
    runner = holder.get("runner")
    refused = int(getattr(runner.cycle, "refused", 0)) if runner is not None else 0
    clipped = int(getattr(predictor, "out_of_range_count", 0))
    return PlayReport(label, mop_length, change, result, m, tr, refused, clipped, video.path if video else None)


def replay_arrays(path: Path | str, episode: int) -> tuple[Arr, Arr, Arr, float]:
    """The recorded master response (theta, dtheta, tau) of one episode, and its mop length."""
    from kinova_bcil.errors import RecordingError
    from kinova_bcil.recording.reader import read_episodes

    eps = read_episodes(path, include_incomplete=True)
    if not 0 <= episode < len(eps):
        raise RecordingError(f"{path}: no episode {episode} (the file has {len(eps)})")
    ep = eps[episode]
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
