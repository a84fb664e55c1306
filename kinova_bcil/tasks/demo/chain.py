"""The experiment as one chain of stages: identify, record, train, select, the DAgger rounds, and what plays.

`bcil demo` runs the chain once (one seed, then its own play stage and report: `pipeline`); `bcil evaluate` runs the
same chain for every seed. Both run it on one `schedule.Pool`: the demo a step at a time (`run_here`, its trainings
in this process to show their progress), the evaluation every seed's chain side by side. A chain is a generator of
`schedule.Step`s: it says which jobs to run and is resumed with their results, so whoever runs it trains and
selects the same model from the same recordings. The jobs are top-level functions of picklable arguments, each
taking `emit` last for its progress lines.
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Callable, Generator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from kinova_bcil.config import CalibrationConfig, TransportConfig, paper_calibration, save_yaml
from kinova_bcil.errors import BcilError
from kinova_bcil.fileio import atomic_write_bytes
from kinova_bcil.tasks.cycles import ShareSchedule
from kinova_bcil.tasks.demo.analysis import Candidate, run_entry
from kinova_bcil.tasks.demo.config import DemoConfig
from kinova_bcil.tasks.demo.workers import (
    TICK,
    PlayJob,
    PlayRun,
    RecordJob,
    Share,
    deal,
    gather,
    play_job,
    quiet,
    record_job,
)
from kinova_bcil.tasks.operator import OperatorConfig
from kinova_bcil.tasks.schedule import Chain, Pool, Step
from kinova_bcil.tasks.session import ControlSetup

if TYPE_CHECKING:
    from kinova_bcil.config import TrainConfig
    from kinova_bcil.learning.trainer import TrainResult
    from kinova_bcil.tasks.experiment import PlayReport
    from kinova_bcil.tasks.record import EpisodeReport
    from kinova_bcil.tasks.spec import Reference, TaskSpec

Emit = Callable[[str], None]
Condition = tuple[str, float, tuple[float, ...] | None]  # (name, mop length m, change (t s, length m, ramp s) or None)
POLICY, IL = "policy", "conventional IL"

# estimated seconds of one job on one core (a 4 x 200 training on the demo's 15 demonstrations, a 74 s run, one
# recorded episode): only the order in which a pool starts ready jobs depends on them
TRAIN_COST, PLAY_COST, RECORD_COST = 500.0, 10.0, 15.0


def paper_conditions(cfg: DemoConfig) -> list[Condition]:
    """The paper's three play conditions: the two mop lengths, and the first extended to the second during the run."""
    short, long_ = cfg.play_lengths
    return [(f"{1000 * short:.0f} mm", short, None), (f"{1000 * long_:.0f} mm", long_, None),
            (f"{1000 * short:.0f} -> {1000 * long_:.0f} mm", short, (cfg.change_time, long_, cfg.change_ramp))]


@dataclass(frozen=True)
class DemoFolder:
    """Where one run of the chain keeps its files: the calibration and demonstrations (shared by every seed), and
    each seed's recordings and models, named with `suffix` ("" for the demo, "_seed1" for an evaluation's seed 1)."""

    root: Path
    suffix: str = ""

    @property
    def calibration(self) -> Path:
        return self.root / "calibration.yaml"

    def recordings(self, stem: str, workers: int) -> list[Path]:
        """One file per simulator process: STEM.h5 with one, STEM_0.h5, STEM_1.h5, ... with several."""
        return ([self.root / f"{stem}.h5"] if workers == 1
                else [self.root / f"{stem}_{w}.h5" for w in range(workers)])

    def demos(self, workers: int) -> list[Path]:
        return self.recordings("demos", workers)

    def dagger(self, round_: int, workers: int) -> list[Path]:
        return self.recordings(f"dagger{round_}{self.suffix}", workers)

    def model(self, round_: int = 0) -> Path:
        """The policy's training folder: round 0 the first training, round r DAgger round r's."""
        return self.root / (f"model{self.suffix}" if round_ == 0 else f"model_dagger{round_}{self.suffix}")

    @property
    def il_model(self) -> Path:
        return self.root / f"model_il{self.suffix}"

    def for_seed(self, seed: int) -> DemoFolder:
        return DemoFolder(self.root, f"_seed{seed}")


