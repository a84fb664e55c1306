"""The demo's report folder: report.md, observations.json, metrics.json and the figures."""

from __future__ import annotations

import functools
import json
import math
import string
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from kinova_bcil.config import CalibrationConfig, default_loop, dump_yaml, paper_calibration, paper_gains
from kinova_bcil.fileio import atomic_write_text
from kinova_bcil.tasks.demo.analysis import DemoResult, condition_doc, finite, run_entry, verdicts
from kinova_bcil.tasks.demo.config import DemoConfig
from kinova_bcil.tasks.spec import describe, judge


@functools.cache
def _prose_blocks() -> dict[str, str]:
    """prose.md's blocks by name: each block's lines joined with spaces (see the file's own note)."""
    text = resources.files("kinova_bcil.tasks.demo").joinpath("prose.md").read_text(encoding="utf-8")
    blocks: dict[str, str] = {}
    for chunk in text.split("\n@@ ")[1:]:
        name, _, body = chunk.partition("\n")
        blocks[name.strip()] = " ".join(ln.rstrip() for ln in body.strip("\n").splitlines() if ln.strip())
    return blocks


def prose(name: str, **values: str) -> str:
    """A paragraph of prose.md with the run's numbers filled in (values already formatted)."""
    return string.Template(_prose_blocks()[name]).substitute(values)


def fmt(x: float, spec: str = ".3g") -> str:
    return "n/a" if not math.isfinite(x) else format(x, spec)


def joint_table(rows: list[tuple[str, Any, str]]) -> list[str]:
    """A Markdown table with one column per joint: rows of (label, six values, format spec)."""
    out = ["| | " + " | ".join(f"joint {j}" for j in range(6)) + " |", "| --- " * 7 + "|"]
    return out + [f"| {label} | " + " | ".join(format(float(v), spec) for v in vals) + " |"
                  for label, vals, spec in rows]


