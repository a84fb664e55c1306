"""The demo's pipeline: identify, record, train, select a checkpoint, play, report."""

from __future__ import annotations

import dataclasses
import functools
import os
import time
from pathlib import Path

import numpy as np

from kinova_bcil.config import (
    CalibrationConfig,
    TransportConfig,
    paper_calibration,
    save_yaml,
)
from kinova_bcil.fileio import atomic_write_bytes
from kinova_bcil.tasks.cycles import ShareSchedule
from kinova_bcil.tasks.demo.analysis import Candidate, DemoResult, closest, observations, run_entry
from kinova_bcil.tasks.demo.config import DemoConfig
from kinova_bcil.tasks.demo.plan import Progress, Rates, describe, measure, plan
from kinova_bcil.tasks.demo.report import figures, write_report
from kinova_bcil.tasks.demo.workers import (
    TICK,
    Emit,
    PlayRun,
    RecordJob,
    Share,
    Tick,
    deal,
    gather,
    map_in_processes,
    play_shares,
    record_job,
    where,
)
from kinova_bcil.tasks.experiment import PlayReport
from kinova_bcil.tasks.operator import OperatorConfig
from kinova_bcil.tasks.record import EpisodeReport
from kinova_bcil.tasks.session import ControlSetup
from kinova_bcil.tasks.spec import TaskSpec, load_task, references


def run_demo(out: Path, cfg: DemoConfig, emit: Emit = print, tick: Tick | None = None,
             task: TaskSpec | None = None, rates: Rates | None = None) -> DemoResult:
    """Run the demo into `out`; `emit` gets the progress lines, `tick` (what, done, total) for progress bars.

    :param task: the pass mark the selection and the reported runs are judged by (None: data/task_mopping.yaml)
    :param rates: this machine's speeds for the plan's ETA (None: measured first, a few seconds)
    :raises ConfigError: the task spec's demonstrations are not the ones cfg records (before anything runs)"""
    spec = task or load_task()
    spec.check_demo(cfg.operator.duration, cfg.change_time)
    token = TICK.set(tick)
    try:
        return _run_demo(out, cfg, emit, spec, rates)
    finally:
        TICK.reset(token)