# ---- identify and record ----------------------------------------------------------------------------------------

def identify(folder: DemoFolder, cfg: DemoConfig, emit: Emit) -> CalibrationConfig:
    """Identify the simulated arm's inertia, damping and gravity; the calibration goes into folder.calibration."""
    from kinova_bcil.calibration.excitation import ExcitationSpec
    from kinova_bcil.calibration.poses import PoseSpec
    from kinova_bcil.calibration.session import identify_gravity, identify_run, run_excitation, to_calibration
    from kinova_bcil.drivers.sim import registry
    from kinova_bcil.drivers.sim.config import SimConfig

    noise = 0.05
    registry.create("identify", SimConfig(tool="none", sensor_noise=[noise] * 6, seed=cfg.seed))
    try:
        spec = ExcitationSpec(duration=cfg.identify_duration)
        session = run_excitation(TransportConfig(channel="identify"), cfg.identify_joints, spec,
                                 poses=PoseSpec(poses=8))  # the fewest that keep the fit well posed: a short demo
        gravity = identify_gravity(session)
        fits = identify_run(session, gravity=gravity.torque)
        cal = to_calibration(session, fits, paper_calibration(), "j2n6s300 (simulated)", gravity=gravity)
    finally:
        registry.release("identify")
    save_yaml(cal, folder.calibration)
    for f in fits:
        emit(f"      joint {f.joint}: J = {f.J:.4f} kg m^2 (Table I {paper_calibration().inertia[f.joint]:.3f}), "
             f"D = {f.D:.3f} Nm s/rad, R^2 = {f.r2:.5f}")
    return cal


@dataclass(frozen=True)
class Recording:
    """One recording stage: its files and how its episodes were dealt to them (one job a file)."""

    files: list[Path]
    shares: list[Share]
    jobs: list[RecordJob]

    def reports(self, results: Sequence[list[EpisodeReport]]) -> list[EpisodeReport]:
        """The jobs' episode reports in the order of the episodes, named by file too when there are several (each
        file numbers its episodes from 0)."""
        several = len(self.files) > 1
        named = [[dataclasses.replace(r, name=f"{job.path.stem}/{r.name}") if several else r for r in done]
                 for job, done in zip(self.jobs, results, strict=True)]
        return gather(self.shares, named)


def recording(files: list[Path], lengths: Sequence[float], operators: Sequence[OperatorConfig], setup: ControlSetup,
              cfg: DemoConfig, slave_push: tuple[float, float] | None,
              shared: tuple[Path, float | ShareSchedule] | None) -> Recording:
    """Episodes dealt round-robin over `files` (one simulator process each), as RecordJobs.

    :param shared: DAgger: (policy checkpoint, its share of the slave's reference), or None"""
    shares = deal(len(lengths), files)
    jobs = [RecordJob(path, [lengths[i] for i in s.indices], [operators[i] for i in s.indices], setup, cfg.seed,
                      slave_push, shared)
            for s in shares if (path := s.path) is not None]
    return Recording(files, shares, jobs)


def demonstrations(folder: DemoFolder, cfg: DemoConfig, setup: ControlSetup) -> Recording:
    """The demonstrations cfg records (cfg.workers files), their earlier files removed."""
    lengths, operators = cfg.demonstrations()
    files = folder.demos(min(cfg.workers, cfg.n_demos))
    for f in [*files, folder.root / "demos.h5"]:
        f.unlink(missing_ok=True)  # the chain's own output from an earlier run; a user's recordings are never here
    return recording(files, lengths, operators, setup, cfg, cfg.slave_push, None)


def in_order(files: Sequence[Path]) -> list[Any]:
    """The recorded episodes of files dealt round-robin (`recording`), in the order they were planned; in file order
    when the files do not hold such a deal."""
    from kinova_bcil.recording.reader import read_episodes

    per_file = [read_episodes(f) for f in files]
    shares = deal(sum(len(e) for e in per_file), list(files))
    if [len(s.indices) for s in shares] != [len(e) for e in per_file]:
        return [ep for eps in per_file for ep in eps]
    return gather(shares, per_file)