def position_error_lines(res: DemoResult, demo_eps: list[Any], window: tuple[float, float],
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
    out += joint_table([("demonstrations (mean)", 1e3 * d, ".2f")]
                        + [(f"play {label}", 1e3 * e, ".2f") for label, e in pols])
    worst = max((float(np.nanmax(e / np.maximum(d, 1e-9))) for _, e in pols), default=float("nan"))
    if worst > 5:
        g = paper_gains()
        jkp = cal.inertia[1] * g.kp[1]  # the law's position gain on joint 1 (Nm/rad)
        out += ["", prose("prediction_strays", worst=f"{worst:.0f}", jkp=f"{jkp:.0f}",
                          force_sum=f"{0.01 * jkp / g.kf[1]:.1f}")]
    return out


def model_folder(res: DemoResult) -> str:
    """The folder of the network the demo played: the last DAgger round's, or model/."""
    return f"model_dagger{res.dagger[-1]['round']}" if res.dagger else "model"


def write_report(out: Path, cfg: DemoConfig, res: DemoResult, cal: CalibrationConfig, reports: list[Any], tr: Any,
                  teleop_stats: dict[str, float], figures: list[str], demo_eps: list[Any],
                  window: tuple[float, float]) -> None:
    from kinova_bcil.tasks.metrics import mopping_metrics

    lines = ["# kinova-bcil demo report", "",
             f"Simulated Kinova Gen2 pair, Table II gains; {cfg.n_demos} demonstrations; LSTM "
             f"{cfg.model.num_layers} x {cfg.model.hidden_size}. Metrics over the stroke phase "
             f"{window[0]:g}-{window[1]:g} s of each run; judged by the {res.task.title()}.", "",
             f"Recipe: **{cfg.recipe}** ({recipe_line(cfg)}).", "",
             "## Stage wall times", ""]
    lines += plan_lines(res)
    lines += ["", "## Identification", "", "| joint | J identified (kg m^2) | J Table I | std. error |",
              "| --- | --- | --- | --- |"]
    table_i = paper_calibration().inertia
    se = cal.inertia_stderr or [float("nan")] * 6
    for j in range(6):
        lines.append(f"| {j} | {cal.inertia[j]:.4f} | {table_i[j]:.3f} | {fmt(se[j])} |")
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
                         f"{fmt(m.stroke_length)} | {fmt(m.stroke_frequency)} |")
    lines += ["", "## Training", "",
              f"{tr.epochs_run} epochs in {tr.precision} (precision "
              f"{cfg.train.precision}), best validation MSE {tr.best_val:.4g} (normalised units) at epoch "
              f"{tr.best_epoch}{', stopped early' if tr.stopped_early else ''}. Metrics per epoch: "
              f"`{model_folder(res)}/metrics.csv`.", ""]
    if res.dagger:
        lines += ["## DAgger", "",
                  f"After the first training, {len(res.dagger)} round(s) of DAgger (Ross et al. 2011): the operator "
                  "demonstrates again while the selected policy leads a share of the slave's reference (the slave's "
                  "law follows (1 - share) master + share prediction), so the recordings hold the states the policy "
                  "reaches and the operator's answer to them; then the network trains on every recording so far, "
                  + (f"warm-started from the policy that led for {cfg.dagger_warm_epochs} epochs at "
                     f"{cfg.dagger_warm_lr:g} x the learning rate" if cfg.dagger_warm_epochs else "anew")
                  + ", and its checkpoint is selected again. The figures above and below are the last round's.",
                  "", "| round | demonstrations | policy's share | led by | pad on desk (% of run) | "
                  "max RMS theta_m - theta_s (mrad) |", "| --- | --- | --- | --- | --- | --- |"]
        lines += [f"| {d['round']} | {d['episodes']} | {d['share']:.2f} | {Path(d['guide']).parent.name} "
                  f"({d['guide_selected']}) | {100 * d['contact_share_mean']:.1f} | {d['rms_error_max_mrad']:.1f} |"
                  for d in res.dagger]
        lines.append("")
    if tr.val_rms is not None and len(tr.val_rms) == 18:
        r = np.asarray(tr.val_rms)
        lines += ["RMS error of the 20 ms predictions on the validation episodes (best.pt), per channel:", ""]
        lines += joint_table([("theta (mrad)", 1e3 * r[:6], ".2f"), ("dtheta (mrad/s)", 1e3 * r[6:12], ".2f"),
                               ("tau (Nm)", r[12:], ".3f")])
        lines.append("")
    task, ref = res.task, res.refs["pass"]
    ref_p, ref_l = ref.period, ref.length
    cond_text = describe(task, "pass", ref)
    if res.demo_strokes:
        ok = sum(judge(task, "pass", k, 0, ref).meets for k in res.demo_strokes)
        shares = [100 * k.contact_share for k in res.demo_strokes]
        lo, hi = ref.first_stroke_range
        lines += [f"Strokes of the demonstrations (complete in the stroke window): "
                  f"{', '.join(str(k.count) for k in res.demo_strokes)}; mean period {fmt(ref_p)} s, mean interval "
                  f"{fmt(ref.interval)} s, mean length {fmt(ref_l)} m; the pad on the desk "
                  f"{fmt(min(shares), '.1f')}-{fmt(max(shares), '.1f')}% of stroke time; the first stroke starting "
                  f"at {fmt(lo, '.1f')}-{fmt(hi, '.1f')} s. "
                  f"{ok} of {len(res.demo_strokes)} meet the play condition themselves (without the force test).", ""]
    if res.selection:
        val = {int(r["epoch"]): float(r["val_mse"]) for r in tr.history}
        lines += ["## Checkpoint selection", "",
                  f"Played: **{res.selected}**, chosen among epochs {[c.epoch for c in res.selection]} by "
                  f"closed-loop runs at {', '.join(n for n, _, _ in cfg.selection_runs())} (none of the lengths "
                  "reported below): safe and complete first, then the most runs meeting the play condition "
                  f"({cond_text}), then the most strokes, then the longest mean share.", "",
                  "| epoch | validation MSE | runs meeting the condition | strokes, mean of the runs | pad on desk, "
                  "mean of the runs (% of stroke time) | excess-force events | completed |",
                  "| --- | --- | --- | --- | --- | --- | --- |"]
        lines += [f"| {c.epoch} | {fmt(val.get(c.epoch, float('nan')), '.4g')} | {c.met} of {c.runs} | "
                  f"{c.strokes_mean:.1f} | {100 * c.contact_mean:.1f} | {c.excess} | {'yes' if c.completed else 'no'} |"
                  for c in res.selection]
        lines.append("")
    title = "policy beside motion copying" + (" and conventional imitation learning" if res.il_plays else "")
    lines += [f"## Autonomous mopping: {title}", "",
              prose("mopping_intro", condition=cond_text,
                    strict=describe(task, "strict", res.refs["strict"])), "",
              "| run | strokes | stroke period (s) | stroke interval (s) | stroke length (m) | pad on desk (% of "
              "stroke time) | pad on desk (% of window) | force mean (N) | force peak (N) | excess-force events | "
              "first stroke starts (s) | meets the condition | strict |",
              "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    triples = [(pol, base, *([res.il_plays[i]] if res.il_plays else [])) for i, (pol, base) in enumerate(res.plays)]
    judged = {id(p): verdicts(p, task, res.refs) for group in triples for p in group}
    for group in triples:
        for p in group:
            m, k = p.metrics, p.strokes
            v = judged[id(p)]
            lines.append(f"| {p.label} | {k.count} | {fmt(k.period_mean)} | {fmt(k.interval_mean)} | "
                         f"{fmt(k.length_mean)} | {fmt(100 * k.contact_share, '.1f')} | "
                         f"{fmt(100 * m.contact_share, '.1f')} | {fmt(m.force_mean)} | {fmt(m.force_peak)} | "
                         f"{m.excess_events} | {fmt(v['pass'].first_stroke, '.1f')} | "
                         f"{'yes' if v['pass'].meets else 'no: ' + '; '.join(v['pass'].misses)} | "
                         f"{'yes' if v['strict'].meets else 'no: ' + '; '.join(v['strict'].misses)} |")
    if demo_m:
        lines += ["", f"Demonstrations for comparison: {fmt(ref_p)} s and {fmt(ref_l)} m a stroke (means over "
                  f"their strokes); over the window, travel {np.nanmean([m.stroke_length for m in demo_m]):.3f} m "
                  f"peak to peak at {np.nanmean([m.stroke_frequency for m in demo_m]):.3f} Hz."]
    lines += position_error_lines(res, demo_eps, window, cal)
    steps = round(task.play_duration / default_loop().network_period)
    lines += ["", "Network steps whose input lay more than 0.5 (normalised) beyond the training range, and was "
              "clipped: " + ", ".join(f"{p.label.removeprefix('policy ')} {p.clipped}" for p, _ in res.plays)
              + f" (of about {steps} per run)."]
    pol_ok = all(judged[id(p)]["pass"].meets for p, _ in res.plays)
    base_ok = all(judged[id(b)]["pass"].meets for _, b in res.plays)
    il_text = ""
    if res.il_plays:
        il_ok = all(judged[id(p)]["pass"].meets for p in res.il_plays)
        il_text = f" Conventional IL: **{'yes' if il_ok else 'no'}**."
    lines += ["", f"Policy meets the play condition in every run: **{'yes' if pol_ok else 'no'}**. Motion copying: "
              f"**{'yes' if base_ok else 'no'}**.{il_text}"]
    if base_ok:
        lines += ["", prose("baseline_does_as_well")]
    o = res.observations
    lines += ["", "## The paper's two observations", ""]
    if o.get("angle_holds") is None:
        lines.append("Not evaluated: the runs are shorter than the stroke window.")
    else:
        lines += observation_lines(o, res, cfg)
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
        prose("no_clips")]
    lines += ["", "## Task spec", "", f"The {task.title()}, fingerprint {task.fingerprint()}:", "", "```yaml",
              dump_yaml(task).rstrip(), "```"]
    lines += ["", "Files: `calibration.yaml`, `demos*.h5` (one per simulator process), `model/`"
              + (f", `dagger*.h5` and `model_dagger*/` (DAgger rounds, `{model_folder(res)}/` played)"
                 if res.dagger else "")
              + (", `model_il/` (conventional IL)" if res.il_plays else "")
              + ", `play*.h5`, `observations.json`, `metrics.json` (every run's figures).", ""]
    atomic_write_text(out / "report.md", "\n".join(lines))
    atomic_write_text(out / "observations.json", json.dumps(
        {"stage_times": res.stage_times, "observations": o,
         "plan": [] if res.progress is None else [{"stage": n, "estimate_s": e, "actual_s": a}
                                                  for n, e, a in res.progress.table()],
         "plays": [{"label": p.label, **p.metrics.as_dict()} for pair in res.plays for p in pair]}, indent=2))
    write_metrics_json(out / "metrics.json", cfg, res, demo_eps)


