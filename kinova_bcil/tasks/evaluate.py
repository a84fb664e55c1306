"""`bcil evaluate`: statistics over training seeds, not one draw.

On one set of demonstrations it runs the demo's chain (`tasks.demo.chain`: training, selection and DAgger rounds, as
the recipe sets them) for K seeds of the policy and of the conventional-IL baseline, so that seed 0 is the model
`bcil demo` trains, then plays every method and seed at a sweep of mop lengths and at length changes both ways;
motion copying replays, per "seed", another demonstration made at a different length. Every training and every run
is a job, run on a standard process pool (concurrent.futures) or, with `ray_address`, on a Ray cluster; the jobs
that depend on each other (a seed's training, its selection, its DAgger rounds, its runs) form a chain, and the
chains run side by side (`tasks.schedule`). The result: evaluate.json (every run's figures, as the demo's
metrics.json), evaluate.md (per condition and method, the success rate with its 95% Wilson interval and each
metric's mean and range over seeds) and a figure of success against mop length. With `ablate="force"` each trained
network (the policy and conventional IL, both of which take the slave's torques as inputs) plays every condition
again with those inputs held at their training mean, and the report sets the drop beside the full runs.
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Callable, Iterable, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from kinova_bcil.errors import BcilError
from kinova_bcil.fileio import atomic_write_text
from kinova_bcil.tasks.demo import DemoConfig
from kinova_bcil.tasks.demo.chain import (
    PLAY_COST,
    Condition,
    DemoFolder,
    demonstrations,
    identify,
    il_chain,
    in_order,
    policy_chain,
)
from kinova_bcil.tasks.demo.recipes import default_demo
from kinova_bcil.tasks.demo.workers import PlayRun, record_job
from kinova_bcil.tasks.schedule import Chain, Pool, Step
from kinova_bcil.tasks.stats import drop, rate

if TYPE_CHECKING:  # torch is imported in the jobs, not at start-up
    from kinova_bcil.tasks.cycles import ShareSchedule
    from kinova_bcil.tasks.operator import OperatorConfig
    from kinova_bcil.tasks.spec import Reference, TaskSpec

Emit = Callable[[str], None]
METHODS = ("policy", "motion copying", "conventional IL")
ABLATED = ("policy", "conventional IL")  # the methods whose network takes the slave's torques as inputs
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
    demo: DemoConfig = Field(default_factory=default_demo, description="identify, record, train and select sizes: "
                             "`bcil demo`'s (its default recipe), so that one seed trains the demo's model")
    workers: int = Field(default=2, ge=1, le=64, description="processes of the local pool (1)")
    ablate: Literal["force"] | None = Field(
        default=None, description="force: play each trained network again with its torque inputs held at their "
        "training mean, and report the drop")

    @staticmethod
    def quick() -> EvaluateConfig:
        """Seconds, not hours: two seeds of `bcil demo --quick`'s chain, one length and one change each way."""
        return EvaluateConfig(seeds=2, lengths=[0.5], changes=[(0.48, 0.53), (0.53, 0.48)], demo=DemoConfig.quick())


def conditions(cfg: EvaluateConfig) -> list[Condition]:
    """The sweep: each of cfg.lengths, then each of cfg.changes at the demo's change time."""
    d = cfg.demo
    out: list[Condition] = [(f"{1000 * L:.0f} mm", L, None) for L in cfg.lengths]
    out += [(f"{1000 * a:.0f} -> {1000 * b:.0f} mm", a, (d.change_time, b, d.change_ramp)) for a, b in cfg.changes]
    return out


# ---- jobs: top-level functions of picklable arguments, the same on a local pool and on Ray ----------------------

def _play_job(run: PlayRun, setup: Any, seed: int, task: TaskSpec, refs: dict[str, Reference],
              extra: dict[str, Any]) -> dict[str, Any]:
    from kinova_bcil.tasks.demo import run_entry
    from kinova_bcil.tasks.demo.workers import PlayJob, play_job

    if run.hold_torque:  # the values the ablated run's network saw for the torques, in its entry
        from kinova_bcil.learning.checkpoint import load_checkpoint
        from kinova_bcil.learning.policy import held_torque

        assert run.checkpoint is not None
        values, what = held_torque(load_checkpoint(run.checkpoint).x_norm)
        extra = {**extra, "ablation": "force", "held_at": what, "held_torque": values.tolist()}
    (pr,) = play_job(PlayJob(None, [run], setup, seed, task), lambda _text: None)
    return run_entry(pr, "evaluate", seed, task, refs, **extra)


