"""`bcil evaluate`: statistics over training seeds, not one draw.

On one set of demonstrations it trains K seeds of the policy and of the conventional-IL baseline, chooses each
policy's checkpoint by the demo's closed-loop selection runs, then plays every method and seed at a sweep of mop
lengths and at length changes both ways; motion copying replays, per "seed", another demonstration made at a
different length. Every training and every run is an independent job, run on a standard process pool
(concurrent.futures) or, with `ray_address`, on a Ray cluster. The result: evaluate.json (every run's figures, as
the demo's metrics.json), evaluate.md (per condition and method, mean and range over seeds) and a figure of success
against mop length.
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Callable, Iterable, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from pathlib import Path
from typing import Any

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from kinova_bcil.errors import BcilError
from kinova_bcil.fileio import atomic_write_text
from kinova_bcil.tasks.demo import DemoConfig
from kinova_bcil.tasks.demo.workers import PlayRun, RecordJob, record_job

Emit = Callable[[str], None]
METHODS = ("policy", "motion copying", "conventional IL")
Change = tuple[float, float]  # mop length before and after the change (m)


class EvaluateConfig(BaseModel):
    """What `bcil evaluate` trains and plays; demo holds the sizes of every stage (DemoConfig)."""

    model_config = ConfigDict(extra="forbid")

    seeds: int = Field(default=3, ge=1, le=50, description="training seeds K (1)")
    lengths: list[float] = Field(
        default_factory=lambda: [round(0.44 + 0.01 * i, 3) for i in range(15)],
        description="mop lengths of the sweep (m): 0.44-0.58 in 10 mm steps, beyond the demonstrations' 0.46-0.55",
    )
    changes: list[Change] = Field(
        default=[(0.48, 0.53), (0.53, 0.48)],
        description="length changes during a run, from -> to (m), at demo.change_time: extended and shortened",
    )
    methods: list[str] = Field(default=list(METHODS), description="what to play, of " + ", ".join(METHODS))
    demo: DemoConfig = Field(default_factory=DemoConfig, description="identify, record, train and select sizes")
    workers: int = Field(default=2, ge=1, le=64, description="processes of the local pool (1)")

    @staticmethod
    def quick() -> EvaluateConfig:
        """Seconds, not hours: two seeds of a tiny network, one length and one change each way."""
        d = DemoConfig.quick().model_copy(update={"select_epochs": [], "select_lengths": [], "select_change": None})
        return EvaluateConfig(seeds=2, lengths=[0.5], changes=[(0.48, 0.53), (0.53, 0.48)], demo=d)


def _conditions(cfg: EvaluateConfig) -> list[tuple[str, float, tuple[float, ...] | None]]:
    d = cfg.demo
    out: list[tuple[str, float, tuple[float, ...] | None]] = [(f"{1000 * L:.0f} mm", L, None) for L in cfg.lengths]
    out += [(f"{1000 * a:.0f} -> {1000 * b:.0f} mm", a, (d.change_time, b, d.change_ramp)) for a, b in cfg.changes]
    return out


# ---- jobs: top-level functions of picklable arguments, the same on a local pool and on Ray ----------------------

def _train_job(method: str, seed: int, files: list[str], out_dir: str, demo: DemoConfig) -> str:
    import torch

    from kinova_bcil.learning.dataset import fingerprint, load_episodes
    from kinova_bcil.learning.trainer import train
    from kinova_bcil.tasks.baselines import slave_only

    torch.set_num_threads(1)  # the pool runs one job per core
    eps = load_episodes(files)
    if method == "conventional IL":
        eps, snaps = slave_only(eps), []
    else:
        snaps = sorted(set(demo.select_epochs))
    tcfg = demo.train.model_copy(update={"seed": seed, "snapshot_epochs": snaps})
    train(eps, out_dir, demo.model, demo.data, tcfg, files=files, data_fingerprint=fingerprint(files))
    return out_dir


def _play_job(run: PlayRun, setup: Any, seed: int, duration: float, window: tuple[float, float],
              ref: tuple[float, float], demo: DemoConfig, extra: dict[str, Any]) -> dict[str, Any]:
    from kinova_bcil.tasks.demo import run_entry
    from kinova_bcil.tasks.demo.workers import PlayJob, play_job

    (pr,) = play_job(PlayJob(None, [run], setup, seed, duration, window), lambda _text: None)
    return run_entry(pr, "evaluate", seed, demo.condition(), ref, **extra)


class Pool:
    """Independent jobs on a local process pool or on a Ray cluster; results in submission order."""

    def __init__(self, workers: int, ray_address: str | None = None) -> None:
        self.ray = None
        self.workers = workers
        if ray_address is not None:
            try:
                import ray
            except ImportError:
                raise BcilError("--ray needs Ray: pip install 'kinova-bcil[ray]'") from None
            ray.init(address=ray_address, ignore_reinit_error=True)
            self.ray = ray

    def map(self, fn: Callable[..., Any], jobs: Sequence[tuple[Any, ...]], emit: Emit, what: str) -> list[Any]:
        t0 = time.perf_counter()
        out: list[Any] = [None] * len(jobs)
        if self.ray is not None:
            remote = self.ray.remote(fn)
            refs = [remote.remote(*j) for j in jobs]
            pending = list(refs)
            while pending:
                done, pending = self.ray.wait(pending, num_returns=1)
                out[refs.index(done[0])] = self.ray.get(done[0])
                emit(f"      {what}: {len(jobs) - len(pending)} of {len(jobs)} ({time.perf_counter() - t0:.0f} s)")
            return out
        import multiprocessing as mp

        # spawned: each simulator process starts with a fresh registry and no inherited locks
        from concurrent.futures.process import BrokenProcessPool

        try:
            with ProcessPoolExecutor(min(self.workers, len(jobs)) or 1, mp_context=mp.get_context("spawn")) as ex:
                futs = {ex.submit(fn, *j): i for i, j in enumerate(jobs)}
                for n, f in enumerate(as_completed(futs), 1):
                    out[futs[f]] = f.result()
                    emit(f"      {what}: {n} of {len(jobs)} ({time.perf_counter() - t0:.0f} s)")
        except BrokenProcessPool:
            raise BcilError(f"{what}: a worker process died (killed, or out of memory)") from None
        return out


class _Selection:
    """The demo's checkpoint selection for every seed at once: each candidate epoch plays the selection runs."""

    def __init__(self, pool: Pool, setup: Any, duration: float, window: tuple[float, float],
                 ref: tuple[float, float], demo: DemoConfig, emit: Emit) -> None:
        self.pool, self.setup, self.duration, self.window = pool, setup, duration, window
        self.ref, self.demo, self.emit = ref, demo, emit

    def run(self, dirs: dict[int, Path], selection: dict[int, list[Any]]) -> dict[int, Path]:
        """The checkpoint each seed plays (its folder's best.pt without a choice); `selection` gets the candidates.

        :param dirs: each seed's model folder"""
        from kinova_bcil.tasks.demo import Candidate

        d = self.demo
        plan, epochs = d.selection_runs(), sorted(set(d.select_epochs))
        if not plan or len(epochs) < 2:
            return {s: m / "best.pt" for s, m in dirs.items()}
        sjobs, keys = [], []
        for s, m in dirs.items():
            for e in epochs:
                for name, L, change in plan:
                    ck = m / f"epoch_{e:03d}.pt"
                    srun = PlayRun(f"select epoch {e} at {name}", "policy", L, change, checkpoint=ck)
                    sjobs.append((srun, self.setup, s, self.duration, self.window, self.ref, d, {"epoch": e}))
                    keys.append((s, e))
        got = self.pool.map(_play_job, sjobs, self.emit, "select")
        out = {}
        for s, m in dirs.items():
            cands = []
            for e in epochs:
                mine = [g for g, k in zip(got, keys, strict=True) if k == (s, e)]
                cands.append(Candidate(
                    epoch=e, contact_mean=float(np.mean([r["stroke_contact_share"] or 0.0 for r in mine])),
                    met=sum(r["meets_condition"] for r in mine), runs=len(mine),
                    excess=int(sum(r["excess_events"] for r in mine)), completed=all(r["completed"] for r in mine),
                    strokes_mean=float(np.mean([r["strokes"] for r in mine]))))
            selection[s] = cands
            best = max(cands, key=Candidate.rank)
            out[s] = m / f"epoch_{best.epoch:03d}.pt"
            self.emit(f"      seed {s}: {m.name}/epoch {best.epoch} ({best.met} of {best.runs} selection runs meet "
                      "the condition)")
        return out


