"""The demo's simulator work: typed job records, the two job functions, and the deal of items over files.

Lock-step episodes are independent, so a stage's episodes or runs are dealt round-robin to `workers` files, each
recorded by one job on the pool's processes (`schedule.Pool`: spawned, a fresh simulator registry and no inherited
locks; none outlives the demo). `gather` gives the results back in the order of the items, whichever process ran
them.
"""

from __future__ import annotations

import contextlib
import contextvars
import warnings
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal, Protocol, TypeVar

from kinova_bcil.config import TransportConfig
from kinova_bcil.tasks.cycles import ShareSchedule
from kinova_bcil.tasks.experiment import PlayReport, play_run
from kinova_bcil.tasks.operator import OperatorConfig
from kinova_bcil.tasks.session import ControlSetup
from kinova_bcil.tasks.spec import TaskSpec

Emit = Callable[[str], None]
Tick = Callable[[str, int, int], None]  # (what, done, total), for progress bars
TICK: contextvars.ContextVar[Tick | None] = contextvars.ContextVar("bcil_demo_tick", default=None)

Arr = Any
Method = Literal["policy", "baseline", "il"]


class Job(Protocol):
    def items(self) -> int:
        """How many episodes or runs the job holds: one progress line each."""
        ...


R = TypeVar("R")


@dataclass(frozen=True)
class RecordJob:
    """One process's share of the demonstrations, recorded into `path`."""

    path: Path
    lengths: list[float]  # mop length of each demonstration (m)
    operators: list[OperatorConfig]
    setup: ControlSetup
    seed: int
    slave_push: tuple[float, float] | None  # (std N, correlation time s), see DemoConfig.slave_push
    # DAgger: (policy checkpoint, its share of the slave's reference, constant or over the run)
    shared: tuple[Path, float | ShareSchedule] | None = None

    def items(self) -> int:
        return len(self.lengths)


@dataclass(frozen=True, eq=False)  # eq=False: a run is itself, a key by identity (its arrays do not hash)
class PlayRun:
    """One autonomous run: a policy's or conventional IL's checkpoint, or a recorded master response to replay."""

    label: str
    method: Method
    mop_length: float  # m
    change: tuple[float, ...] | None  # (t s, length m, ramp s): the handle changes length during the run
    checkpoint: Path | None = None  # policy and il
    replay: tuple[Arr, Arr, Arr] | None = None  # baseline: master theta rad, dtheta rad/s, tau Nm, each (N, 6)
    condition: str = ""  # the reported condition ("480 mm"), or the selection plan's name
    epoch: int | None = None  # the candidate checkpoint's epoch, for selection runs
    hold_torque: bool = False  # the force ablation: the network's torque inputs held at their training mean


@dataclass(frozen=True)
class PlayJob:
    """One process's share of the play runs, recorded into `path` (not at all when None)."""

    path: Path | None
    runs: list[PlayRun]
    setup: ControlSetup
    seed: int
    task: TaskSpec  # its play_duration is each run's length, its stroke window where the metrics are taken

    def items(self) -> int:
        return len(self.runs)


def _policy(checkpoint: Path, hold_torque: bool = False) -> Any:
    """A checkpoint as the demo plays it: the fast backend, its recurrent half deferred to the next cycle (with
    hold_torque, its torque inputs held at their training mean: the force ablation)."""
    from kinova_bcil.learning.policy import Policy

    return Policy.load(checkpoint, backend="fast", deferred=True, hold_torque=hold_torque)


@contextlib.contextmanager
def _no_range_warnings() -> Iterator[None]:
    """Without the policy's warning (once a run) that its input left the training range: the runs count it."""
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message="policy input channel", category=RuntimeWarning)
        yield


def quiet(_text: str) -> None:
    """Progress lines nobody reads (a pool's workers)."""


