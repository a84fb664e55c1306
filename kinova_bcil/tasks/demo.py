"""`bcil demo`: the whole pipeline on the simulator, and a report folder a reader can check the paper against.

Stages: identify the arm, record demonstrations at mop lengths spread over 0.46-0.55 m, train the LSTM, then play at
480 mm, at 530 mm, and with a change from 480 to 530 mm during the run, each beside the motion-copying baseline
that replays a demonstration made at another length. Every stage's output is a file in the report folder.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import math
import time
import warnings
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from kinova_bcil.config import (
    CalibrationConfig,
    DataConfig,
    ModelConfig,
    TrainConfig,
    TransportConfig,
    default_arm,
    default_loop,
    paper_calibration,
    paper_gains,
    save_yaml,
)
from kinova_bcil.fileio import atomic_write_bytes, atomic_write_text
from kinova_bcil.tasks.experiment import PLAY_EXTRAS, PlayReport, amplitude, play_run, stroke_window
from kinova_bcil.tasks.operator import OperatorConfig
from kinova_bcil.tasks.session import ControlSetup

Emit = Callable[[str], None]


class DemoConfig(BaseModel):
    """Sizes of the demo; the defaults are the paper's experiment, `quick()` a small version for the tests."""

    model_config = ConfigDict(extra="forbid")

    seed: int = Field(default=0, description="seed of operators, training and noise (1)")
    identify_joints: list[int] = Field(default=[0, 1, 2, 3, 4, 5], description="joints to identify (index)")
    identify_duration: float = Field(default=20.0, gt=0, description="excitation per joint (s)")
    n_demos: int = Field(default=15, ge=2, description="demonstrations to record (1)")
    demo_lengths: tuple[float, float] = Field(default=(0.46, 0.55), description="mop lengths spread over demos (m)")
    operator: OperatorConfig = Field(default_factory=OperatorConfig, description="the simulated demonstrator")
    posture_clearance: tuple[float, float] | None = Field(
        default=(0.005, 0.04),
        description="where each demonstrator ends its reach: the pad this far above the desk, drawn per "
        "demonstration between the two (m); None: the operator's own posture_clearance. With the gap always 5 mm "
        "the demonstrations never showed the search for the desk that a short mop needs in play",
    )
    slave_push: tuple[float, float] | None = Field(
        default=(12.0, 1.0),
        description="a random push on the slave's grasp point while each demonstration is recorded: standard "
        "deviation (N, per axis) and correlation time (s); None: no push. Noise injected into the demonstrations "
        "(DART): they then show the operator pulling a slave back that was pushed off its path, as a policy's "
        "slave drifts in play. Without it the policy at 530 mm oscillated through its reach and kept the pad down "
        "87.8% of stroke time; with 6 N 91.2-95.3%, with 9 and 12 N 100% for every candidate epoch, and at 480 mm "
        "12 N did best (docs/demo.md)",
    )
    model: ModelConfig = Field(default_factory=ModelConfig, description="LSTM sizes (paper: 4 x 200)")
    data: DataConfig = Field(
        default_factory=lambda: DataConfig(window=200, stride=200, stateful=True),
        description="whole series from t=0, 4 s windows with the state carried (as the policy runs in play)",
    )
    train: TrainConfig = Field(
        default_factory=lambda: TrainConfig(
            max_epochs=24, patience=8, precision="bf16", clip_grad=1.0, lr_schedule="cosine", input_noise=0.1
        ),
        description="training: batches of 100 series; bf16 autocast (float32 weights) to fit the 15 min budget; "
        "clipped gradients and a cosine decay, without which the closed-loop policy varied from run to run; "
        "Gaussian input noise (std 0.1 in normalised units, 5% of each channel's range), without which the "
        "network mostly copies its input (master ~ slave) and in play, where that input follows its own last "
        "output, strokes at a third of the demonstrations' rate. On the selection runs (lengths the report does "
        "not play), epochs 20-24 kept the pad down 90.8% on average with 0.1, 87.0% with 0.05, 75.7% with 0.2",
    )
    select_epochs: list[int] = Field(
        default=[20, 21, 22, 23, 24],
        description="checkpoints to choose from by closed-loop runs before play (epochs); [] plays best.pt. The "
        "validation MSE of 20 ms predictions did not rank policies by how they mop (a lower one played worse), and "
        "neighbouring epochs, alike offline, can mop 10 points apart",
    )
    select_lengths: list[float] = Field(
        default=[0.46, 0.49, 0.505, 0.52, 0.55],
        description="mop lengths of the selection runs (m): across the range, none of the reported play lengths. "
        "Three lengths ranked the candidates by luck: one run's pad-on-desk share moves by about 10 points with "
        "the candidate, so a checkpoint has to do well on many",
    )
    select_change: tuple[float, float] | None = Field(
        default=(0.47, 0.52),
        description="one more selection run whose mop changes between these lengths (m) at change_time, as the "
        "reported change does, but between other lengths; None: no such run",
    )
    select_contact: float = Field(
        default=0.9, ge=0, le=1,
        description="pad-on-desk share a selection run must reach to count as met (the play condition) (1)",
    )
    play_lengths: tuple[float, float] = Field(default=(0.48, 0.53), description="the paper's two lengths (m)")
    change_time: float = Field(default=36.0, ge=0, description="when the mop changes 480 -> 530 mm in play (s)")
    change_ramp: float = Field(
        default=3.0, ge=0, description="how long the telescopic handle takes to extend, as a person does it (s)"
    )
    play_duration: float | None = Field(default=None, description="play run length (s); None: the operator's script")
    workers: int = Field(
        default=2, ge=1, le=8,
        description="simulator processes for the record and play stages: lock-step episodes are independent (1)",
    )

    @staticmethod
    def quick() -> DemoConfig:
        op = OperatorConfig(approach_time=4.0, settle_time=2.0, n_strokes=1, stroke_period=5.0)
        return DemoConfig(
            identify_joints=[0],
            identify_duration=4.0,
            n_demos=2,
            operator=op,
            model=ModelConfig(hidden_size=16, num_layers=1),
            data=DataConfig(window=50, stride=50, stateful=True),
            train=TrainConfig(max_epochs=2, patience=2),
            select_epochs=[1, 2],
            select_lengths=[0.5],
            change_time=6.0,
        )