# ---- the pipeline -----------------------------------------------------------------------------------------------

def _demonstrations(out: Path, cfg: EvaluateConfig, demos: Path | None, pool: Pool, emit: Emit
                    ) -> tuple[Any, list[Path]]:
    """The calibration and the demonstration files: a demo report folder's, or identified and recorded here."""
    from kinova_bcil.config import CalibrationConfig, default_arm, default_loop, load_yaml, paper_gains
    from kinova_bcil.tasks.session import ControlSetup

    if demos is not None:
        files = sorted(demos.glob("demos*.h5"))
        cal_file = demos / "calibration.yaml"
        if not files or not cal_file.is_file():
            raise BcilError(f"{demos}: not a demo report folder (needs calibration.yaml and demos*.h5)")
        cal = load_yaml(cal_file, CalibrationConfig)
        emit(f"[1/4] demonstrations: {len(files)} file(s) and the calibration of {demos}")
        return ControlSetup(paper_gains(), cal, default_loop(), default_arm()), files
    from kinova_bcil.tasks.demo.pipeline import identify

    d = cfg.demo
    emit(f"[1/4] identify and record {d.n_demos} demonstrations")
    cal = identify(out, d, emit)
    setup = ControlSetup(paper_gains(), cal, default_loop(), default_arm())
    lengths, ops = d.demonstrations()
    w = min(cfg.workers, d.n_demos)
    files = [out / f"demos_{k}.h5" for k in range(w)]
    for f in files:
        f.unlink(missing_ok=True)  # this command's own output from an earlier run
    jobs = [(RecordJob(files[k], lengths[k::w], ops[k::w], setup, d.seed, d.slave_push),) for k in range(w)]
    pool.map(_record_job, jobs, emit, "record")
    return setup, files