def recipe_line(cfg: DemoConfig) -> str:
    """How the recipe spent the epochs, in words."""
    rounds = f"{cfg.dagger_rounds} DAgger round{'s' if cfg.dagger_rounds != 1 else ''}"
    dagger = (f"{rounds}, each warm-started from the leading policy for {cfg.dagger_warm_epochs} epochs at "
              f"{cfg.dagger_warm_lr:g} x the learning rate" if cfg.dagger_warm_epochs is not None
              else f"{rounds}, each trained anew")
    return (f"policy {cfg.train.max_epochs} epochs, selection among {sorted(set(cfg.select_epochs))}; {dagger}, "
            f"selection among {cfg.dagger_candidates()}; conventional IL {cfg.il_max_epochs()} epochs")


def plan_lines(res: DemoResult) -> list[str]:
    """The stages' wall times beside the plan's estimates made before any work."""
    if res.progress is None:
        return ["| stage | wall time (s) |", "| --- | --- |",
                *[f"| {k} | {v:.1f} |" for k, v in res.stage_times.items()]]
    rows = res.progress.table()
    lines = ["| stage | estimate before the run (s) | wall time (s) | actual / estimate |", "| --- | --- | --- | --- |"]
    for name, est, act in rows:
        ratio = f"{act / est:.2f}" if act is not None and est > 0 else "-"
        lines.append(f"| {name} | {est:.1f} | {'-' if act is None else f'{act:.1f}'} | {ratio} |")
    est_all = sum(e for _, e, _ in rows)
    total = res.stage_times.get("total", float("nan"))
    lines.append(f"| total | {est_all:.1f} | {total:.1f} | {total / est_all:.2f} |")
    return lines