# ---- the pipeline -----------------------------------------------------------------------------------------------

def _demonstrations(folder: DemoFolder, cfg: EvaluateConfig, demos: Path | None, pool: Pool, emit: Emit,
                    resume: bool) -> tuple[Any, list[Path]]:
    """The calibration and the demonstration files: a demo report folder's, or identified and recorded here as the
    demo does (`chain.demonstrations`; with resume, those an earlier evaluation recorded here in full)."""
    from kinova_bcil.config import CalibrationConfig, load_yaml
    from kinova_bcil.tasks.session import ControlSetup

    if demos is not None:
        files = sorted(demos.glob("demos*.h5"))
        cal_file = demos / "calibration.yaml"
        if not files or not cal_file.is_file():
            raise BcilError(f"{demos}: not a demo report folder (needs calibration.yaml and demos*.h5)")
        setup = ControlSetup.demo(load_yaml(cal_file, CalibrationConfig))
        emit(f"[1/3] demonstrations: {len(files)} file(s) and the calibration of {demos}")
        return setup, files
    from kinova_bcil.recording.reader import read_episodes

    d = cfg.demo
    lengths, _ = d.demonstrations()
    w = min(d.workers, d.n_demos)
    files = folder.demos(w)
    if resume and folder.calibration.is_file() and all(f.is_file() for f in files):
        # each file's episodes as this run would record them: every one completed, at the lengths planned
        got = [[float(ep.mop_length) for ep in read_episodes(f)] for f in files]
        if all(len(g) == len(lengths[k::w]) and np.allclose(g, lengths[k::w]) for k, g in enumerate(got)):
            emit(f"[1/3] demonstrations: kept the {d.n_demos} recorded in {folder.root} and its calibration")
            return ControlSetup.demo(load_yaml(folder.calibration, CalibrationConfig)), files
    emit(f"[1/3] identify and record {d.n_demos} demonstrations")
    setup = ControlSetup.demo(identify(folder, d, emit))
    rec = demonstrations(folder, d, setup)
    pool.map(record_job, [(j,) for j in rec.jobs], emit, "record")
    return setup, rec.files


def led_by(path: Path, leader: Path, lengths: Sequence[float], operators: Sequence[OperatorConfig],
           schedule: ShareSchedule) -> bool:
    """Whether path holds a DAgger round as this run would record it: every planned episode completed, at its mop
    length and with its operator, led by the bytes of checkpoint `leader` (policy_sha256) at this share schedule.

    Lock-step recording is deterministic, so such a file is the one the round would make, and its bytes (the next
    training's fingerprint) stay those the kept training was trained on."""
    from kinova_bcil.errors import RecordingError
    from kinova_bcil.learning.dataset import fingerprint
    from kinova_bcil.recording.reader import read_episodes

    if not path.is_file() or not leader.is_file():
        return False
    try:
        eps = read_episodes(path, include_incomplete=True)
    except RecordingError:
        return False
    keys = ("policy_sha256", "policy_share", "policy_share_reach")
    want = {"policy_share_reach": None, "policy_sha256": fingerprint([leader]), **schedule.attrs()}

    def operator(ep: Any) -> Any:
        op = ep.attrs.get("operator")
        return json.loads(op) if isinstance(op, str) else op

    return len(eps) == len(lengths) and all(
        ep.completed and bool(np.isclose(ep.mop_length, L)) and operator(ep) == op.model_dump(mode="json")
        and {k: ep.attrs.get(k) for k in keys} == want
        for ep, L, op in zip(eps, lengths, operators, strict=True))


