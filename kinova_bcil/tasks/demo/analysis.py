"""The demo's analysis: the play condition on one run, the checkpoint candidates, the paper's observations, and
every run as metrics.json holds it."""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from kinova_bcil.tasks.demo.plan import Progress
from kinova_bcil.tasks.experiment import PlayReport, amplitude
from kinova_bcil.tasks.metrics import StrokeMetrics
from kinova_bcil.tasks.spec import PROFILES, Reference, TaskSpec, Verdict, judge_run, load_task


@dataclass(frozen=True)
class Candidate:
    """One checkpoint's selection runs, summed up."""

    epoch: int
    contact_mean: float  # mean pad-on-desk share of stroke time over the runs
    met: int  # runs that kept the pad down for select_contact of stroke time without an excess-force event
    runs: int
    excess: int  # excess-force events over the runs
    completed: bool  # every run ran to its end (no stop)
    strokes_mean: float = 0.0  # mean count of complete strokes in the stroke window over the runs

    @classmethod
    def of(cls, epoch: int, runs: Sequence[Mapping[str, Any]]) -> Candidate:
        """A checkpoint's candidate from its selection runs, each as run_entry gives it (metrics.json's form).

        :raises ValueError: without a run
        """
        if not runs:
            raise ValueError(f"epoch {epoch}: no selection run to judge it by")
        return cls(
            epoch=epoch,
            # a run without a stroke has no contact share: it counts as 0, so that not stroking never wins
            contact_mean=float(np.mean([nan0(r["stroke_contact_share"]) for r in runs])),
            met=sum(bool(r["meets_condition"]) for r in runs),
            runs=len(runs),
            excess=int(sum(r["excess_events"] for r in runs)),
            completed=all(r["completed"] for r in runs),
            strokes_mean=float(np.mean([r["strokes"] for r in runs])),
        )

    def rank(self) -> tuple[bool, int, float, float, int]:
        """Safe and complete first, then the most runs meeting the condition, the most strokes (so that pressing
        without moving is not what wins a tie), the longest contact, the later epoch."""
        return (self.excess == 0 and self.completed, self.met, round(self.strokes_mean, 1), self.contact_mean,
                self.epoch)


@dataclass
class DemoResult:
    out: Path
    stage_times: dict[str, float] = field(default_factory=dict)
    plays: list[tuple[PlayReport, PlayReport]] = field(default_factory=list)
    observations: dict[str, Any] = field(default_factory=dict)
    selection: list[Candidate] = field(default_factory=list)
    selected: str = "best.pt"
    il_plays: list[PlayReport] = field(default_factory=list)  # conventional IL, one per condition of `plays`
    task: TaskSpec = field(default_factory=load_task)  # the pass mark every run is judged by
    refs: dict[str, Reference] = field(default_factory=dict)  # the demonstrations' figures, per profile of the task
    demo_strokes: list[StrokeMetrics] = field(default_factory=list)  # under the task's own (pass) window
    selection_runs: list[tuple[int, PlayReport]] = field(default_factory=list)  # (epoch, run)
    dagger: list[dict[str, Any]] = field(default_factory=list)  # one summary per DAgger round
    earlier_selection_runs: list[tuple[int, int, PlayReport]] = field(default_factory=list)  # (round, epoch, run)
    progress: Progress | None = None  # the plan's estimates beside the stages' actual times


def verdicts(p: PlayReport, task: TaskSpec, refs: Mapping[str, Reference]) -> dict[str, Verdict]:
    """A run judged under each profile of the task spec ("pass", "strict"); a stopped run misses the condition."""
    tr, done = p.trace, bool(p.result.completed)
    return {name: judge_run(task, name, tr.t, tr.pad_force, tr.pad_xy, done, refs[name]) for name in PROFILES}


def failures(p: PlayReport, task: TaskSpec, refs: Mapping[str, Reference]) -> list[str]:
    """What a run misses of the task's pass mark ([] when it meets it)."""
    return list(verdicts(p, task, refs)["pass"].misses)