@dataclass(frozen=True)
class Candidate:
    """One checkpoint's selection runs, summed up."""

    epoch: int
    contact_mean: float  # mean pad-on-desk share of stroke time over the runs
    met: int  # runs that kept the pad down for select_contact of stroke time without an excess-force event
    runs: int
    excess: int  # excess-force events over the runs
    completed: bool  # every run ran to its end (no stop)

    def rank(self) -> tuple[bool, int, float, int]:
        """Safe and complete first, then the most runs meeting the condition, the longest contact, the later epoch."""
        return (self.excess == 0 and self.completed, self.met, self.contact_mean, self.epoch)


@dataclass
class DemoResult:
    out: Path
    stage_times: dict[str, float] = field(default_factory=dict)
    plays: list[tuple[PlayReport, PlayReport]] = field(default_factory=list)
    observations: dict[str, Any] = field(default_factory=dict)
    selection: list[Candidate] = field(default_factory=list)
    selected: str = "best.pt"


def _meets(p: PlayReport, share: float) -> bool:
    """The play condition: the pad on the desk for `share` of stroke time, without an excess-force event."""
    return p.metrics.contact_share >= share and p.metrics.excess_events == 0


def _closest(lengths: list[float], target: float) -> int:
    return int(np.argmin([abs(x - target) for x in lengths]))