def _summaries(entries: Iterable[dict[str, Any]]) -> dict[str, float]:
    """Mean and range over seeds of one condition's runs."""
    # with when the first stroke in the window starts (s): a late one leaves no room for the last
    rows = [{**r, "first_stroke_start": (r.get("stroke_starts") or [None])[0]} for r in entries]
    out: dict[str, float] = {"seeds": len(rows), "met": sum(bool(r["meets_condition"]) for r in rows),
                             "met_strict": sum(bool((r.get("strict") or {}).get("meets_condition")) for r in rows)}
    out |= rate(int(out["met"]), len(rows))  # the success rate and its 95% Wilson interval
    for key in ("strokes", "stroke_period_mean", "stroke_interval_mean", "stroke_length_mean", "stroke_contact_share",
                "excess_events", "first_stroke_start"):
        v = np.array([np.nan if r.get(key) is None else float(r[key]) for r in rows])
        fin = v[np.isfinite(v)]
        out[f"{key}_mean"] = float(fin.mean()) if fin.size else float("nan")
        out[f"{key}_min"] = float(fin.min()) if fin.size else float("nan")
        out[f"{key}_max"] = float(fin.max()) if fin.size else float("nan")
    return out


def run_evaluate(out: Path, cfg: EvaluateConfig, demos: Path | None = None, ray_address: str | None = None,
                 emit: Emit = print, resume: bool = False, force: bool = False,
                 task: TaskSpec | None = None) -> dict[str, Any]:
    """Train cfg.seeds seeds, play every method, seed and condition, write evaluate.json / .md / .png into out.

    Each seed's policy is a chain of jobs (train, select, the DAgger rounds' record, train and select, play), as is
    each seed's conventional IL (train, play) and motion copying (play); the chains run side by side.

    :param demos: a `bcil demo` report folder whose calibration and demonstrations to use; None records anew
    :param ray_address: a Ray cluster to run the jobs on (the `ray` extra); None: a local process pool
    :param resume: keep the trainings out already holds that match their data and settings, continue the
        interrupted ones, retrain the rest (`reuse`); keep the recordings it holds that this run would make (every
        demonstration planned; a DAgger round led by the same checkpoint bytes, `led_by`); runs are made anew
    :param force: retrain every model out already holds
    :param task: the pass mark selection and runs are judged by (None: data/task_mopping.yaml); trainings and
        recordings do not depend on it, so --resume keeps them under another spec and judges anew
    :returns: the document written to evaluate.json
    :raises BcilError: on a bad demos folder, an unknown method, Ray missing, models in out without resume or
        force, or a task spec whose demonstrations are not cfg.demo's
    """
    from kinova_bcil.tasks.spec import load_task

    spec = task or load_task()
    spec.check_demo(cfg.demo.operator.duration, cfg.demo.change_time)
    bad = [m for m in cfg.methods if m not in METHODS]
    if bad:
        raise BcilError(f"unknown method(s) {bad}: choose from {list(METHODS)}")
    if resume and force:
        raise BcilError("--resume keeps earlier trainings and --force replaces them: give one")
    held = sorted(p.name for p in out.glob("model_*") if p.is_dir() and any(p.iterdir())) if out.is_dir() else []
    if held and not (resume or force):  # nothing trained is replaced unasked
        raise BcilError(f"{out} holds an earlier evaluation's models ({', '.join(held[:3])}"
                        f"{', ...' if len(held) > 3 else ''}): --resume keeps those trained on the same data and "
                        "settings, --force retrains them, or choose another --out")
    if resume:
        _earlier_task(out / "evaluate.json", spec, emit)
    out.mkdir(parents=True, exist_ok=True)
    emit(f"      judged by the {spec.title()}")
    with Pool(cfg.workers, ray_address) as pool:
        return _evaluate(out, cfg, demos, pool, emit, resume, spec)