# ---- train ------------------------------------------------------------------------------------------------------

def train_settings(cfg: DemoConfig, method: str, seed: int, round_: int = 0) -> TrainConfig:
    """The training of `method` in round `round_` (0: the first; r: DAgger round r's), as the recipe sets it."""
    tcfg = cfg.train.model_copy(update={"seed": seed, "snapshot_epochs": sorted(set(cfg.select_epochs))})
    if method == IL:
        return tcfg.model_copy(update={"snapshot_epochs": [], "max_epochs": cfg.il_max_epochs()})
    if round_ == 0:
        return tcfg
    dcfg = tcfg.model_copy(update={"snapshot_epochs": cfg.dagger_candidates()})
    if cfg.dagger_warm_epochs is not None:  # refine the policy that led the round, in its normalisers' units
        dcfg = dcfg.model_copy(update={"max_epochs": cfg.dagger_warm_epochs, "lr": tcfg.lr * cfg.dagger_warm_lr})
    return dcfg


@dataclass(frozen=True)
class Training:
    """One training job: `method`'s network on `files` into `out_dir`."""

    method: str  # POLICY or IL
    seed: int
    files: list[str]
    out_dir: Path
    round: int = 0  # 0: the first training; r: DAgger round r's
    init: Path | None = None  # a warm start: the checkpoint whose weights and normalisers to start from
    resume: bool = False  # keep or continue a training already in out_dir (`reuse`)


@dataclass(frozen=True)
class Trained:
    out_dir: Path
    reused: str  # what became of an earlier training in out_dir: "", "keep", "continue" or "retrain"
    result: TrainResult | None  # None when a finished training was kept


REUSED = {"keep": "kept the finished training already there", "continue": "continued the interrupted training",
          "retrain": "retrained: the model there was trained on other data or settings"}


def _reused(t: Trained, emit: Emit) -> None:
    if t.reused:
        emit(f"      {t.out_dir.name}: {REUSED[t.reused]}")


def reuse(ck: Any, data_fingerprint: str, demo: DemoConfig, tcfg: TrainConfig) -> str:
    """What `--resume` does with the checkpoint ck (last.pt) found in a training's folder: "keep" a finished
    training of the same data and settings, "continue" an interrupted one, "retrain" one of other data or settings.

    The settings are the model, the data preparation and the training's (all but device and CPU threads, which
    change the speed and the last bits of the float sums, not what is learnt); code changes between the two runs are
    not seen.
    """
    def same_train(a: TrainConfig) -> bool:
        return bool(a.model_dump(exclude={"device", "threads"}) == tcfg.model_dump(exclude={"device", "threads"}))

    if (ck.fingerprint != data_fingerprint or ck.model_cfg != demo.model or ck.data_cfg != demo.data
            or not same_train(ck.train_cfg)):
        return "retrain"
    return "keep" if ck.epoch >= tcfg.max_epochs or ck.bad_epochs >= tcfg.patience else "continue"


def train_job(t: Training, cfg: DemoConfig, emit: Emit = quiet) -> Trained:
    """Train one network as the chain does (`train_settings`); the trainer's lines go to emit.

    Its CPU threads are cfg.train.threads (None: torch's default, as `bcil demo` trains) wherever it runs: the
    thread count changes the float sums, so a pool's training is the demo's to the bit only at the same count."""
    from kinova_bcil.learning.dataset import fingerprint, load_episodes
    from kinova_bcil.learning.trainer import load_checkpoint, train
    from kinova_bcil.tasks.baselines import slave_only

    tcfg = train_settings(cfg, t.method, t.seed, t.round)
    fp, last = fingerprint(t.files), t.out_dir / "last.pt"
    what = reuse(load_checkpoint(last), fp, cfg, tcfg) if t.resume and last.is_file() else ""
    if what == "keep":
        return Trained(t.out_dir, what, None)
    eps = load_episodes(t.files)
    if t.method == IL:
        eps = slave_only(eps)
    prefix = "      IL " if t.method == IL else (f"      DAgger {t.round} " if t.round else "      ")
    tr = train(eps, t.out_dir, cfg.model, cfg.data, tcfg, files=t.files, data_fingerprint=fp,
               resume=what == "continue", force=what != "continue", progress=lambda s: emit(prefix + s),
               tick=TICK.get() if t.method == POLICY else None, init=t.init if what != "continue" else None)
    return Trained(t.out_dir, what, tr)


