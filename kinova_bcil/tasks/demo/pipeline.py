"""`bcil demo`: the experiment's chain (tasks.demo.chain) once, with one seed, then the paper's play conditions
recorded with clips, and the report."""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

from kinova_bcil.tasks.demo.analysis import DemoResult, closest, observations
from kinova_bcil.tasks.demo.chain import (
    DemoFolder,
    Round,
    demonstrations,
    identify,
    il_chain,
    in_order,
    paper_conditions,
    policy_chain,
    run_here,
    run_step,
)
from kinova_bcil.tasks.demo.config import DemoConfig
from kinova_bcil.tasks.demo.plan import Progress, Rates, describe, measure, plan
from kinova_bcil.tasks.demo.report import figures, write_report
from kinova_bcil.tasks.demo.workers import (
    TICK,
    Emit,
    PlayJob,
    PlayRun,
    Tick,
    deal,
    gather,
    play_job,
    record_job,
    where,
)
from kinova_bcil.tasks.experiment import PlayReport
from kinova_bcil.tasks.schedule import Chain, Pool, Step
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
        # one pool of simulator processes for the whole run: each pays its imports once, not once a stage
        with Pool(cfg.workers, here=True) as pool:
            return _run_demo(out, cfg, emit, spec, rates, pool)
    finally:
        TICK.reset(token)


def _run_demo(out: Path, cfg: DemoConfig, emit: Emit, task: TaskSpec, rates: Rates | None, pool: Pool
              ) -> DemoResult:
    out.mkdir(parents=True, exist_ok=True)
    folder = DemoFolder(out)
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

    def execute(step: Step) -> list[Any]:  # one step of the chain, timed as the plan's stage it is
        t0 = time.perf_counter()
        got = run_step(step, pool, emit)
        finished(step.stage, t0)
        if res.progress is not None:
            emit(res.progress.eta_line())
        return got

    # 1. identify ----------------------------------------------------------------------------------------------
    emit(f"[1/5] identify: joints {cfg.identify_joints}, {cfg.identify_duration:.0f} s each")
    t0 = time.perf_counter()
    calibration = identify(folder, cfg, emit)
    finished("identify", t0)
    setup = ControlSetup.demo(calibration)

    # 2. record ------------------------------------------------------------------------------------------------
    lengths, _ = cfg.demonstrations()
    workers = min(cfg.workers, cfg.n_demos)
    emit(f"[2/5] record: {cfg.n_demos} demonstrations, mop {lengths[0]:.3f}-{lengths[-1]:.3f} m, "
         f"{workers} simulator process(es)")
    rec = demonstrations(folder, cfg, setup)
    reports = rec.reports(execute(Step(record_job, [(j,) for j in rec.jobs], "record", "record", stage="record")))
    teleop_stats = reports[0].stats
    demo_files = rec.files
    demo_eps = in_order(demo_files)
    res.demo_strokes = task.demonstration_strokes("pass", demo_eps)
    res.refs = references(task, demo_eps, f"the {len(demo_eps)} demonstrations of {out}")

    # 3. train, select, DAgger ---------------------------------------------------------------------------------
    emit(f"[3/5] train: LSTM {cfg.model.num_layers} x {cfg.model.hidden_size}, up to {cfg.train.max_epochs} epochs")
    chains: dict[str, Chain] = {"policy": policy_chain(folder, cfg, cfg.seed, demo_files, setup, task, res.refs,
                                                       emit)}
    if cfg.conventional_il:
        chains["il"] = il_chain(folder, cfg, cfg.seed, demo_files, emit)
    done = run_here(chains, execute)  # a step of each in turn: policy, conventional IL, then selection and DAgger
    rounds: list[Round] = done["policy"]
    il_path = done["il"].out_dir / "best.pt" if cfg.conventional_il else None
    for rd in rounds[:-1]:
        res.earlier_selection_runs += [(rd.round, e, p) for e, p in rd.selection.runs]
    last = rounds[-1]
    res.selection, res.selection_runs, res.selected = last.selection.candidates, last.selection.runs, \
        last.selection.selected
    res.dagger = [rd.dagger for rd in rounds if rd.dagger is not None]
    policy_path = last.selection.path
    tr = last.trained.result
    assert tr is not None  # the demo trains every time

    # 4. play --------------------------------------------------------------------------------------------------
    emit(f"[4/5] play ({policy_path.name}): policy, motion-copying baseline"
         f"{' and conventional IL' if il_path else ''} at {', '.join(n for n, _, _ in paper_conditions(cfg))}")
    t0 = time.perf_counter()
    l480, l530 = cfg.play_lengths
    runs: list[PlayRun] = []
    for (name, length, change), other in zip(paper_conditions(cfg), (l530, l480, l480), strict=True):
        k = closest(lengths, other)  # motion copying replays a demonstration made at the other length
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
    jobs = [(PlayJob(s.path, [runs[i] for i in s.indices], setup, cfg.seed, task),) for s in play_deal]
    got = run_step(Step(play_job, jobs, "play", "play", stage="play"), pool, emit)
    played = dict(zip(runs, gather(play_deal, got), strict=True))

    def of(method: str) -> list[PlayReport]:  # one run of `method` per condition, in the order of the conditions
        return [p for r, p in played.items() if r.method == method]

    res.plays = list(zip(of("policy"), of("baseline"), strict=True))
    res.il_plays = of("il")
    finished("play", t0)

    # 5. report ------------------------------------------------------------------------------------------------
    emit("[5/5] report")
    t0 = time.perf_counter()
    window = task.stroke_window
    near = (demo_eps[closest(lengths, l480)], demo_eps[closest(lengths, l530)])
    res.observations = observations(res.plays[0][0], res.plays[1][0], window, near)
    policy_runs = [where(play_deal, i) for i, r in enumerate(runs) if r.method == "policy"]
    figure_names = figures(out, policy_runs)
    finished("report", t0)
    res.stage_times["total"] = time.perf_counter() - t_all
    write_report(out, cfg, res, calibration, reports, tr, teleop_stats, figure_names, demo_eps, window)
    emit(f"report written to {out / 'report.md'} ({res.stage_times['total']:.0f} s in all)")
    return res