def _earlier_task(path: Path, task: TaskSpec, emit: Emit) -> None:
    """Say whether the evaluation being resumed judged by another task spec (its fingerprint in evaluate.json)."""
    try:
        earlier = json.loads(path.read_text(encoding="utf-8")).get("task") or {}
    except (OSError, ValueError, AttributeError):
        return  # no earlier report, or not one of ours: nothing to compare
    fp = earlier.get("fingerprint") if isinstance(earlier, dict) else None
    if fp != task.fingerprint():
        was = f"version {earlier.get('version')}" if isinstance(earlier, dict) and fp else "no task spec"
        emit(f"      {path.name} was judged by {was}, this run by {task.title()}: trainings and recordings are "
             "kept as they match, every selection and run is judged anew")


def _evaluate(out: Path, cfg: EvaluateConfig, demos: Path | None, pool: Pool, emit: Emit, resume: bool,
              task: TaskSpec) -> dict[str, Any]:
    from kinova_bcil.recording.reader import read_episodes
    from kinova_bcil.tasks.demo.analysis import condition_doc
    from kinova_bcil.tasks.spec import references

    t_all = time.perf_counter()
    times: dict[str, float] = {}
    folder = DemoFolder(out)
    setup, files = _demonstrations(folder, cfg, demos, pool, emit, resume)
    times["demonstrations"] = time.perf_counter() - t_all
    d = cfg.demo
    eps = [ep for f in files for ep in read_episodes(f)]
    # the pass mark's reference from the demonstrations in the order the demo takes them, so its selection is ours
    refs = references(task, in_order(files), f"the {len(eps)} demonstrations of {', '.join(str(f) for f in files)}")
    conds = conditions(cfg)
    demo_lengths = [float(ep.mop_length) for ep in eps]
    names = [str(f) for f in files]

    def sweep(m: str, s: int, checkpoint: Path | None) -> list[tuple[Any, ...]]:
        jobs = []
        for name, L, change in conds:
            for held in (False, True) if cfg.ablate == "force" and m in ABLATED else (False,):
                jobs.append(run_job(m, s, checkpoint, name, L, change, held))
        return jobs  # an ablated run right after its full one: a slow stretch of the machine falls on both

    def run_job(m: str, s: int, checkpoint: Path | None, name: str, L: float, change: tuple[float, ...] | None,
                held: bool) -> tuple[Any, ...]:
        extra: dict[str, Any] = {"condition": name}
        run: PlayRun
        if m == "motion copying":
            k = _other_demo(demo_lengths, L, s)
            ep = eps[k]
            label = f"motion copying {name} (replays a demonstration at {1000 * demo_lengths[k]:.0f} mm)"
            run = PlayRun(label, "baseline", L, change, replay=(ep.master.theta, ep.master.dtheta, ep.master.tau))
            extra["replays"] = demo_lengths[k]
        else:
            assert checkpoint is not None
            run = PlayRun(f"{m}, torque held, {name}" if held else f"{m} {name}",
                          "policy" if m == "policy" else "il", L, change, checkpoint=checkpoint, hold_torque=held)
            extra["checkpoint"] = f"{checkpoint.parent.name}/{checkpoint.name}"
        return (run, setup, d.seed + s, task, refs, extra)

    candidates: dict[int, list[Any]] = {}  # each seed's candidates (tasks.demo.Candidate), its last selection

    def said(s: int) -> Emit:
        return lambda text: emit(f"      seed {s}: {text.strip()}")

    def policy(s: int) -> Chain:
        # the demo's chain for this seed: its training, selection and DAgger rounds (each led by this seed's own
        # policy), one job each on the pool; then the sweep
        rounds = yield from policy_chain(folder.for_seed(s), d, d.seed + s, files, setup, task, refs, said(s),
                                         resume=resume, after=PLAY_COST, kept=led_by if resume else None)
        candidates[s] = rounds[-1].selection.candidates
        picked = rounds[-1].selection.path
        return picked, (yield Step(_play_job, sweep("policy", s, picked), f"seed {s}: play policy", "play",
                                   PLAY_COST))

    def il(s: int) -> Chain:
        trained = yield from il_chain(folder.for_seed(s), d, d.seed + s, files, said(s), resume=resume,
                                      after=PLAY_COST)
        best = trained.out_dir / "best.pt"
        return best, (yield Step(_play_job, sweep("conventional IL", s, best), f"seed {s}: play conventional IL",
                                 "play", PLAY_COST))

    def copying(s: int) -> Chain:
        return None, (yield Step(_play_job, sweep("motion copying", s, None), f"seed {s}: play motion copying",
                                 "play", PLAY_COST))

    make = {"policy": policy, "conventional IL": il, "motion copying": copying}
    emit(f"[2/3] train, select and play: {', '.join(cfg.methods)} x {cfg.seeds} seeds"
         + (f", the policy with {d.dagger_rounds} DAgger round(s)" if d.dagger_rounds and "policy" in cfg.methods
            else "") + f"; {len(conds)} conditions each"
         + (", each network again with its torque inputs held" if cfg.ablate == "force" else ""))
    t0 = time.perf_counter()
    got = pool.run({key: make[key[0]](key[1]) for key in job_order(cfg.methods, cfg.seeds)}, emit)
    times["train, select and play"] = time.perf_counter() - t0
    times["total"] = time.perf_counter() - t_all
    played = [r for m in cfg.methods for s in range(cfg.seeds) for r in got[(m, s)][1]]
    runs = [r for r in played if "ablation" not in r]

    summary = {m: {name: _summaries(r for r in runs if r["method"] == m and r["condition"] == name)
                   for name, _, _ in conds} for m in cfg.methods}
    doc = {"task": task.header(), "condition": condition_doc(task, refs),
           "seeds": cfg.seeds, "methods": cfg.methods, "conditions": [n for n, _, _ in conds],
           "demonstrations": names, "stage_times": times, "job_seconds": dict(pool.work),
           "selection": {str(s): [c.__dict__ | {"rank": list(c.rank())} for c in cs]
                         for s, cs in sorted(candidates.items())},
           "summary": summary, "runs": runs}
    if cfg.ablate == "force":
        doc["ablation"] = _ablation(cfg, summary, [r for r in played if r.get("ablation") == "force"])
    from kinova_bcil.tasks.demo.analysis import finite

    emit("[3/3] report")
    atomic_write_text(out / "evaluate.json", json.dumps(finite(doc), indent=2, allow_nan=False, default=str))
    _figure(out / "evaluate.png", cfg, runs, task.min_strokes)
    atomic_write_text(out / "evaluate.md", _markdown(cfg, doc, task, refs))
    emit(f"evaluation written to {out / 'evaluate.md'} ({times['total']:.0f} s in all)")
    return doc