def _run_demo(out: Path, cfg: DemoConfig, emit: Emit, task: TaskSpec, rates: Rates | None) -> DemoResult:
    out.mkdir(parents=True, exist_ok=True)
    res = DemoResult(out, task=task)
    emit(f"      {task.title()}: {task.play_duration:g} s runs, strokes in {task.stroke_window[0]:g}-"
         f"{task.stroke_window[1]:g} s")
    t_all = time.perf_counter()
    if rates is None:
        emit("      measuring this machine for the plan ...")
        rates = measure(cfg)
    stages = plan(cfg, task, rates)
    for line in describe(stages, rates, cfg.recipe):
        emit(line)
    res.progress = Progress(stages, t0=t_all)

    def finished(name: str, t0: float) -> None:
        res.stage_times[name] = res.stage_times.get(name, 0.0) + time.perf_counter() - t0
        if res.progress is not None:
            res.progress.done(name, time.perf_counter() - t0)

    # 1. identify ----------------------------------------------------------------------------------------------
    emit(f"[1/5] identify: joints {cfg.identify_joints}, {cfg.identify_duration:.0f} s each")
    t0 = time.perf_counter()
    calibration = identify(out, cfg, emit)
    finished("identify", t0)
    setup = ControlSetup.demo(calibration)

    # 2. record ------------------------------------------------------------------------------------------------
    lengths, operators = cfg.demonstrations()
    workers = min(cfg.workers, cfg.n_demos)
    emit(f"[2/5] record: {cfg.n_demos} demonstrations, mop {lengths[0]:.3f}-{lengths[-1]:.3f} m, "
         f"{workers} simulator process(es)")
    t0 = time.perf_counter()
    demo_files, shares, reports = record(out, "demos", lengths, operators, setup, cfg, cfg.slave_push, None, emit)
    finished("record", t0)
    emit(res.progress.eta_line())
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
               files=[str(f) for f in demo_files], data_fingerprint=fingerprint(demo_files), force=True,
               progress=lambda s: emit("      " + s), tick=TICK.get())
    finished("train", t0)
    emit(res.progress.eta_line())
    il_path = None
    if cfg.conventional_il:
        from kinova_bcil.tasks.baselines import slave_only

        emit("      conventional imitation learning: the same network on the slave's responses alone")
        t0 = time.perf_counter()
        il_dir = out / "model_il"
        il_cfg = tcfg.model_copy(update={"snapshot_epochs": [], "max_epochs": cfg.il_max_epochs()})
        train(slave_only(eps), il_dir, cfg.model, cfg.data, il_cfg,
              files=[str(f) for f in demo_files], data_fingerprint=fingerprint(demo_files), force=True,
              progress=lambda s: emit("      IL " + s))
        il_path = il_dir / "best.pt"
        finished("train conventional IL", t0)
        emit(res.progress.eta_line())

    from kinova_bcil.recording.reader import read_episodes

    window = task.stroke_window
    demo_eps = gather(shares, [read_episodes(f) for f in demo_files])
    res.demo_strokes = task.demonstration_strokes("pass", demo_eps)
    res.refs = references(task, demo_eps, f"the {len(demo_eps)} demonstrations of {out}")
    policy_path = select(model_dir, cfg.select_epochs, cfg, res, setup, emit)
    emit(res.progress.eta_line())
    train_files = list(demo_files)
    for r in range(1, cfg.dagger_rounds + 1):
        dl, dops = cfg.dagger_demonstrations(r)
        n = len(dl)
        emit(f"      DAgger round {r}: {n} demonstrations with {policy_path.parent.name}/{policy_path.name} leading "
             f"{100 * cfg.dagger_share:.0f}% of the slave's reference"
             + (f" ({100 * cfg.dagger_reach_share:.0f}% while reaching)" if cfg.dagger_reach_share is not None else ""))
        t0 = time.perf_counter()
        files, _, dreports = record(out, f"dagger{r}", dl, dops, setup, cfg, None, (policy_path, cfg.dagger_schedule()),
                                    emit)
        finished(f"DAgger {r}: record", t0)
        train_files += files
        t0 = time.perf_counter()
        model_dir = out / f"model_dagger{r}"
        dcfg, init = tcfg.model_copy(update={"snapshot_epochs": cfg.dagger_candidates()}), None
        if cfg.dagger_warm_epochs is not None:  # refine the policy that led the round, in its normalisers' units
            dcfg = dcfg.model_copy(update={"max_epochs": cfg.dagger_warm_epochs, "lr": tcfg.lr * cfg.dagger_warm_lr})
            init = policy_path
            emit(f"      DAgger {r}: warm start from {policy_path.parent.name}/{policy_path.name}, "
                 f"{cfg.dagger_warm_epochs} epochs at {cfg.dagger_warm_lr:g} x the learning rate")
        tr = train(load_episodes(train_files), model_dir, cfg.model, cfg.data, dcfg,
                   files=[str(f) for f in train_files], data_fingerprint=fingerprint(train_files), force=True,
                   progress=functools.partial(_prefixed, emit, f"      DAgger {r} "), tick=TICK.get(), init=init)
        finished(f"DAgger {r}: train", t0)
        emit(res.progress.eta_line())
        res.dagger.append({"round": r, "episodes": n, "share": cfg.dagger_share,
                           "warm_start": cfg.dagger_warm_epochs is not None, "epochs": dcfg.max_epochs,
                           "reach_share": cfg.dagger_reach_share,
                           "guide": Path(os.path.relpath(policy_path, out)).as_posix(),  # the report moves whole
                           "guide_selected": res.selected,
                           "contact_share_mean": float(np.mean([d.contact_share for d in dreports])),
                           "rms_error_max_mrad": 1000 * max(d.rms_error_max for d in dreports)})
        res.earlier_selection_runs += [(r - 1, e, p) for e, p in res.selection_runs]
        res.selection, res.selection_runs = [], []
        policy_path = select(model_dir, cfg.dagger_candidates(), cfg, res, setup, emit)
        emit(res.progress.eta_line())

    # 4. play --------------------------------------------------------------------------------------------------
    emit(f"[4/5] play ({policy_path.name}): policy, motion-copying baseline"
         f"{' and conventional IL' if il_path else ''} at 480 mm, 530 mm, and 480 -> 530 mm")
    t0 = time.perf_counter()
    l480, l530 = cfg.play_lengths
    conditions = [
        ("480 mm", l480, None, closest(lengths, l530)),
        ("530 mm", l530, None, closest(lengths, l480)),
        ("480 -> 530 mm", l480, (cfg.change_time, l530, cfg.change_ramp), closest(lengths, l480)),
    ]
    runs: list[PlayRun] = []
    for name, length, change, k in conditions:
        ep = demo_eps[k]
        runs.append(PlayRun(f"policy {name}", "policy", length, change, checkpoint=policy_path, condition=name))
        runs.append(PlayRun(f"baseline {name} (replays demonstration {k}, recorded at {ep.mop_length * 1000:.0f} mm)",
                            "baseline", length, change, replay=(ep.master.theta, ep.master.dtheta, ep.master.tau),
                            condition=name))
        if il_path is not None:
            runs.append(PlayRun(f"conventional IL {name}", "il", length, change, checkpoint=il_path, condition=name))
    pworkers = min(cfg.workers, len(runs))
    play_files = [out / (f"play_{w}.h5" if pworkers > 1 else "play.h5") for w in range(pworkers)]
    for f in [*play_files, out / "play.h5"]:
        if f.exists():
            f.unlink()
    play_deal = deal(len(runs), play_files)
    played = dict(zip(runs, play_shares(play_deal, runs, setup, cfg.seed, task, emit), strict=True))

    def of(method: str) -> list[PlayReport]:  # one run of `method` per condition, in the order of the conditions
        return [p for r, p in played.items() if r.method == method]

    res.plays = list(zip(of("policy"), of("baseline"), strict=True))
    res.il_plays = of("il")
    finished("play", t0)

    # 5. report ------------------------------------------------------------------------------------------------
    emit("[5/5] report")
    t0 = time.perf_counter()
    near = (demo_eps[closest(lengths, l480)], demo_eps[closest(lengths, l530)])
    res.observations = observations(res.plays[0][0], res.plays[1][0], window, near)
    policy_runs = [where(play_deal, i) for i, r in enumerate(runs) if r.method == "policy"]
    figure_names = figures(out, policy_runs)
    finished("report", t0)
    res.stage_times["total"] = time.perf_counter() - t_all
    write_report(out, cfg, res, calibration, reports, tr, teleop_stats, figure_names, demo_eps, window)
    emit(f"report written to {out / 'report.md'} ({res.stage_times['total']:.0f} s in all)")
    return res