# ---- select -----------------------------------------------------------------------------------------------------

def play_one(run: PlayRun, setup: ControlSetup, seed: int, task: TaskSpec, emit: Emit = quiet) -> PlayReport:
    """One closed-loop run, recorded nowhere."""
    (pr,) = play_job(PlayJob(None, [run], setup, seed, task), emit)
    return pr


@dataclass
class Selection:
    """The checkpoint one training plays, and the closed-loop runs that chose it (none without a choice)."""

    path: Path
    selected: str = "best.pt"  # "epoch 12", or best.pt without a choice to make
    candidates: list[Candidate] = field(default_factory=list)
    runs: list[tuple[int, PlayReport]] = field(default_factory=list)  # (epoch, run)


def choose(model_dir: Path, candidates: Sequence[Candidate]) -> tuple[Path, Candidate]:
    """The best candidate by `Candidate.rank`, its snapshot copied to model_dir/selected.pt (what is played)."""
    best = max(candidates, key=Candidate.rank)
    chosen = model_dir / "selected.pt"
    atomic_write_bytes(chosen, (model_dir / f"epoch_{best.epoch:03d}.pt").read_bytes())
    return chosen, best


def select(model_dir: Path, epochs: Sequence[int], cfg: DemoConfig, setup: ControlSetup, seed: int, task: TaskSpec,
           refs: Mapping[str, Reference], emit: Emit, rest: float = 0.0, stage: str = "select"
           ) -> Generator[Step, list[Any], Selection]:
    """The checkpoint to play: of `epochs`, the one whose closed-loop selection runs (cfg.select_lengths and the
    cfg.select_change run) most often meet the play condition (the task's pass mark against the demonstrations'
    strokes, refs), safely (no excess-force event, no stop); the mean stroke count, then the mean share of stroke
    time with the pad down break ties (`Candidate.rank`). best.pt when there is nothing to choose from.

    This is model selection by rollouts (as robomimic does), on mop lengths the report does not play at, so the
    reported runs stay out of the choice.

    :param rest: estimated seconds of the chain's work after the selection"""
    cands = [(e, model_dir / f"epoch_{e:03d}.pt") for e in sorted(set(epochs))]
    cands = [(e, p) for e, p in cands if p.exists()]
    plan = cfg.selection_runs()
    if len(cands) < 2 or not plan:
        return Selection(model_dir / "best.pt")
    emit(f"      select: epochs {[e for e, _ in cands]} by closed-loop runs at {', '.join(n for n, _, _ in plan)}")
    runs = [PlayRun(f"select epoch {e} at {name}", "policy", L, change, checkpoint=p, condition=name, epoch=e)
            for e, p in cands for name, L, change in plan]
    got: list[PlayReport] = yield Step(play_one, [(r, setup, seed, task) for r in runs],
                                       f"{model_dir.name}: select", "select", PLAY_COST, rest, stage=stage)
    played = list(zip(runs, got, strict=True))
    sel = Selection(model_dir / "best.pt")
    for e, _ in cands:
        mine = [p for r, p in played if r.epoch == e]
        sel.runs += [(e, p) for p in mine]
        sel.candidates.append(Candidate.of(e, [run_entry(p, "selection", seed, task, refs) for p in mine]))
    sel.path, best = choose(model_dir, sel.candidates)
    sel.selected = f"epoch {best.epoch}"
    emit(f"      selected epoch {best.epoch}: {best.met} of {len(plan)} runs meet the play condition, "
         f"{best.strokes_mean:.1f} strokes and the pad on the desk {100 * best.contact_mean:.1f}% of stroke time on "
         f"average, {best.excess} excess-force events")
    return sel


# ---- the chains -------------------------------------------------------------------------------------------------