def meets(p: PlayReport, task: TaskSpec, refs: Mapping[str, Reference]) -> bool:
    return not failures(p, task, refs)


def nan0(x: float | None) -> float:
    """A share that is NaN for want of a stroke (null once in metrics.json) counts as 0."""
    return float(x) if x is not None and math.isfinite(x) else 0.0


def closest(lengths: list[float], target: float) -> int:
    return int(np.argmin([abs(x - target) for x in lengths]))


def observations(p480: PlayReport, p530: PlayReport, window: tuple[float, float],
                  demos: tuple[Any, Any] | None = None) -> dict[str, Any]:
    """The paper's two observations on the policy's runs at 480 and 530 mm, with what explains the torque one:
    each run's pressing force and stroke rate, and the same torque amplitude in `demos`, the demonstrations
    nearest the two lengths (recorded episodes), where one operator drove both."""
    a, b = p480.trace, p530.trace
    n = min(a.n, b.n)
    sel = (a.t[:n] >= window[0]) & (a.t[:n] < window[1])
    if not sel.any():
        return {"angle_holds": None, "torque_holds": None}
    phase = by_phase((a.t, a.pad_xy, a.theta_s, a.tau_s), (b.t, b.pad_xy, b.theta_s, b.tau_s), window)
    if demos is not None:
        near = [(ep.time, np.stack([ep.extras["pad_x"], ep.extras["pad_y"]], axis=1), ep.slave.theta, ep.slave.tau)
                for ep in demos]
        phase |= {f"demo_{k}": v for k, v in by_phase(near[0], near[1], window).items()}
    phase["first_contact_480"] = p480.strokes.first_contact
    phase["first_contact_530"] = p530.strokes.first_contact
    if phase.get("angle_ratio") is not None:  # strokes on both sides: compare them phase by phase
        rms_diff = np.asarray(phase.pop("angle_rms_diff"))
        stroke_amp = np.asarray(phase.pop("angle_stroke_amplitude"))
        ratio = float(phase.pop("angle_ratio"))
        phase["angle_aligned"] = "phase"
    else:  # no complete stroke in one run: sample by sample over the window, as a last resort
        d = a.theta_s[:n][sel] - b.theta_s[:n][sel]
        rms_diff = np.sqrt(np.mean(d * d, axis=0))
        stroke_amp = np.array([amplitude(a.theta_s[:n][sel][:, j]) for j in range(6)])
        moving = stroke_amp > 0.02
        ratio = float(np.max(rms_diff[moving] / stroke_amp[moving])) if moving.any() else float("nan")
        phase["angle_aligned"] = "time"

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
    per_stroke = phase.get("tau1_amp_strokes_480") and phase.get("tau1_amp_strokes_530")
    if per_stroke:  # the mean of joint 1's torque amplitude stroke by stroke
        holds = bool(np.mean(phase["tau1_amp_strokes_480"]) > np.mean(phase["tau1_amp_strokes_530"]))
    else:
        holds = bool(amp480 > amp530)
    return context | phase | {
        "angle_rms_diff": rms_diff.tolist(),
        "angle_stroke_amplitude": stroke_amp.tolist(),
        "angle_ratio": ratio,
        "angle_holds": bool(ratio < 0.25) if math.isfinite(ratio) else None,
        "tau1_amp_480": amp480,
        "tau1_amp_530": amp530,
        "tau1_mean_480": float(np.mean(t480)),
        "tau1_mean_530": float(np.mean(t530)),
        "torque_holds": holds,
        "torque_per_stroke": bool(per_stroke),
    }