def _record_job(job: RecordJob) -> int:
    return len(record_job(job, lambda _text: None))


def _summaries(entries: Iterable[dict[str, Any]]) -> dict[str, float]:
    """Mean and range over seeds of one condition's runs."""
    rows = list(entries)
    out: dict[str, float] = {"seeds": len(rows), "met": sum(bool(r["meets_condition"]) for r in rows)}
    for key in ("strokes", "stroke_period_mean", "stroke_interval_mean", "stroke_length_mean", "stroke_contact_share",
                "excess_events"):
        v = np.array([np.nan if r.get(key) is None else float(r[key]) for r in rows])
        fin = v[np.isfinite(v)]
        out[f"{key}_mean"] = float(fin.mean()) if fin.size else float("nan")
        out[f"{key}_min"] = float(fin.min()) if fin.size else float("nan")
        out[f"{key}_max"] = float(fin.max()) if fin.size else float("nan")
    return out


def run_evaluate(out: Path, cfg: EvaluateConfig, demos: Path | None = None, ray_address: str | None = None,
                 emit: Emit = print) -> dict[str, Any]:
    """Train cfg.seeds seeds, play every method, seed and condition, write evaluate.json / .md / .png into out.

    :param demos: a `bcil demo` report folder whose calibration and demonstrations to use; None records anew
    :param ray_address: a Ray cluster to run the jobs on (the `ray` extra); None: a local process pool
    :returns: the document written to evaluate.json
    :raises BcilError: on a bad demos folder, an unknown method or Ray missing
    """
    from kinova_bcil.recording.reader import read_episodes
    from kinova_bcil.tasks.experiment import stroke_window
    from kinova_bcil.tasks.metrics import recorded_strokes, reference_strokes

    bad = [m for m in cfg.methods if m not in METHODS]
    if bad:
        raise BcilError(f"unknown method(s) {bad}: choose from {list(METHODS)}")
    out.mkdir(parents=True, exist_ok=True)
    pool = Pool(cfg.workers, ray_address)
    t_all = time.perf_counter()
    times: dict[str, float] = {}
    setup, files = _demonstrations(out, cfg, demos, pool, emit)
    times["demonstrations"] = time.perf_counter() - t_all
    d = cfg.demo
    window, duration = stroke_window(d.operator), d.play_duration or d.operator.duration
    eps = [ep for f in files for ep in read_episodes(f)]
    demo_strokes = [recorded_strokes(ep.time, ep.extras, window) for ep in eps]
    ref = reference_strokes(demo_strokes)
    cond = d.condition()

    # 2. train K seeds of each learned method
    t0 = time.perf_counter()
    learned = [m for m in cfg.methods if m != "motion copying"]
    tjobs = [(m, s, [str(f) for f in files], str(out / f"{'model' if m == 'policy' else 'model_il'}_seed{s}"), d)
             for m in learned for s in range(cfg.seeds)]
    emit(f"[2/4] train: {len(tjobs)} networks ({', '.join(learned)} x {cfg.seeds} seeds)")
    pool.map(_train_job, tjobs, emit, "train")
    times["train"] = time.perf_counter() - t0

    # 3. the policy's checkpoint per seed, by the demo's selection runs (never the sweep's conditions), and the
    # demo's DAgger rounds per seed: each seed's policy leads its own recordings, then trains anew and is selected
    t0 = time.perf_counter()
    chosen: dict[tuple[str, int], Path] = {(m, s): out / f"{'model' if m == 'policy' else 'model_il'}_seed{s}"
                                           / "best.pt" for m in learned for s in range(cfg.seeds)}
    selection: dict[int, list[Any]] = {}  # each seed's candidates (tasks.demo.Candidate) of its last selection
    if "policy" in learned:
        sel = _Selection(pool, setup, duration, window, ref, d, emit)
        dirs = {s: out / f"model_seed{s}" for s in range(cfg.seeds)}
        emit(f"[3/4] select: {cfg.seeds} seeds x epochs {sorted(set(d.select_epochs))} x "
             f"{len(d.selection_runs())} conditions" + (f", then {d.dagger_rounds} DAgger round(s)"
                                                       if d.dagger_rounds else ""))
        picked = sel.run(dirs, selection)
        seed_files = {s: [str(f) for f in files] for s in range(cfg.seeds)}
        for r in range(1, d.dagger_rounds + 1):
            dl, dops = d.dagger_demonstrations(r)
            rjobs = []
            for s in range(cfg.seeds):
                path = out / f"dagger{r}_seed{s}.h5"
                path.unlink(missing_ok=True)  # this command's own output from an earlier run
                rjobs.append((RecordJob(path, dl, dops, setup, d.seed, None, (picked[s], d.dagger_share)),))
                seed_files[s].append(str(path))
            pool.map(_record_job, rjobs, emit, f"DAgger {r} record")
            dirs = {s: out / f"model_dagger{r}_seed{s}" for s in range(cfg.seeds)}
            pool.map(_train_job, [("policy", s, seed_files[s], str(dirs[s]), d) for s in range(cfg.seeds)], emit,
                     f"DAgger {r} train")
            picked = sel.run(dirs, selection)
        chosen.update({("policy", s): ck for s, ck in picked.items()})
    times["select"] = time.perf_counter() - t0

    # 4. the sweep
    t0 = time.perf_counter()
    conds = _conditions(cfg)
    demo_lengths = [float(ep.mop_length) for ep in eps]
    pjobs = []
    for m in cfg.methods:
        for s in range(cfg.seeds):
            for name, L, change in conds:
                extra: dict[str, Any] = {"condition": name}
                run: PlayRun
                if m == "motion copying":
                    k = _other_demo(demo_lengths, L, s)
                    ep = eps[k]
                    label = f"motion copying {name} (replays a demonstration at {1000 * demo_lengths[k]:.0f} mm)"
                    run = PlayRun(label, "baseline", L, change,
                                  replay=(ep.master.theta, ep.master.dtheta, ep.master.tau))
                    extra["replays"] = demo_lengths[k]
                else:
                    run = PlayRun(f"{m} {name}", "policy" if m == "policy" else "il", L, change,
                                  checkpoint=chosen[(m, s)])
                    extra["checkpoint"] = f"{chosen[(m, s)].parent.name}/{chosen[(m, s)].name}"
                pjobs.append((run, setup, s, duration, window, ref, d, extra))
    emit(f"[4/4] play: {len(pjobs)} runs ({len(cfg.methods)} methods x {cfg.seeds} seeds x {len(conds)} conditions)")
    runs = pool.map(_play_job, pjobs, emit, "play")
    times["play"] = time.perf_counter() - t0
    times["total"] = time.perf_counter() - t_all

    summary = {m: {name: _summaries(r for r in runs if r["method"] == m and r["condition"] == name)
                   for name, _, _ in conds} for m in cfg.methods}
    doc = {"condition": {"min_strokes": cond.min_strokes, "tolerance": cond.tolerance, "contact": cond.contact,
                         "reference_period": ref[0], "reference_length": ref[1]},
           "seeds": cfg.seeds, "methods": cfg.methods, "conditions": [n for n, _, _ in conds],
           "demonstrations": [str(f) for f in files], "stage_times": times,
           "selection": {str(s): [c.__dict__ | {"rank": list(c.rank())} for c in cs] for s, cs in selection.items()},
           "summary": summary, "runs": runs}
    from kinova_bcil.tasks.demo.analysis import finite

    atomic_write_text(out / "evaluate.json", json.dumps(finite(doc), indent=2, allow_nan=False, default=str))
    _figure(out / "evaluate.png", cfg, runs)
    atomic_write_text(out / "evaluate.md", _markdown(cfg, doc))
    emit(f"evaluation written to {out / 'evaluate.md'} ({times['total']:.0f} s in all)")
    return doc