def job_order(methods: Sequence[str], seeds: int) -> list[tuple[str, int]]:
    """The chains (method, seed) in the order they are handed to the pool: seed by seed, every method within a seed,
    so that jobs of equal priority (which the pool starts in this order, a job of each in turn) alternate between
    methods and seeds, and a slow stretch of the machine is shared by all of them instead of falling on one."""
    return [(m, s) for s in range(seeds) for m in methods]


def _ablation(cfg: EvaluateConfig, summary: dict[str, dict[str, dict[str, float]]], held: list[dict[str, Any]]
              ) -> dict[str, Any]:
    """The force ablation's part of evaluate.json: its runs, their summary per method and condition, and the drop
    from the full runs (full minus held, `stats.drop`)."""
    names = list(next(iter(summary.values())))
    ms = [m for m in cfg.methods if m in ABLATED]
    hsum = {m: {n: _summaries(r for r in held if r["method"] == m and r["condition"] == n) for n in names}
            for m in ms}
    return {"inputs": "force", "held": "the slave's six joint torques (network inputs 12-17)",
            "held_at": sorted({str(r["held_at"]) for r in held}), "methods": ms, "summary": hsum,
            "drop": {m: {n: drop(summary[m][n], hsum[m][n]) for n in names} for m in ms}, "runs": held}


def _other_demo(lengths: list[float], L: float, k: int) -> int:
    """The k-th demonstration, nearest first, of those recorded at least 40 mm from L (all, if none is): motion
    copying replays a motion made at another length, as the paper's baseline does."""
    far = [i for i, x in enumerate(lengths) if abs(x - L) >= 0.04] or list(range(len(lengths)))
    # nearest to the length 50 mm away on the side with room, so each draw is as far off as the demo's baseline
    target = L + 0.05 if max(lengths) + 1e-9 >= L + 0.05 else L - 0.05
    far.sort(key=lambda i: (abs(lengths[i] - target), i))
    return far[k % len(far)]