def observation_lines(o: dict[str, Any], res: DemoResult, cfg: DemoConfig) -> list[str]:
    """The report's items on the paper's observations, each with its explanation under it (the two lengths named
    as cfg.play_lengths has them; the observations' keys keep the paper's 480 and 530)."""
    short, long_ = (f"{1000 * x:.0f} mm" for x in cfg.play_lengths)
    lines = []
    how = ("each run's strokes resampled onto a common phase axis and averaged, then the two mean strokes compared"
           if o.get("angle_aligned") == "phase" else
           "sample by sample over the stroke window, since a run has no complete stroke to align by phase")
    lines.append(
        f"1. Angle responses at {short} and {long_} are close: largest RMS difference / stroke amplitude over the "
        f"moving joints = {o['angle_ratio']:.3f} (criterion < 0.25; {how}): "
        f"**{'holds' if o['angle_holds'] else 'does not hold'}**. "
        f"RMS differences (rad): {np.round(o['angle_rms_diff'], 4).tolist()}; stroke amplitudes (rad): "
        f"{np.round(o['angle_stroke_amplitude'], 4).tolist()}."
    )
    if o.get("angle_aligned") == "phase":
        def num(key: str) -> str:
            v = o.get(key)
            return fmt(float(v)) if v is not None else "n/a"

        lines.append(
            f"   Strokes compared: {o['strokes_480']} at {short}, {o['strokes_530']} at {long_}. The shape alone (each "
            f"mean stroke less its own mean): {num('angle_shape_ratio')}. In the two demonstrations nearest the "
            f"lengths, the same measure gives {num('demo_angle_ratio')} (shape alone {num('demo_angle_shape_ratio')})."
        )
    elif not o["angle_holds"]:
        f480 = res.plays[0][0].metrics.stroke_frequency
        f530 = res.plays[1][0].metrics.stroke_frequency
        lines.append(prose("angle_not_aligned", f480=f"{f480:.3f}", f530=f"{f530:.3f}", short=short, long=long_))
    a480, a530 = o.get("tau1_amp_strokes_480") or [], o.get("tau1_amp_strokes_530") or []
    if o.get("torque_per_stroke"):
        lines.append(
            f"2. Joint 1 torque amplitude larger at {short} than at {long_}, stroke by stroke: "
            f"{np.round(a480, 2).tolist()} Nm against {np.round(a530, 2).tolist()} Nm (means {np.mean(a480):.2f} vs "
            f"{np.mean(a530):.2f} Nm): **{'holds' if o['torque_holds'] else 'does not hold'}**."
        )
        d480, d530 = o.get("demo_tau1_amp_strokes_480") or [], o.get("demo_tau1_amp_strokes_530") or []
        if d480 and d530:
            larger = "larger" if np.mean(d480) > np.mean(d530) else "not larger"
            lines.append(f"   In the demonstrations nearest the two lengths: means {np.mean(d480):.2f} vs "
                         f"{np.mean(d530):.2f} Nm a stroke ({larger} at the shorter mop).")
    else:
        lines.append(
            f"2. Joint 1 torque amplitude larger at {short} than at {long_}: {o['tau1_amp_480']:.3f} Nm vs "
            f"{o['tau1_amp_530']:.3f} Nm over the window (means {o['tau1_mean_480']:.3f} vs "
            f"{o['tau1_mean_530']:.3f} Nm; a run has no complete stroke to measure stroke by stroke): "
            f"**{'holds' if o['torque_holds'] else 'does not hold'}**."
        )
    if not o["torque_holds"]:
        lines.append("   Why: " + torque_why(o, short, long_))
    reach = cfg.operator.approach_time
    c480, c530 = o.get("first_contact_480", float("nan")), o.get("first_contact_530", float("nan"))
    touched = math.isfinite(c530) and c530 < reach
    lines.append(
        f"3. At {long_} the mop touches the desk while the arm is still reaching the posture (the paper's did): "
        f"the pad first touched at {fmt(c530, '.1f')} s at {long_} and {fmt(c480, '.1f')} s at {short}, the reach "
        f"ending at {reach:.0f} s and the strokes starting at {cfg.operator.strokes_start:.0f} s: "
        f"**{'it does' if touched else 'it does not'}**."
    )
    return lines