def _other_demo(lengths: list[float], L: float, k: int) -> int:
    """The k-th demonstration, nearest first, of those recorded at least 40 mm from L (all, if none is): motion
    copying replays a motion made at another length, as the paper's baseline does."""
    far = [i for i, x in enumerate(lengths) if abs(x - L) >= 0.04] or list(range(len(lengths)))
    # nearest to the length 50 mm away on the side with room, so each draw is as far off as the demo's baseline
    target = L + 0.05 if max(lengths) + 1e-9 >= L + 0.05 else L - 0.05
    far.sort(key=lambda i: (abs(lengths[i] - target), i))
    return far[k % len(far)]


def _figure(path: Path, cfg: EvaluateConfig, runs: list[dict[str, Any]]) -> None:
    """Success against mop length, one curve per method: the share of seeds meeting the condition (top) and the
    strokes in the window, mean with the seeds' range as a band (bottom)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax1, ax2) = plt.subplots(2, 1, figsize=(7, 6), sharex=True)
    L = np.array(cfg.lengths) * 1000
    for m in cfg.methods:
        met, lo, hi, mean = [], [], [], []
        for x in cfg.lengths:
            rs = [r for r in runs if r["method"] == m and r["change"] is None and abs(r["mop_length"] - x) < 1e-9]
            met.append(np.mean([r["meets_condition"] for r in rs]) if rs else np.nan)
            k = np.array([r["strokes"] for r in rs], dtype=float)
            mean.append(k.mean() if k.size else np.nan)
            lo.append(k.min() if k.size else np.nan)
            hi.append(k.max() if k.size else np.nan)
        ax1.plot(L, met, marker="o", label=m)
        (line,) = ax2.plot(L, mean, marker="o", label=m)
        ax2.fill_between(L, lo, hi, color=line.get_color(), alpha=0.2)
    ax1.set_ylabel("seeds meeting the condition")
    ax1.set_ylim(-0.05, 1.05)
    ax1.legend()
    ax2.axhline(cfg.demo.operator.n_strokes, color="k", lw=0.8, ls="--")
    ax2.set_ylabel("complete strokes in the window")
    ax2.set_xlabel("mop length (mm)")
    fig.suptitle(f"{cfg.seeds} training seeds; band: range over seeds")
    fig.tight_layout()
    tmp = path.with_suffix(".tmp.png")
    fig.savefig(tmp, dpi=100)
    plt.close(fig)
    tmp.replace(path)


def _rng(s: dict[str, float], key: str, spec: str, scale: float = 1.0) -> str:
    m, lo, hi = s[f"{key}_mean"], s[f"{key}_min"], s[f"{key}_max"]
    if not math.isfinite(m):
        return "n/a"
    return f"{format(scale * m, spec)} ({format(scale * lo, spec)}-{format(scale * hi, spec)})"


def _markdown(cfg: EvaluateConfig, doc: dict[str, Any]) -> str:
    c = doc["condition"]
    lines = ["# kinova-bcil evaluation", "",
             f"{cfg.seeds} training seeds on the same demonstrations. The play condition: at least "
             f"{c['min_strokes']} complete strokes in the stroke window, mean stroke period and length within "
             f"{100 * c['tolerance']:.0f}% of the demonstrations' ({c['reference_period']:.2f} s, "
             f"{c['reference_length']:.3f} m), the pad on the desk for {100 * c['contact']:.0f}% of stroke time, no "
             "excess-force event. Each cell: mean over seeds (range). Motion copying's seeds replay different "
             "demonstrations made about 50 mm away.", "",
             "| condition | method | seeds meeting | strokes | period (s) | length (m) | pad on desk (% of stroke "
             "time) | excess-force events |", "| --- | --- | --- | --- | --- | --- | --- | --- |"]
    for name in doc["conditions"]:
        for m in cfg.methods:
            s = doc["summary"][m][name]
            lines.append(f"| {name} | {m} | {s['met']} of {s['seeds']} | {_rng(s, 'strokes', '.1f')} | "
                         f"{_rng(s, 'stroke_period_mean', '.2f')} | {_rng(s, 'stroke_length_mean', '.3f')} | "
                         f"{_rng(s, 'stroke_contact_share', '.1f', 100)} | {_rng(s, 'excess_events', '.1f')} |")
    lines += ["", "Per seed (policy): the condition met at how many of the conditions, and the checkpoint played.", "",
              "| seed | checkpoint | conditions met |", "| --- | --- | --- |"]
    pol = [r for r in doc["runs"] if r["method"] == "policy"]
    for s in range(cfg.seeds):
        mine = [r for r in pol if r["seed"] == s]
        if mine:
            lines.append(f"| {s} | {mine[0].get('checkpoint', '')} | {sum(r['meets_condition'] for r in mine)} of "
                         f"{len(mine)} |")
    t = doc["stage_times"]
    lines += ["", "Wall times (s): " + ", ".join(f"{k} {v:.0f}" for k, v in t.items()), "",
              "![evaluate.png](evaluate.png)", "", "Every run: `evaluate.json`.", ""]
    return "\n".join(lines)