def by_phase(a: tuple[Any, ...], b: tuple[Any, ...], window: tuple[float, float], n: int = 100) -> dict[str, Any]:
    """Two runs (time, pad xy, theta_s, tau_s) stroke by stroke: each stroke resampled onto a common phase axis
    and averaged into the run's mean stroke, the RMS difference of the two mean strokes per joint against the
    stroke's amplitude, and joint 1's torque amplitude in each stroke. No angle figures when a run has no stroke."""
    from kinova_bcil.tasks.metrics import phase_resample, stroke_segments

    out: dict[str, Any] = {}
    shapes = []
    for tag, (t, xy, theta, tau) in zip(("480", "530"), (a, b), strict=True):
        segs = stroke_segments(t, xy, window)
        out[f"strokes_{tag}"] = len(segs)
        out[f"tau1_amp_strokes_{tag}"] = [amplitude(np.asarray(tau)[i0:i2 + 1, 1]) for i0, _, i2 in segs]
        shapes.append(phase_resample(theta, segs, n).mean(axis=0) if segs else None)
    if shapes[0] is None or shapes[1] is None:
        out["angle_ratio"] = None
        return out
    d = shapes[0] - shapes[1]
    rms_diff = np.sqrt(np.mean(d * d, axis=0))
    amp = np.ptp(shapes[0], axis=0)
    moving = amp > 0.02
    out["angle_rms_diff"] = rms_diff.tolist()
    out["angle_stroke_amplitude"] = amp.tolist()
    out["angle_ratio"] = float(np.max(rms_diff[moving] / amp[moving])) if moving.any() else None
    # the shape alone, each mean stroke less its own mean: how far apart the motions are once the posture is not
    d0 = d - d.mean(axis=0)
    out["angle_shape_ratio"] = (float(np.max(np.sqrt(np.mean(d0 * d0, axis=0))[moving] / amp[moving]))
                                if moving.any() else None)
    return out


def method(label: str) -> str:
    return ("policy" if label.startswith(("policy", "select")) else
            "conventional IL" if label.startswith("conventional IL") else "motion copying")


def run_entry(p: PlayReport, role: str, seed: int, task: TaskSpec, refs: Mapping[str, Reference],
              **extra: Any) -> dict[str, Any]:
    """One run's figures as metrics.json holds them: what played, where, every metric, the verdict under the task
    spec with its contact bound beside it, and under `strict` the verdict by the earlier pass mark."""
    v = verdicts(p, task, refs)
    ok = v["pass"]
    return {"role": role, "method": method(p.label), "label": p.label, "seed": seed,
            "mop_length": p.mop_length, "change": list(p.change) if p.change else None, **extra,
            "completed": bool(p.result.completed), "meets_condition": ok.meets, "misses": list(ok.misses),
            "contact_bound": ok.contact_bound, **p.metrics.as_dict(), **p.strokes.as_dict(),
            "first_stroke_start": ok.first_stroke, "strict": v["strict"].as_dict(), "clipped_inputs": p.clipped}


def condition_doc(task: TaskSpec, refs: Mapping[str, Reference]) -> dict[str, Any]:
    """The pass marks as metrics.json and evaluate.json state them: each profile's bounds with the demonstrations'
    figures it was judged against (the contact bound as computed); the spec itself goes beside it (header())."""
    out: dict[str, Any] = {}
    for name in PROFILES:
        p, ref = task.profile(name), refs[name]
        bound, how = ref.contact_bound(p.contact)
        doc = {"play_duration": p.play_duration, "stroke_window": list(p.stroke_window), "min_strokes": p.min_strokes,
               "tolerance": p.tolerance.period, "tolerance_interval": p.tolerance.interval,
               "tolerance_length": p.tolerance.length, "contact": bound, "contact_rule": how,
               "reference_period": ref.period, "reference_interval": ref.interval, "reference_length": ref.length,
               "reference_first_stroke": list(ref.first_stroke_range), "reference_source": ref.source}
        if name == "pass":
            out |= doc
        else:
            out["strict"] = doc
    return out


def finite(x: Any) -> Any:
    """NaN and infinities as null, so that metrics.json is strict JSON."""
    if isinstance(x, float):
        return x if math.isfinite(x) else None
    if isinstance(x, dict):
        return {k: finite(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [finite(v) for v in x]
    return x