@dataclass
class Round:
    """One training of the policy and its selection: round 0 the first, round r DAgger round r's."""

    round: int
    model_dir: Path
    trained: Trained
    selection: Selection
    dagger: dict[str, Any] | None = None  # DAgger's recordings, summed up (metrics.json's "dagger")
    files: list[Path] = field(default_factory=list)  # DAgger's recordings


def policy_costs(cfg: DemoConfig) -> list[float]:
    """Estimated seconds of each step of the policy's chain, in order (a pool starts the longest chain first)."""
    n = len(cfg.dagger_demonstrations(1)[0]) if cfg.dagger_rounds else 0  # recordings a round
    costs = [TRAIN_COST, PLAY_COST]
    for r in range(1, cfg.dagger_rounds + 1):
        costs += [RECORD_COST * n, TRAIN_COST * (1 + r * n / max(cfg.n_demos, 1)), PLAY_COST]
    return costs


def policy_chain(folder: DemoFolder, cfg: DemoConfig, seed: int, demos: Sequence[Path], setup: ControlSetup,
                 task: TaskSpec, refs: Mapping[str, Reference], emit: Emit, *, resume: bool = False,
                 after: float = 0.0, kept: Callable[..., bool] | None = None,
                 ) -> Generator[Step, list[Any], list[Round]]:
    """Train the policy, select its checkpoint, then cfg.dagger_rounds rounds of DAgger: the selected policy leads
    its share of the slave in new recordings, the network trains on every recording so far (anew, or warm-started
    from the leader: cfg.dagger_warm_epochs) and is selected again. Returns every round; the last one's selection
    is what plays.

    :param after: estimated seconds of the work after the chain (its play)
    :param kept: kept(path, leader, lengths, operators, schedule) says a DAgger file already holds the round as it
        would be recorded (`evaluate.led_by`, with --resume), so it is not recorded again"""
    steps = iter(policy_costs(cfg))
    left = [*policy_costs(cfg), after]

    def cost() -> tuple[float, float]:  # the next step's own cost and the chain's after it
        c = next(steps)
        left.pop(0)
        return c, sum(left)

    names = [str(f) for f in demos]
    m = folder.model(0)
    c, rest = cost()
    (trained,) = yield Step(train_job, [(Training(POLICY, seed, names, m, resume=resume), cfg)],
                            f"{m.name}: train policy", "train", c, rest, stage="train")
    _reused(trained, emit)
    sel = yield from select(m, cfg.select_epochs, cfg, setup, seed, task, refs, emit, cost()[1])
    rounds = [Round(0, m, trained, sel)]
    files = list(demos)
    schedule = cfg.dagger_schedule()
    for r in range(1, cfg.dagger_rounds + 1):
        leader = rounds[-1].selection
        dl, dops = cfg.dagger_demonstrations(r)
        emit(f"      DAgger round {r}: {len(dl)} demonstrations with {leader.path.parent.name}/{leader.path.name} "
             f"leading {100 * cfg.dagger_share:.0f}% of the slave's reference"
             + (f" ({100 * cfg.dagger_reach_share:.0f}% while reaching)" if cfg.dagger_reach_share is not None else ""))
        paths = folder.dagger(r, min(cfg.workers, len(dl)))
        rec = recording(paths, dl, dops, setup, cfg, None, (leader.path, schedule))
        c, rest = cost()
        if kept is not None and all(kept(j.path, leader.path, j.lengths, j.operators, schedule) for j in rec.jobs):
            emit(f"      {', '.join(p.name for p in paths)}: kept the recording already there (the same leader, "
                 "operators and share)")
            reports: list[EpisodeReport] = []
        else:
            for f in [*paths, folder.root / f"dagger{r}{folder.suffix}.h5"]:
                f.unlink(missing_ok=True)  # the chain's own output from an earlier run
            got = yield Step(record_job, [(j,) for j in rec.jobs], f"{folder.model(r).name}: DAgger {r} record",
                             "DAgger record", c, rest, stage=f"DAgger {r}: record")
            reports = rec.reports(got)
        files += paths
        m = folder.model(r)
        init = None
        if cfg.dagger_warm_epochs is not None:
            init = leader.path
            emit(f"      DAgger {r}: warm start from {leader.path.parent.name}/{leader.path.name}, "
                 f"{cfg.dagger_warm_epochs} epochs at {cfg.dagger_warm_lr:g} x the learning rate")
        c, rest = cost()
        (trained,) = yield Step(train_job, [(Training(POLICY, seed, [str(f) for f in files], m, r, init, resume), cfg)],
                                f"{m.name}: DAgger {r} train", "DAgger train", c, rest, stage=f"DAgger {r}: train")
        _reused(trained, emit)
        dagger = {"round": r, "episodes": len(dl), "share": cfg.dagger_share,
                  "warm_start": cfg.dagger_warm_epochs is not None, "epochs": cfg.dagger_epochs(),
                  "reach_share": cfg.dagger_reach_share,
                  "guide": Path(os.path.relpath(leader.path, folder.root)).as_posix(),  # the report moves whole
                  "guide_selected": leader.selected}
        if reports:
            dagger |= {"contact_share_mean": float(np.mean([d.contact_share for d in reports])),
                       "rms_error_max_mrad": 1000 * max(d.rms_error_max for d in reports)}
        sel = yield from select(m, cfg.dagger_candidates(), cfg, setup, seed, task, refs, emit, cost()[1])
        rounds.append(Round(r, m, trained, sel, dagger, paths))
    return rounds