def torque_why(o: dict[str, Any], short: str, long_: str) -> str:
    """Why joint 1's torque amplitude is not larger at the shorter mop (`short`) in play, from the run's own
    numbers."""
    text = prose("torque_why", force480=f"{o['force_mean_480']:.1f}", force530=f"{o['force_mean_530']:.1f}",
                 freq480=f"{o['stroke_frequency_480']:.3f}", freq530=f"{o['stroke_frequency_530']:.3f}",
                 short=short, long=long_)
    d480, d530 = o.get("demo_tau1_amp_480"), o.get("demo_tau1_amp_530")
    if d480 is None or d530 is None or not (math.isfinite(d480) and math.isfinite(d530)):
        return text + " " + prose("torque_see_figures")
    l480, l530 = (1000 * x for x in o["demo_lengths"])
    text += " " + prose("torque_demos", l480=f"{l480:.0f}", l530=f"{l530:.0f}", d480=f"{d480:.2f}", d530=f"{d530:.2f}")
    return text + " " + prose("torque_holds_in_demos" if d480 > d530 else "torque_fails_in_demos")


def write_metrics_json(path: Path, cfg: DemoConfig, res: DemoResult, demo_eps: list[Any]) -> None:
    """Every run of the demo in one machine-readable file: demonstrations, selection runs and reported runs."""
    task = res.task
    runs: list[dict[str, Any]] = []
    strict = task.demonstration_strokes("strict", demo_eps)
    for ep, k, ks in zip(demo_eps, res.demo_strokes, strict, strict=False):
        v = judge(task, "pass", k, 0, res.refs["pass"])
        runs.append({"role": "demonstration", "method": "teleoperation", "label": str(ep.name), "seed": cfg.seed,
                     "mop_length": float(ep.mop_length), "change": None, "meets_condition": v.meets,
                     **k.as_dict(), "first_stroke_start": v.first_stroke,
                     "strict": judge(task, "strict", ks, 0, res.refs["strict"]).as_dict()})
    runs += [run_entry(p, "select", cfg.seed, task, res.refs, epoch=e, round=r)
             for r, e, p in [*res.earlier_selection_runs, *((len(res.dagger), e, p) for e, p in res.selection_runs)]]
    played = [p for pair in res.plays for p in pair] + res.il_plays
    runs += [run_entry(p, "play", cfg.seed, task, res.refs) for p in played]
    doc = {"task": task.header(), "condition": condition_doc(task, res.refs),
           "selected": res.selected, "model": model_folder(res), "dagger": res.dagger, "runs": runs}
    atomic_write_text(path, json.dumps(finite(doc), indent=2, allow_nan=False))


def figures(out: Path, policy_runs: list[tuple[Path, int]]) -> list[str]:
    """The paper's figures 5-8: angle and torque of the policy runs at 480 mm, 530 mm and through the change, each
    given as (play file, episode index)."""
    from kinova_bcil.recording.plot import plot_episode
    from kinova_bcil.recording.reader import read_episode

    names = []
    for (f, idx), tag in zip(policy_runs, ("480", "530", "480_to_530"), strict=True):
        ep = read_episode(f, idx)
        for what, fig in (("theta", "angle"), ("tau", "torque")):
            name = f"fig_{fig}_{tag}.png"
            plot_episode(ep, out / name, what=(what,))
            names.append(name)
    return names