def record_job(job: RecordJob, emit: Emit = quiet) -> list[Any]:
    """Record a share of the demonstrations; one line per finished episode."""
    from kinova_bcil.learning.dataset import fingerprint
    from kinova_bcil.tasks.record import RecordPlan, record_simulated

    shared, digest = None, None
    if job.shared is not None:
        ck, share = job.shared
        shared, digest = (_policy(ck), share, str(ck)), fingerprint([ck])
    plan = RecordPlan(out=job.path, episodes=len(job.lengths), mop_lengths=job.lengths, duration=None,
                      seed=job.seed, resume=False, realtime=False, operators=job.operators,
                      slave_push=job.slave_push, shared=shared, shared_sha256=digest)
    with _no_range_warnings():  # DAgger leads the slave where the policy's inputs leave the range on purpose
        return record_simulated(
            plan, job.setup, TransportConfig(channel="master"), TransportConfig(channel="slave"),
            on_done=lambda r: emit(
                f"      {job.path.name}/{r.name}: mop {r.mop_length:.3f} m, {r.samples} samples, pad on desk "
                f"{100 * r.contact_share:.0f}% of the run, {r.stats.get('realtime_factor', 0):.1f}x real time"
            ),
        )


def play_job(job: PlayJob, emit: Emit = quiet) -> list[PlayReport]:
    """Play a share of the runs, each the next episode of job.path; one line per finished run."""
    from kinova_bcil.recording.writer import RecordingFile

    out: list[PlayReport] = []
    duration, window = job.task.play_duration, job.task.stroke_window
    with contextlib.ExitStack() as stack:
        rec = stack.enter_context(RecordingFile(job.path)) if job.path is not None else None
        for run in job.runs:
            policy = _policy(run.checkpoint, run.hold_torque) if run.checkpoint is not None else None
            # the count of out-of-range inputs goes into the run's line and the report instead
            with _no_range_warnings():
                pr = play_run(job.setup, run.mop_length, duration, predictor=policy, replay=run.replay,
                              change=run.change, label=run.label, window=window,
                              video=clip(job.path, run.label, window, run.change, duration),
                              force_channel=run.method != "il", record=rec, seed=job.seed, notes=run.label,
                              kind="play", task=job.task)  # kind: as bcil play records it, left out of training
            m, k = pr.metrics, pr.strokes
            clipped = f", input clipped on {pr.clipped} network steps" if policy is not None else ""
            every = f" (one every {k.interval_mean:.1f} s)" if k.count > 1 else ""
            emit(f"      {run.label}: {k.count} strokes, period {k.period_mean:.1f} s{every}, length "
                 f"{k.length_mean:.3f} m, "
                 f"pad on desk {100 * k.contact_share:.1f}% of stroke time, force mean {m.force_mean:.1f} N, peak "
                 f"{m.force_peak:.1f} N, {m.excess_events} excess-force events{clipped}")
            out.append(pr)
    return out


CLIP_FPS, CLIP_SIZE, CLIP_SECONDS = 10.0, (320, 240), 10.0  # one stroke of the paper's operator


def clip(play_file: Path | None, label: str, window: tuple[float, float], change: tuple[float, ...] | None,
         duration: float) -> Any:
    """The report's clip of a play run (None for selection runs, or where no offscreen OpenGL exists): a GIF of
    up to CLIP_SECONDS of the stroke phase from its start, or from the length change of a change run."""
    from kinova_bcil.tasks.video import VideoSpec, gl_available

    if play_file is None or gl_available() is None:
        return None
    start = change[0] if change else window[0]
    end = min(start + CLIP_SECONDS, window[1], duration)
    if end <= start:
        return None
    slug = label.split(" (")[0].replace(" -> ", " to ").replace(" ", "_")
    return VideoSpec(Path(play_file).parent / f"clip_{slug}.gif", CLIP_FPS, CLIP_SIZE, (start, end),
                     title=label.split(" (")[0])


@dataclass(frozen=True)
class Share:
    """Which items (by their index in the stage's list) a process got, and where it records them."""

    indices: list[int]
    path: Path | None


def deal(n_items: int, paths: Sequence[Path | None]) -> list[Share]:
    """Items round-robin over the processes: process w gets items w, w + n, w + 2n, ... and records to paths[w]."""
    n = len(paths)
    return [Share(list(range(w, n_items, n)), p) for w, p in enumerate(paths)]


def gather(shares: Sequence[Share], results: Sequence[Sequence[R]]) -> list[R]:
    """The processes' results back in the order of the items."""
    by_item = {i: r for share, rs in zip(shares, results, strict=True) for i, r in zip(share.indices, rs, strict=True)}
    return [by_item[i] for i in sorted(by_item)]


def where(shares: Sequence[Share], item: int) -> tuple[Path, int]:
    """The file an item was recorded into and its episode index there."""
    for share in shares:
        if item in share.indices and share.path is not None:
            return share.path, share.indices.index(item)
    raise ValueError(f"item {item} was not recorded")