def il_chain(folder: DemoFolder, cfg: DemoConfig, seed: int, demos: Sequence[Path], emit: Emit, *,
             resume: bool = False, after: float = 0.0
             ) -> Generator[Step, list[Any], Trained]:
    """Conventional imitation learning: the same network on the slave's responses alone; best.pt plays."""
    emit("      conventional imitation learning: the same network on the slave's responses alone")
    m = folder.il_model
    (trained,) = yield Step(train_job, [(Training(IL, seed, [str(f) for f in demos], m, resume=resume), cfg)],
                            f"{m.name}: train conventional IL", "train", TRAIN_COST, after,
                            stage="train conventional IL")
    _reused(trained, emit)
    return trained


# ---- running a chain here ---------------------------------------------------------------------------------------

def _items(job: tuple[Any, ...]) -> int:
    """How many progress lines a job says: one a recorded episode or played run."""
    first: Any = job[0] if job else None
    return int(first.items()) if hasattr(first, "items") else 1


def run_step(step: Step, pool: Pool, emit: Emit) -> list[Any]:
    """A step's jobs with their progress lines: a training in this process (its epochs and progress bar shown), the
    simulator's jobs on the pool's processes (a line and a tick each episode or run).

    :raises BcilError: a simulator job raised (the step and the error, in one line) or a worker process died"""
    if step.fn is train_job:
        return [step.fn(*job, emit=emit) for job in step.jobs]
    tick, total, done = TICK.get(), sum(_items(j) for j in step.jobs), 0
    what = "episodes" if step.fn is record_job else "runs"

    def say(line: str) -> None:
        nonlocal done
        emit(line)
        done += 1
        if tick is not None:
            tick(what, min(done, total), total)

    try:
        return pool.map(step.fn, step.jobs, quiet, step.what, step.kind, lines=say)
    except BcilError as e:  # already one line for a user: the step it stopped goes before it
        raise BcilError(f"{step.what}: {e}") from None
    except Exception as e:  # a job's error, in one line with the step it stopped
        raise BcilError(f"{step.what}: {type(e).__name__}: {e}") from None


def run_here(chains: Mapping[Any, Chain], execute: Callable[[Step], list[Any]]) -> dict[Any, Any]:
    """Run the chains one step at a time, a step of each in turn (the order they are given), each step by
    execute; each chain's return value by its key."""
    pending: dict[Any, list[Any] | None] = dict.fromkeys(chains)
    done: dict[Any, Any] = {}
    while pending:
        for key in list(pending):
            gen = chains[key]
            value = pending[key]
            try:
                step = next(gen) if value is None else gen.send(value)
            except StopIteration as stop:
                done[key] = stop.value
                del pending[key]
                continue
            pending[key] = execute(step) if step.jobs else []
    return done