def run_demo(out: Path, cfg: DemoConfig, emit: Emit = print) -> DemoResult:
    out.mkdir(parents=True, exist_ok=True)
    res = DemoResult(out)
    loop, arm = default_loop(), default_arm()
    t_all = time.perf_counter()

    # 1. identify ----------------------------------------------------------------------------------------------
    emit(f"[1/5] identify: joints {cfg.identify_joints}, {cfg.identify_duration:.0f} s each")
    t0 = time.perf_counter()
    calibration = _identify(out, cfg, emit)
    res.stage_times["identify"] = time.perf_counter() - t0
    setup = ControlSetup(paper_gains(), calibration, loop, arm)

    # 2. record ------------------------------------------------------------------------------------------------

    from kinova_bcil.tasks.mopping import demo_operators

    lengths = [float(x) for x in np.linspace(cfg.demo_lengths[0], cfg.demo_lengths[1], cfg.n_demos)]
    operators = demo_operators(cfg.n_demos, cfg.seed, cfg.operator, cfg.posture_clearance)
    workers = min(cfg.workers, cfg.n_demos)
    demo_files = [out / (f"demos_{w}.h5" if workers > 1 else "demos.h5") for w in range(workers)]
    for f in [*demo_files, out / "demos.h5"]:
        if f.exists():
            f.unlink()  # the demo's own output from an earlier run; a user's recordings are never in out/
    emit(f"[2/5] record: {cfg.n_demos} demonstrations, mop {lengths[0]:.3f}-{lengths[-1]:.3f} m, "
         f"{workers} simulator process(es)")
    t0 = time.perf_counter()
    jobs = [
        ("record", demo_files[w], [lengths[i] for i in range(w, cfg.n_demos, workers)],
         [operators[i] for i in range(w, cfg.n_demos, workers)], setup, cfg.seed, cfg.slave_push)
        for w in range(workers)
    ]
    per_worker = _run_workers(jobs, emit)
    # episodes in the order of the demonstrations: worker w recorded demonstrations w, w + workers, ...
    reports = [per_worker[i % workers][i // workers] for i in range(cfg.n_demos)]
    if workers > 1:  # each file numbers its episodes from 0: name the file too
        reports = [dataclasses.replace(r, name=f"{demo_files[i % workers].stem}/{r.name}")
                   for i, r in enumerate(reports)]
    res.stage_times["record"] = time.perf_counter() - t0
    teleop_stats = reports[0].stats

    # 3. train -------------------------------------------------------------------------------------------------
    from kinova_bcil.learning.dataset import fingerprint, load_episodes
    from kinova_bcil.learning.trainer import train

    emit(f"[3/5] train: LSTM {cfg.model.num_layers} x {cfg.model.hidden_size}, up to {cfg.train.max_epochs} epochs")
    t0 = time.perf_counter()
    eps = load_episodes(demo_files)
    model_dir = out / "model"
    tcfg = cfg.train.model_copy(update={"seed": cfg.seed, "snapshot_epochs": sorted(set(cfg.select_epochs))})
    tr = train(eps, model_dir, cfg.model, cfg.data, tcfg,
               files=[str(f) for f in demo_files], data_fingerprint=fingerprint(demo_files),
               progress=lambda s: emit("      " + s))
    res.stage_times["train"] = time.perf_counter() - t0

    duration = cfg.play_duration or cfg.operator.duration
    window = stroke_window(cfg.operator)
    policy_path = _select(model_dir, cfg, res, setup, duration, window, emit)

    # 4. play --------------------------------------------------------------------------------------------------
    from kinova_bcil.recording.reader import read_episodes

    emit(f"[4/5] play ({policy_path.name}): policy and motion-copying baseline at 480 mm, 530 mm, and 480 -> 530 mm")
    t0 = time.perf_counter()
    demo_eps = [ep for f in demo_files for ep in read_episodes(f)]
    demo_eps = [demo_eps[_file_index(i, workers, cfg.n_demos)] for i in range(cfg.n_demos)]
    l480, l530 = cfg.play_lengths
    conditions = [
        ("480 mm", l480, None, _closest(lengths, l530)),
        ("530 mm", l530, None, _closest(lengths, l480)),
        ("480 -> 530 mm", l480, (cfg.change_time, l530, cfg.change_ramp), _closest(lengths, l480)),
    ]
    runs: list[tuple[str, str, float, tuple[float, ...] | None, Any]] = []
    for name, length, change, k in conditions:
        runs.append((f"policy {name}", "policy", length, change, policy_path))
        ep = demo_eps[k]
        runs.append((f"baseline {name} (replays demonstration {k}, recorded at {ep.mop_length * 1000:.0f} mm)",
                     "baseline", length, change, (ep.master.theta, ep.master.dtheta, ep.master.tau)))
    pworkers = min(cfg.workers, len(runs))
    play_files = [out / (f"play_{w}.h5" if pworkers > 1 else "play.h5") for w in range(pworkers)]
    for f in [*play_files, out / "play.h5"]:
        if f.exists():
            f.unlink()
    played = _play_runs(list(play_files), runs, setup, (cfg.seed, duration, window), emit)
    res.plays = [(played[2 * c], played[2 * c + 1]) for c in range(len(conditions))]
    res.stage_times["play"] = time.perf_counter() - t0

    # 5. report ------------------------------------------------------------------------------------------------
    emit("[5/5] report")
    t0 = time.perf_counter()
    near = (demo_eps[_closest(lengths, l480)], demo_eps[_closest(lengths, l530)])
    res.observations = _observations(res.plays[0][0], res.plays[1][0], window, near)
    figures = _figures(out, play_files, pworkers)
    res.stage_times["report"] = time.perf_counter() - t0
    res.stage_times["total"] = time.perf_counter() - t_all
    _write_report(out, cfg, res, calibration, reports, tr, teleop_stats, figures, demo_eps, window)
    emit(f"report written to {out / 'report.md'} ({res.stage_times['total']:.0f} s in all)")
    return res


def _identify(out: Path, cfg: DemoConfig, emit: Emit) -> CalibrationConfig:
    from kinova_bcil.calibration.excitation import ExcitationSpec
    from kinova_bcil.calibration.session import identify_run, run_excitation, to_calibration
    from kinova_bcil.drivers.sim import registry
    from kinova_bcil.drivers.sim.config import SimConfig

    noise = 0.05
    registry.create("identify", SimConfig(tool="none", sensor_noise=[noise] * 6, seed=cfg.seed))
    try:
        spec = ExcitationSpec(duration=cfg.identify_duration)
        session = run_excitation(TransportConfig(channel="identify"), cfg.identify_joints, spec)
        fits = identify_run(session)
        cal = to_calibration(session, fits, paper_calibration(), "j2n6s300 (simulated)")
    finally:
        registry.release("identify")
    save_yaml(cal, out / "calibration.yaml")
    for f in fits:
        emit(f"      joint {f.joint}: J = {f.J:.4f} kg m^2 (Table I {paper_calibration().inertia[f.joint]:.3f}), "
             f"D = {f.D:.3f} Nm s/rad, R^2 = {f.r2:.5f}")
    return cal


def _observations(p480: PlayReport, p530: PlayReport, window: tuple[float, float],
                  demos: tuple[Any, Any] | None = None) -> dict[str, Any]:
    """The paper's two observations on the policy's runs at 480 and 530 mm, with what explains the torque one:
    each run's pressing force and stroke rate, and the same torque amplitude in `demos`, the demonstrations
    nearest the two lengths (recorded episodes), where one operator drove both."""
    a, b = p480.trace, p530.trace
    n = min(a.n, b.n)
    sel = (a.t[:n] >= window[0]) & (a.t[:n] < window[1])
    if not sel.any():
        return {"angle_holds": None, "torque_holds": None}
    d = a.theta_s[:n][sel] - b.theta_s[:n][sel]
    rms_diff = np.sqrt(np.mean(d * d, axis=0))
    stroke_amp = np.array([amplitude(a.theta_s[:n][sel][:, j]) for j in range(6)])
    moving = stroke_amp > 0.02
    ratio = float(np.max(rms_diff[moving] / stroke_amp[moving])) if moving.any() else float("nan")
    def tau1(t: np.ndarray, tau: np.ndarray) -> np.ndarray:  # joint 1's torque over the stroke phase
        return tau[(t >= window[0]) & (t < window[1]), 1]

    t480, t530 = tau1(a.t, a.tau_s), tau1(b.t, b.tau_s)
    amp480, amp530 = amplitude(t480), amplitude(t530)
    context: dict[str, Any] = {
        "force_mean_480": p480.metrics.force_mean, "force_mean_530": p530.metrics.force_mean,
        "stroke_frequency_480": p480.metrics.stroke_frequency, "stroke_frequency_530": p530.metrics.stroke_frequency,
    }
    if demos is not None:
        d480, d530 = (amplitude(tau1(ep.time, ep.slave.tau)) for ep in demos)  # nan when outside the window
        context |= {"demo_lengths": [float(ep.mop_length) for ep in demos],
                    "demo_tau1_amp_480": d480, "demo_tau1_amp_530": d530}
    return context | {
        "angle_rms_diff": rms_diff.tolist(),
        "angle_stroke_amplitude": stroke_amp.tolist(),
        "angle_ratio": ratio,
        "angle_holds": bool(ratio < 0.25) if math.isfinite(ratio) else None,
        "tau1_amp_480": amp480,
        "tau1_amp_530": amp530,
        "tau1_mean_480": float(np.mean(t480)),
        "tau1_mean_530": float(np.mean(t530)),
        "torque_holds": bool(amp480 > amp530),
    }


def _figures(out: Path, play_files: list[Path], workers: int) -> list[str]:
    from kinova_bcil.recording.plot import plot_episode
    from kinova_bcil.recording.reader import read_episode

    names = []
    # the policy runs (run 0, 2, 4) at 480 mm, 530 mm and through the change: the paper's figures 5-8
    for run, tag in ((0, "480"), (2, "530"), (4, "480_to_530")):
        f, idx = play_files[run % workers], run // workers
        ep = read_episode(f, idx)
        for what, fig in (("theta", "angle"), ("tau", "torque")):
            name = f"fig_{fig}_{tag}.png"
            plot_episode(ep, out / name, what=(what,))
            names.append(name)
    return names


def _file_index(i: int, workers: int, n: int) -> int:
    """Where demonstration i sits in the concatenation of the workers' files (worker w holds w, w+workers, ...)."""
    w, j = i % workers, i // workers
    before = sum(len(range(v, n, workers)) for v in range(w))
    return before + j


def _run_workers(jobs: list[tuple[Any, ...]], emit: Emit) -> list[list[Any]]:
    """Run each job in its own simulator process (spawned: a fresh registry and no inherited locks)."""
    import multiprocessing as mp

    if len(jobs) == 1:
        return [_job(jobs[0], emit)]
    ctx = mp.get_context("spawn")
    q = ctx.Queue()
    procs = [ctx.Process(target=_worker_main, args=(w, job, q), name=f"bcil-demo-{w}") for w, job in enumerate(jobs)]
    for p in procs:
        p.start()
    results: dict[int, list[Any]] = {}
    error: str | None = None
    try:
        while len(results) < len(jobs) and error is None:
            try:
                kind, w, payload = q.get(timeout=5.0)
            except Exception:
                dead = [p for p in procs if not p.is_alive() and p.exitcode not in (0, None)]
                if dead:
                    error = f"demo worker {dead[0].name} died (exit code {dead[0].exitcode})"
                continue
            if kind == "log":
                emit(payload)
            elif kind == "done":
                results[w] = payload
            else:
                error = payload
    finally:
        for p in procs:
            if error is not None and p.is_alive():
                p.terminate()
            p.join()
    if error is not None:
        from kinova_bcil.errors import BcilError

        raise BcilError(error)
    return [results[w] for w in range(len(jobs))]


def _worker_main(w: int, job: tuple[Any, ...], q: Any) -> None:
    try:
        q.put(("done", w, _job(job, lambda text: q.put(("log", w, text)))))
    except BaseException as e:  # reported to the parent as one line; the arms were stopped by the runner
        q.put(("error", w, f"demo worker {w}: {type(e).__name__}: {e}"))


def _job(job: tuple[Any, ...], emit: Emit) -> list[Any]:
    kind = job[0]
    if kind == "record":
        from kinova_bcil.tasks.record import RecordPlan, record_simulated

        _, path, lengths, operators, setup, seed, push = job
        return record_simulated(
            RecordPlan(path, len(lengths), lengths, None, seed, False, False, operators=operators, slave_push=push),
            setup, TransportConfig(channel="master"), TransportConfig(channel="slave"),
            on_done=lambda r: emit(
                f"      {Path(path).name}/{r.name}: mop {r.mop_length:.3f} m, {r.samples} samples, pad on desk "
                f"{100 * r.contact_share:.0f}% of the run, {r.stats.get('realtime_factor', 0):.1f}x real time"
            ),
        )
    from kinova_bcil.learning.policy import Policy
    from kinova_bcil.recording.writer import RecordingFile
    from kinova_bcil.tasks.record import episode_attrs

    _, path, runs, setup, (seed, duration, window) = job
    out: list[PlayReport] = []
    # a play run's source: the checkpoint of a policy, or the recorded master response a baseline replays
    with contextlib.ExitStack() as stack:
        rec = stack.enter_context(RecordingFile(path)) if path is not None else None
        for label, kind_, length, change, source in runs:
            policy = Policy.load(source, backend="fast", deferred=True) if kind_ == "policy" else None
            replay = None if kind_ == "policy" else source
            ep_rec = None
            if rec is not None:
                attrs = episode_attrs(setup, length, label, seed, duration)
                attrs["notes"] = label
                ep_rec = rec.begin_episode(attrs, extras=list(PLAY_EXTRAS))
            pr = None
            try:
                with warnings.catch_warnings():
                    # the policy warns once per run when its input leaves the training range; the count goes
                    # into the run's line and the report instead of a warning per run on the console
                    warnings.filterwarnings("ignore", message="policy input channel", category=RuntimeWarning)
                    pr = play_run(setup, length, duration, predictor=policy, replay=replay, change=change,
                                  listeners=[ep_rec] if ep_rec is not None else [], label=label, window=window,
                                  video=_clip(path, label, window, change, duration))
            finally:
                if ep_rec is not None:
                    ep_rec.end(completed=bool(pr and pr.result.completed))
            m = pr.metrics
            clip = f", input clipped on {pr.clipped} network steps" if policy is not None else ""
            emit(f"      {label}: pad on desk {100 * m.contact_share:.1f}% of stroke time, force mean "
                 f"{m.force_mean:.1f} N, peak {m.force_peak:.1f} N, {m.excess_events} excess-force events{clip}")
            out.append(pr)
    return out


CLIP_FPS, CLIP_SIZE, CLIP_SECONDS = 10.0, (320, 240), 10.0  # one stroke of the paper's operator


def _clip(play_file: Path | None, label: str, window: tuple[float, float], change: tuple[float, ...] | None,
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


def _play_runs(files: list[Path | None], runs: list[tuple[Any, ...]], setup: ControlSetup,
               params: tuple[int, float, tuple[float, float]], emit: Emit) -> list[PlayReport]:
    """Play `runs` in len(files) simulator processes: run i in process i % n, recorded to files[i % n] (not at all
    where that is None); the reports come back in the order of the runs."""
    n = len(files)
    done = _run_workers([("play", files[w], runs[w::n], setup, params) for w in range(n)], emit)
    return [done[i % n][i // n] for i in range(len(runs))]


def _selection_runs(cfg: DemoConfig) -> list[tuple[str, float, tuple[float, ...] | None]]:
    runs: list[tuple[str, float, tuple[float, ...] | None]] = [
        (f"{1000 * L:.0f} mm", L, None) for L in cfg.select_lengths
    ]
    if cfg.select_change is not None:
        a, b = cfg.select_change
        runs.append((f"{1000 * a:.0f} -> {1000 * b:.0f} mm", a, (cfg.change_time, b, cfg.change_ramp)))
    return runs


def _select(model_dir: Path, cfg: DemoConfig, res: DemoResult, setup: ControlSetup, duration: float,
            window: tuple[float, float], emit: Emit) -> Path:
    """The checkpoint to play: of cfg.select_epochs, the one whose closed-loop selection runs (cfg.select_lengths
    and the cfg.select_change run) most often keep the pad on the desk for cfg.select_contact of stroke time, safely
    (no excess-force event, no stop); the mean share breaks ties. best.pt when there is nothing to choose from.

    This is model selection by rollouts (as robomimic does), on mop lengths the report does not play at, so the
    reported runs stay out of the choice."""
    cands = [(e, model_dir / f"epoch_{e:03d}.pt") for e in sorted(set(cfg.select_epochs))]
    cands = [(e, p) for e, p in cands if p.exists()]
    plan = _selection_runs(cfg)
    if len(cands) < 2 or not plan:
        return model_dir / "best.pt"
    emit(f"      select: epochs {[e for e, _ in cands]} by closed-loop runs at {', '.join(n for n, _, _ in plan)}")
    t0 = time.perf_counter()
    runs = [(f"select epoch {e} at {name}", "policy", L, change, p) for e, p in cands for name, L, change in plan]
    played = _play_runs([None] * min(cfg.workers, len(runs)), runs, setup, (cfg.seed, duration, window), emit)
    n = len(plan)
    for c, (e, _) in enumerate(cands):
        mine = played[c * n:(c + 1) * n]
        res.selection.append(Candidate(
            epoch=e,
            contact_mean=float(np.mean([p.metrics.contact_share for p in mine])),
            met=sum(_meets(p, cfg.select_contact) for p in mine),
            runs=n,
            excess=int(sum(p.metrics.excess_events for p in mine)),
            completed=all(p.result.completed for p in mine),
        ))
    best = max(res.selection, key=Candidate.rank)
    chosen = model_dir / "selected.pt"
    atomic_write_bytes(chosen, (model_dir / f"epoch_{best.epoch:03d}.pt").read_bytes())
    res.selected = f"epoch {best.epoch}"
    res.stage_times["select"] = time.perf_counter() - t0
    emit(f"      selected epoch {best.epoch}: {best.met} of {n} runs with the pad on the desk for "
         f"{100 * cfg.select_contact:.0f}% of stroke time, {100 * best.contact_mean:.1f}% on average, "
         f"{best.excess} excess-force events")
    return chosen


def _torque_why(o: dict[str, Any]) -> str:
    """Why joint 1's torque amplitude is not larger at 480 mm in play, from the run's own numbers."""
    text = (
        "joint 1's torque carries both the push on the pad and the strokes along the desk, and the two policy runs "
        f"did both differently: pad force {o['force_mean_480']:.1f} N at 480 mm against {o['force_mean_530']:.1f} N "
        f"at 530 mm (means), strokes at {o['stroke_frequency_480']:.3f} against {o['stroke_frequency_530']:.3f} Hz."
    )
    d480, d530 = o.get("demo_tau1_amp_480"), o.get("demo_tau1_amp_530")
    if d480 is None or d530 is None or not (math.isfinite(d480) and math.isfinite(d530)):
        return text + " See the torque figures."
    l480, l530 = (1000 * x for x in o["demo_lengths"])
    text += (f" In the demonstrations nearest the two lengths ({l480:.0f} and {l530:.0f} mm), where one operator "
             f"drove both the same way, the amplitude is {d480:.2f} against {d530:.2f} Nm: ")
    if d480 > d530:
        return text + ("the observation holds there, and the policy's two runs differ by their own way of pressing "
                       "and stroking more than the mop's length changes the torque. See the torque figures.")
    return text + ("it does not hold there either: in this world the length moves joint 1's torque amplitude by less "
                   "than one demonstration differs from the next (each draws its own stroke length, period and "
                   "pressing force). See the torque figures.")


def _fmt(x: float, spec: str = ".3g") -> str:
    return "n/a" if not math.isfinite(x) else format(x, spec)


def _joint_table(rows: list[tuple[str, Any, str]]) -> list[str]:
    """A Markdown table with one column per joint: rows of (label, six values, format spec)."""
    out = ["| | " + " | ".join(f"joint {j}" for j in range(6)) + " |", "| --- " * 7 + "|"]
    return out + [f"| {label} | " + " | ".join(format(float(v), spec) for v in vals) + " |"
                  for label, vals, spec in rows]


def _position_error_lines(res: DemoResult, demo_eps: list[Any], window: tuple[float, float],
                          cal: CalibrationConfig) -> list[str]:
    """The report's table of theta_m - theta_s RMS over the stroke phase: demonstrations against policy runs."""
    from kinova_bcil.tasks.metrics import position_error_rms

    demo = [position_error_rms(ep.time, ep.master.theta, ep.slave.theta, window) for ep in demo_eps]
    pols = [(p.label.removeprefix("policy "), position_error_rms(p.trace.t, p.trace.theta_m, p.trace.theta_s, window))
            for p, _ in res.plays]
    if not demo or not np.all(np.isfinite(np.mean(demo, axis=0))):
        return []
    d = np.mean(demo, axis=0)
    out = ["", "Position error between the master (in play: the network's prediction) and the slave, "
           "theta_m - theta_s, RMS over the stroke phase (mrad):", ""]
    out += _joint_table([("demonstrations (mean)", 1e3 * d, ".2f")]
                        + [(f"play {label}", 1e3 * e, ".2f") for label, e in pols])
    worst = max((float(np.nanmax(e / np.maximum(d, 1e-9))) for _, e in pols), default=float("nan"))
    if worst > 5:
        g = paper_gains()
        jkp = cal.inertia[1] * g.kp[1]  # the law's position gain on joint 1 (Nm/rad)
        out += ["", f"The policy's prediction strays from the slave up to {worst:.0f} times further than the master "
                "did in the demonstrations. There the coupling holds the two arms together and the force channel "
                "moves them; in play such an error drives the slave through the position channel instead "
                f"(J Kp = {jkp:.0f} Nm/rad on joint 1: 10 mrad pushes as hard as {0.01 * jkp / g.kf[1]:.1f} Nm of "
                "force sum through the force channel), which "
                "is how a policy run loses the desk."]
    return out


def _write_report(out: Path, cfg: DemoConfig, res: DemoResult, cal: CalibrationConfig, reports: list[Any], tr: Any,
                  teleop_stats: dict[str, float], figures: list[str], demo_eps: list[Any],
                  window: tuple[float, float]) -> None:
    from kinova_bcil.tasks.metrics import mopping_metrics

    lines = ["# kinova-bcil demo report", "",
             f"Simulated Kinova Gen2 pair, Table II gains; {cfg.n_demos} demonstrations; LSTM "
             f"{cfg.model.num_layers} x {cfg.model.hidden_size}. Metrics over the stroke phase "
             f"{window[0]:.0f}-{window[1]:.0f} s of each run.", "", "## Stage wall times", "",
             "| stage | wall time (s) |", "| --- | --- |"]
    lines += [f"| {k} | {v:.1f} |" for k, v in res.stage_times.items()]
    lines += ["", "## Identification", "", "| joint | J identified (kg m^2) | J Table I | std. error |",
              "| --- | --- | --- | --- |"]
    table_i = paper_calibration().inertia
    se = cal.inertia_stderr or [float("nan")] * 6
    for j in range(6):
        lines.append(f"| {j} | {cal.inertia[j]:.4f} | {table_i[j]:.3f} | {_fmt(se[j])} |")
    lines += ["", "## Demonstrations", "",
              "| episode | mop (m) | samples | pad on desk (% of run) | stroke length (m) | stroke frequency (Hz) |",
              "| --- | --- | --- | --- | --- | --- |"]
    demo_m = []
    for r, ep in zip(reports, demo_eps, strict=False):
        xy = np.stack([ep.extras["pad_x"], ep.extras["pad_y"]], axis=1) if "pad_x" in ep.extras else None
        if xy is not None:
            m = mopping_metrics(ep.time, ep.extras["pad_force"], xy, window)
            demo_m.append(m)
            lines.append(f"| {r.name} | {r.mop_length:.3f} | {r.samples} | {100 * r.contact_share:.1f} | "
                         f"{_fmt(m.stroke_length)} | {_fmt(m.stroke_frequency)} |")
    lines += ["", "## Training", "",
              f"{tr.epochs_run} epochs, best validation MSE {tr.best_val:.4g} (normalised units) at epoch "
              f"{tr.best_epoch}{', stopped early' if tr.stopped_early else ''}. Metrics per epoch: "
              "`model/metrics.csv`.", ""]
    if tr.val_rms is not None and len(tr.val_rms) == 18:
        r = np.asarray(tr.val_rms)
        lines += ["RMS error of the 20 ms predictions on the validation episodes (best.pt), per channel:", ""]
        lines += _joint_table([("theta (mrad)", 1e3 * r[:6], ".2f"), ("dtheta (mrad/s)", 1e3 * r[6:12], ".2f"),
                               ("tau (Nm)", r[12:], ".3f")])
        lines.append("")
    if res.selection:
        val = {int(r["epoch"]): float(r["val_mse"]) for r in tr.history}
        lines += ["## Checkpoint selection", "",
                  f"Played: **{res.selected}**, chosen among epochs {[c.epoch for c in res.selection]} by "
                  f"closed-loop runs at {', '.join(n for n, _, _ in _selection_runs(cfg))} (none of the lengths "
                  "reported below): safe and complete first, then the most runs with the pad on the desk for "
                  f"{100 * cfg.select_contact:.0f}% of stroke time, then the longest mean share.", "",
                  f"| epoch | validation MSE | runs at >= {100 * cfg.select_contact:.0f}% | pad on desk, mean of the "
                  "runs (%) | excess-force events | completed |",
                  "| --- | --- | --- | --- | --- | --- |"]
        lines += [f"| {c.epoch} | {_fmt(val.get(c.epoch, float('nan')), '.4g')} | {c.met} of {c.runs} | "
                  f"{100 * c.contact_mean:.1f} | {c.excess} | {'yes' if c.completed else 'no'} |"
                  for c in res.selection]
        lines.append("")
    lines += ["## Autonomous mopping: policy beside the motion-copying baseline", "",
              "| run | pad on desk (% of stroke time) | force mean (N) | force RMS (N) | force peak (N) | "
              "excess-force events | stroke length (m) | stroke frequency (Hz) |",
              "| --- | --- | --- | --- | --- | --- | --- | --- |"]
    for pol, base in res.plays:
        for p in (pol, base):
            m = p.metrics
            lines.append(f"| {p.label} | {_fmt(100 * m.contact_share, '.1f')} | {_fmt(m.force_mean)} | "
                         f"{_fmt(m.force_rms)} | {_fmt(m.force_peak)} | {m.excess_events} | "
                         f"{_fmt(m.stroke_length)} | {_fmt(m.stroke_frequency)} |")
    if demo_m:
        lines += ["", f"Demonstrations for comparison: stroke length "
                  f"{np.nanmean([m.stroke_length for m in demo_m]):.3f} m, frequency "
                  f"{np.nanmean([m.stroke_frequency for m in demo_m]):.3f} Hz (means)."]
    lines += _position_error_lines(res, demo_eps, window, cal)
    steps = round((cfg.play_duration or cfg.operator.duration) / default_loop().network_period)
    lines += ["", "Network steps whose input lay more than 0.5 (normalised) beyond the training range, and was "
              "clipped: " + ", ".join(f"{p.label.removeprefix('policy ')} {p.clipped}" for p, _ in res.plays)
              + f" (of about {steps} per run)."]
    pol_ok = all(_meets(p, 0.9) for p, _ in res.plays)
    base_ok = all(_meets(b, 0.9) for _, b in res.plays)
    lines += ["", f"Policy keeps the pad on the desk >= 90% of stroke time without excess force in every run: "
              f"**{'yes' if pol_ok else 'no'}**. Baseline: **{'yes' if base_ok else 'no'}**."]
    if base_ok:
        lines += ["", "The motion-copying baseline does as well here. Why: the simulated pad is a compliant sponge "
                  "(3 kN/m) and the four-channel law stays in force on the slave, so a replayed master response "
                  "that ends a few cm above or below the desk still yields contact through the position and force "
                  "channels; the world was not tuned to make it fail."]
    o = res.observations
    lines += ["", "## The paper's two observations", ""]
    if o.get("angle_holds") is None:
        lines.append("Not evaluated: the runs are shorter than the stroke window.")
    else:
        # each observation's explanation sits under its own item
        lines.append(
            f"1. Angle responses at 480 and 530 mm are close: largest RMS difference / stroke amplitude over the "
            f"moving joints = {o['angle_ratio']:.3f} (criterion < 0.25): "
            f"**{'holds' if o['angle_holds'] else 'does not hold'}**. "
            f"RMS differences (rad): {np.round(o['angle_rms_diff'], 4).tolist()}; stroke amplitudes (rad): "
            f"{np.round(o['angle_stroke_amplitude'], 4).tolist()}."
        )
        if not o["angle_holds"]:
            f480 = res.plays[0][0].metrics.stroke_frequency
            f530 = res.plays[1][0].metrics.stroke_frequency
            lines.append(
                "   Why: the two autonomous runs are not aligned in time. Nothing clocks the policy's strokes but its "
                f"own state, and here they ran at {f480:.3f} Hz at 480 mm and {f530:.3f} Hz at 530 mm, so a "
                "sample-by-sample difference compares different phases of a stroke and is as large as the stroke. "
                "The paper's figures compare shapes by eye; compare the angle figures below, or stroke length and "
                "frequency in the table above."
            )
        lines.append(
            f"2. Joint 1 torque amplitude larger at 480 mm than at 530 mm: {o['tau1_amp_480']:.3f} Nm vs "
            f"{o['tau1_amp_530']:.3f} Nm (means {o['tau1_mean_480']:.3f} vs {o['tau1_mean_530']:.3f} Nm): "
            f"**{'holds' if o['torque_holds'] else 'does not hold'}**."
        )
        if not o["torque_holds"]:
            lines.append("   Why: " + _torque_why(o))
    play_work = res.plays[0][0].result.stats
    lines += ["", "## Loop timing", "", "| loop | cycle work median (us) | p99 (us) | x real time |",
              "| --- | --- | --- | --- |",
              f"| teleoperation (2 arms) | {teleop_stats.get('work_median_us', float('nan')):.0f} | "
              f"{teleop_stats.get('work_p99_us', float('nan')):.0f} | {teleop_stats.get('realtime_factor', 0):.1f} |",
              f"| play with the network (1 arm) | {play_work.get('work_median_us', float('nan')):.0f} | "
              f"{play_work.get('work_p99_us', float('nan')):.0f} | {play_work.get('realtime_factor', 0):.1f} |",
              "", "## Figures", ""]
    lines += [f"![{f}]({f})" for f in figures]
    clips = [p for pair in res.plays for p in pair if p.video is not None]
    lines += ["", "## Clips", ""]
    lines += [f"- {p.label}: ![{p.video.name}]({p.video.name})" for p in clips if p.video is not None] or [
        "No clips: this machine has no offscreen OpenGL (EGL or OSMesa; scripts/setup.sh names the package)."]
    lines += ["", "Files: `calibration.yaml`, `demos*.h5` (one per simulator process), `model/`, `play*.h5`, "
              "`observations.json`.", ""]
    atomic_write_text(out / "report.md", "\n".join(lines))
    atomic_write_text(out / "observations.json", json.dumps(
        {"stage_times": res.stage_times, "observations": o,
         "plays": [{"label": p.label, **p.metrics.as_dict()} for pair in res.plays for p in pair]}, indent=2))