def _figure(path: Path, cfg: EvaluateConfig, runs: list[dict[str, Any]], min_strokes: int) -> None:
    """Success against mop length, one curve per method: the share of seeds meeting the condition (top) and the
    strokes in the window, mean with the seeds' range as a band (bottom)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax1, ax2) = plt.subplots(2, 1, figsize=(7, 6), sharex=True)
    L = np.array(cfg.lengths) * 1000
    # each method's bars a little to the side (mm), so equal rates do not hide each other's interval
    step = float(np.min(np.diff(np.sort(L)))) if len(L) > 1 else 10.0
    dodge = 0.15 * step * (np.arange(len(cfg.methods)) - (len(cfg.methods) - 1) / 2)
    for j, m in enumerate(cfg.methods):
        met, met_lo, met_hi, lo, hi, mean = [], [], [], [], [], []
        for x in cfg.lengths:
            rs = [r for r in runs if r["method"] == m and r["change"] is None and abs(r["mop_length"] - x) < 1e-9]
            ok = rate(sum(bool(r["meets_condition"]) for r in rs), len(rs))
            met.append(ok["met_rate"])
            met_lo.append(ok["met_rate"] - ok["met_rate_lo"] if rs else np.nan)
            met_hi.append(ok["met_rate_hi"] - ok["met_rate"] if rs else np.nan)
            k = np.array([r["strokes"] for r in rs], dtype=float)
            mean.append(k.mean() if k.size else np.nan)
            lo.append(k.min() if k.size else np.nan)
            hi.append(k.max() if k.size else np.nan)
        # the error bars: the 95% Wilson interval of the rate, asymmetric near 0 and 1
        ax1.errorbar(L + dodge[j], met, yerr=[met_lo, met_hi], marker="o", capsize=3, label=m)
        (line,) = ax2.plot(L, mean, marker="o", label=m)
        ax2.fill_between(L, lo, hi, color=line.get_color(), alpha=0.2)
    ax1.set_ylabel("share of seeds meeting the condition")
    ax1.set_ylim(-0.05, 1.05)
    ax1.legend()
    ax2.axhline(min_strokes, color="k", lw=0.8, ls="--")
    ax2.set_ylabel("complete strokes in the window")
    ax2.set_xlabel("mop length (mm)")
    fig.suptitle(f"{cfg.seeds} training seeds; bars: 95% Wilson interval; band: range over seeds")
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


def _success(s: dict[str, float]) -> str:
    """A success rate and its 95% Wilson interval, in percent: "67% (21-94%)"."""
    if not math.isfinite(s["met_rate"]):
        return "n/a"
    return f"{100 * s['met_rate']:.0f}% ({100 * s['met_rate_lo']:.0f}-{100 * s['met_rate_hi']:.0f}%)"


def _ablation_table(cfg: EvaluateConfig, doc: dict[str, Any]) -> list[str]:
    """The force ablation beside the full runs: per condition, each network's success with its torque inputs as they
    come and held, the drop in percentage points and in stroke length, and motion copying for scale."""
    ab = doc["ablation"]
    ms = ab["methods"]
    head = ["condition"]
    for m in ms:
        head += [m, f"{m}, torque held", "drop (points)", "stroke length drop (m)"]
    if "motion copying" in cfg.methods:
        head.append("motion copying")
    lines = ["", "## Force ablation", "",
             f"Each trained network played every condition again with {ab['held']} held at their "
             f"{' or '.join(ab['held_at']) or 'training mean'} (the normaliser's statistics of the data it was "
             "trained on), so it sees its angles and velocities as they come and no force. Each success cell: runs "
             "meeting the condition, and its 95% Wilson interval; drop: the full runs' success minus the held runs' "
             "(percentage points) and their mean stroke length minus the held runs' (m); positive where the force "
             "input helped. An interval of the held runs that overlaps the full runs' is no evidence of a drop.", "",
             "| " + " | ".join(head) + " |", "|" + " --- |" * len(head)]
    for name in doc["conditions"]:
        row = [name]
        for m in ms:
            full, held, dr = doc["summary"][m][name], ab["summary"][m][name], ab["drop"][m][name]
            row += [f"{full['met']} of {full['seeds']}, {_success(full)}",
                    f"{held['met']} of {held['seeds']}, {_success(held)}",
                    f"{100 * dr['met_rate']:+.0f}" if math.isfinite(dr["met_rate"]) else "n/a",
                    f"{dr['stroke_length_mean_mean']:+.3f}" if math.isfinite(dr["stroke_length_mean_mean"]) else "n/a"]
        if "motion copying" in cfg.methods:
            mc = doc["summary"]["motion copying"][name]
            row.append(f"{mc['met']} of {mc['seeds']}, {_success(mc)}")
        lines.append("| " + " | ".join(row) + " |")
    return lines


def _markdown(cfg: EvaluateConfig, doc: dict[str, Any], task: TaskSpec, refs: dict[str, Reference]) -> str:
    from kinova_bcil.config import dump_yaml
    from kinova_bcil.tasks.spec import describe

    lo, hi = refs["pass"].first_stroke_range
    lines = ["# kinova-bcil evaluation", "",
             f"{cfg.seeds} training seeds on the same demonstrations, judged by the {task.title()}. The play "
             f"condition: {describe(task, 'pass', refs['pass'])}. The column strict counts the seeds meeting the "
             f"earlier pass mark, kept so that earlier reports stay comparable: "
             f"{describe(task, 'strict', refs['strict'])}. The demonstrations' first stroke starts at "
             f"{lo:.1f}-{hi:.1f} s (not judged). Success: the share of runs (one a seed) meeting the condition, "
             "with its 95% Wilson score interval. Each other cell: mean over seeds (range). Motion copying's seeds "
             "replay different demonstrations made about 50 mm away.", "",
             "| condition | method | seeds meeting | success (95% interval) | strict | strokes | period (s) | "
             "interval (s) | length (m) | pad on desk (% of stroke time) | excess-force events | first stroke starts "
             "(s) |",
             "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    for name in doc["conditions"]:
        for m in cfg.methods:
            s = doc["summary"][m][name]
            lines.append(f"| {name} | {m} | {s['met']} of {s['seeds']} | {_success(s)} | {s['met_strict']} | "
                         f"{_rng(s, 'strokes', '.1f')} | {_rng(s, 'stroke_period_mean', '.2f')} | "
                         f"{_rng(s, 'stroke_interval_mean', '.2f')} | {_rng(s, 'stroke_length_mean', '.3f')} | "
                         f"{_rng(s, 'stroke_contact_share', '.1f', 100)} | {_rng(s, 'excess_events', '.1f')} | "
                         f"{_rng(s, 'first_stroke_start', '.1f')} |")
    if "ablation" in doc:
        lines += _ablation_table(cfg, doc)
    lines += ["", "Per seed (policy): the condition met at how many of the conditions, and the checkpoint played.", "",
              "| seed | checkpoint | conditions met |", "| --- | --- | --- |"]
    pol = [r for r in doc["runs"] if r["method"] == "policy"]
    for s in range(cfg.seeds):
        mine = [r for r in pol if r["seed"] == s]
        if mine:
            lines.append(f"| {s} | {mine[0].get('checkpoint', '')} | {sum(r['meets_condition'] for r in mine)} of "
                         f"{len(mine)} |")
    t, w = doc["stage_times"], doc.get("job_seconds", {})
    lines += ["", "Wall times (s): " + ", ".join(f"{k} {v:.0f}" for k, v in t.items()),
              "", "Run time of the jobs, summed by kind (s): " + ", ".join(f"{k} {v:.0f}" for k, v in w.items()), "",
              "![evaluate.png](evaluate.png)", "", "Every run: `evaluate.json`.", "", "## Task spec", "",
              f"Fingerprint {task.fingerprint()}:", "", "```yaml", dump_yaml(task).rstrip(), "```", ""]
    return "\n".join(lines)
