"""The paper's experiment: the slave mops on its own (network or motion-copying replay), and what it measures.

A run is a Rig's play (`tasks.rig`): the slave's simulated world (mop length, optional length change) or the real
slave, a trace of what matters for the metrics and the figures, and optionally the run recorded in the episode
schema. Here: the run as the CLI and the demo call it, the recorded responses it replays, and their checks.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import numpy.typing as npt

from kinova_bcil.config import TransportConfig
from kinova_bcil.errors import ConfigError
from kinova_bcil.recording.writer import RecordingFile
from kinova_bcil.runtime.loop import Listener
from kinova_bcil.tasks.cycles import Predictor
from kinova_bcil.tasks.mopping import check_change_time
from kinova_bcil.tasks.operator import OperatorConfig
from kinova_bcil.tasks.rig import PLAY_EXTRAS as PLAY_EXTRAS  # re-exported: a play run's recorded signals
from kinova_bcil.tasks.rig import PlayReport as PlayReport  # re-exported: what a play run reports
from kinova_bcil.tasks.rig import Rig
from kinova_bcil.tasks.rig import Trace as Trace  # re-exported: the per-cycle arrays of a play run
from kinova_bcil.tasks.session import ControlSetup
from kinova_bcil.tasks.video import VideoSpec

if TYPE_CHECKING:
    from kinova_bcil.tasks.spec import TaskSpec

Arr = npt.NDArray[np.float64]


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
    """One autonomous run on the slave, on a Rig of its own: on the simulator (`simulated`) the mopping world with
    the slave alone, else the real slave `slave`; `Rig.play` says what the rest mean. `bcil play --record` and the
    demo's play stage both run through here.

    :param setup: the slave's controller, calibration, loop and arm limits.
    :param mop_length: the mop's handle, grasp point to pad (m).
    :param slave: the slave's transport; default the simulated slave.
    :raises ConfigError: a change that starts at or after the run's end (before any world is built)."""
    if change is not None:
        try:
            check_change_time(change[0], duration)
        except ValueError as e:
            raise ConfigError(f"{label or 'play'}: {e}") from None
    tcfg = slave or TransportConfig(channel="slave")
    rig = (Rig.simulated(setup, mop_length, with_master=False, slave=tcfg) if simulated
           else Rig.real(tcfg, setup=setup, mop_length=mop_length))
    with rig:
        return rig.play(predictor, duration, replay=replay, change=change, realtime=realtime, listeners=listeners,
                        label=label, window=window, blend_in=blend_in, video=video, force_channel=force_channel,
                        record=record, seed=seed, notes=notes, kind=kind, task=task)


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