def identify(out: Path, cfg: DemoConfig, emit: Emit) -> CalibrationConfig:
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
    save_yaml(cal, out / "calibration.yaml")
    for f in fits:
        emit(f"      joint {f.joint}: J = {f.J:.4f} kg m^2 (Table I {paper_calibration().inertia[f.joint]:.3f}), "
             f"D = {f.D:.3f} Nm s/rad, R^2 = {f.r2:.5f}")
    return cal


def _prefixed(emit: Emit, prefix: str, text: str) -> None:
    emit(prefix + text)


def record(out: Path, stem: str, lengths: list[float], operators: list[OperatorConfig], setup: ControlSetup,
           cfg: DemoConfig, slave_push: tuple[float, float] | None,
           shared: tuple[Path, float | ShareSchedule] | None, emit: Emit
           ) -> tuple[list[Path], list[Share], list[EpisodeReport]]:
    """Record len(lengths) demonstrations in cfg.workers processes into out/STEM_W.h5 (out/STEM.h5 with one).

    :param shared: DAgger: (policy checkpoint, its share of the slave's reference), or None
    :returns: the files, how the episodes were dealt to them, and every episode's report in order"""
    workers = min(cfg.workers, len(lengths))
    files = [out / (f"{stem}_{w}.h5" if workers > 1 else f"{stem}.h5") for w in range(workers)]
    for f in [*files, out / f"{stem}.h5"]:
        if f.exists():
            f.unlink()  # the demo's own output from an earlier run; a user's recordings are never in out/
    shares = deal(len(lengths), files)
    jobs = [RecordJob(path, [lengths[i] for i in share.indices], [operators[i] for i in share.indices], setup,
                      cfg.seed, slave_push, shared)
            for share in shares if (path := share.path) is not None]
    # each file numbers its episodes from 0: with several files, name the file too
    named = [[dataclasses.replace(r, name=f"{job.path.stem}/{r.name}") if workers > 1 else r for r in done]
             for job, done in zip(jobs, map_in_processes(record_job, jobs, emit, "episodes"), strict=True)]
    return files, shares, gather(shares, named)


def select(model_dir: Path, epochs: list[int], cfg: DemoConfig, res: DemoResult, setup: ControlSetup,
           emit: Emit) -> Path:
    """The checkpoint to play: of `epochs`, the one whose closed-loop selection runs (cfg.select_lengths
    and the cfg.select_change run) most often meet the play condition (res.task's pass mark against the
    demonstrations' strokes, res.refs), safely (no excess-force event, no stop); the mean stroke count, then the
    mean share of stroke time with the pad down break ties. best.pt when there is nothing to choose from.

    This is model selection by rollouts (as robomimic does), on mop lengths the report does not play at, so the
    reported runs stay out of the choice."""
    cands = [(e, model_dir / f"epoch_{e:03d}.pt") for e in sorted(set(epochs))]
    cands = [(e, p) for e, p in cands if p.exists()]
    plan = cfg.selection_runs()
    if len(cands) < 2 or not plan:
        return model_dir / "best.pt"
    emit(f"      select: epochs {[e for e, _ in cands]} by closed-loop runs at {', '.join(n for n, _, _ in plan)}")
    t0 = time.perf_counter()
    runs = [PlayRun(f"select epoch {e} at {name}", "policy", L, change, checkpoint=p, condition=name, epoch=e)
            for e, p in cands for name, L, change in plan]
    played = list(zip(runs, play_shares(deal(len(runs), [None] * min(cfg.workers, len(runs))), runs, setup,
                                        cfg.seed, res.task, emit), strict=True))
    n = len(plan)
    for e, _ in cands:
        mine = [p for r, p in played if r.epoch == e]
        res.selection_runs += [(e, p) for p in mine]
        res.selection.append(Candidate.of(e, [run_entry(p, "selection", cfg.seed, res.task, res.refs)
                                              for p in mine]))
    best = max(res.selection, key=Candidate.rank)
    chosen = model_dir / "selected.pt"
    atomic_write_bytes(chosen, (model_dir / f"epoch_{best.epoch:03d}.pt").read_bytes())
    res.selected = f"epoch {best.epoch}"
    res.stage_times["select"] = res.stage_times.get("select", 0.0) + time.perf_counter() - t0
    if res.progress is not None:
        res.progress.done("select", time.perf_counter() - t0)
    emit(f"      selected epoch {best.epoch}: {best.met} of {n} runs meet the play condition, "
         f"{best.strokes_mean:.1f} strokes and the pad on the desk {100 * best.contact_mean:.1f}% of stroke time on "
         f"average, {best.excess} excess-force events")
    return chosen
