"""The task spec: it loads and validates, judges hand-made runs with known answers, keeps the earlier verdict as
`strict`, prints the verdict at the end of `bcil play`, and its fingerprint follows its values."""

from __future__ import annotations

import json
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
import yaml
from click.testing import CliRunner

from kinova_bcil.cli.main import cli
from kinova_bcil.config import default_arm, default_path
from kinova_bcil.errors import ConfigError
from kinova_bcil.tasks import metrics
from kinova_bcil.tasks.metrics import PlayCondition, mopping_metrics, reference_strokes, stroke_metrics
from kinova_bcil.tasks.spec import Reference, judge, judge_run, load_task, references

DT = 0.001


def run_trace(starts: list[float], period: float, duration: float, length: float = 0.2, lift: float = 0.0,
              excess_at: float | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """time, pad force (N), pad xy (m) of a run of `duration` s: one raised-cosine stroke of `period` s from each
    start, the pad off the desk for the first `lift` share of each stroke and pressing 12 N otherwise; with
    `excess_at`, 80 N for 0.1 s from that time."""
    t = np.arange(0.0, duration, DT)
    x = np.zeros_like(t)
    f = np.full_like(t, 12.0)
    for s0 in starts:
        sel = (t >= s0) & (t < s0 + period)
        x[sel] = 0.5 * length * (1 - np.cos(2 * np.pi * (t[sel] - s0) / period))
        f[(t >= s0) & (t < s0 + lift * period)] = 0.0
    if excess_at is not None:
        f[(t >= excess_at) & (t < excess_at + 0.1)] = 80.0
    return t, f, np.stack([0.3 + x, np.full_like(x, -0.1)], axis=1)


def episode(t: np.ndarray, f: np.ndarray, xy: np.ndarray) -> SimpleNamespace:
    """A recorded demonstration as the spec reads one: time and the pad's extras."""
    return SimpleNamespace(time=t, extras={"pad_force": f, "pad_x": xy[:, 0], "pad_y": xy[:, 1]})


# five 58 s demonstrations: four 10 s strokes from 16 s, 0.2 m, the pad down 95, 90, 85, 80 and 99% of stroke time
LIFTS = (0.05, 0.10, 0.15, 0.20, 0.01)
DEMOS = [episode(*run_trace([16, 26, 36, 46], 10.0, 58.0, lift=lift)) for lift in LIFTS]
# the runs of test_strict_is_the_verdict_of_before, with the misses the code before the spec gave them (run there)
RUNS = {
    "late and slow": ((run_trace([20, 32, 44, 56], 12.0, 74.0, lift=0.16), True),
                      ["3 of 4 strokes", "pad on desk 84.0% of stroke time"]),
    "rests at the turns": ((run_trace([16, 30, 44, 58], 10.0, 74.0), True), ["3 of 4 strokes"]),
    "stopped, one excess": ((run_trace([16, 26], 10.0, 40.0, excess_at=20.0), False),
                            ["2 of 4 strokes", "1 excess-force event(s)", "stopped"]),
    "short strokes": ((run_trace([17, 27, 37, 47], 10.0, 74.0, length=0.14, lift=0.05), True),
                      ["stroke length 0.140 m against 0.200 m"]),
    "stopped at its end": ((run_trace([16, 26, 36, 46], 10.0, 58.0, lift=0.05), False), ["stopped"]),
}


def test_the_default_spec_holds_the_owners_decisions() -> None:
    s = load_task()
    assert (s.version, s.task, s.demonstration_duration, s.play_duration) == ("2", "mopping", 58.0, 74.0)
    assert s.stroke_window == (16.0, 71.3) and s.min_strokes == 4
    assert (s.tolerance.period, s.tolerance.interval, s.tolerance.length) == (0.25, 0.25, 0.25)
    assert s.contact.percentile == 10 and s.contact.share is None and s.fallback.contact == 0.873
    assert (s.strict.play_duration, s.strict.stroke_window, s.strict.contact.share) == (58.0, (16.0, 56.0), 0.9)
    assert s.strict.tolerance.interval is None and s.strict.min_strokes == 4
    # the listeners that run without a spec (force guard, live status) count as the default spec does
    assert (s.contact_force, s.safe_force, s.stroke_hysteresis, s.stroke_smoothing) == (
        metrics.CONTACT_FORCE, metrics.SAFE_FORCE, metrics.HYSTERESIS, metrics.SMOOTH)
    # the window's end: four strokes at the slowest tempo the period bound allows the demonstrations' 11.06 s
    assert s.stroke_window[0] + s.min_strokes * (1 + s.tolerance.period) * s.fallback.period == pytest.approx(71.3)
    quick = load_task(quick=True)
    assert quick.version == "2-quick" and quick.demonstration_duration == 13.0
    assert s.source.endswith("task_mopping.yaml") and quick.source.endswith("task_mopping_quick.yaml")
    # reports name the package's own spec by its place in the project, not by this machine's path
    assert s.header()["file"] == "data/task_mopping.yaml" and s.title().endswith(", data/task_mopping.yaml)")


def _write(tmp: Path, name: str, edit: dict[str, object] | None = None, drop: str | None = None) -> Path:
    data = yaml.safe_load(default_path("task_mopping.yaml").read_text())
    for dotted, value in (edit or {}).items():
        *path, key = dotted.split(".")
        node = data
        for k in path:
            node = node[k]
        node[key] = value
    if drop:
        del data[drop]
    p = tmp / name
    p.write_text(yaml.safe_dump(data))
    return p


@pytest.mark.parametrize(("edit", "drop", "words"), [
    ({"stroke_window": [16.0, 80.0]}, None, "stroke_window 16-80 s must lie within the 74 s run"),
    ({"strict.stroke_window": [56.0, 16.0]}, None, "strict"),
    ({"contact": {"percentile": 10, "share": 0.9}}, None, "give one of percentile"),
    ({"contact.percentile": 110}, None, "contact.percentile"),
    ({"tolerance.period": True}, None, "true/false is not a number"),
    ({"safe_force": 500.0}, None, "at most at the 120 N"),
    ({"extra_bound": 1}, None, "extra_bound"),
    ({}, "version", "version"),
    ({"task": "sweeping"}, None, "task"),
])
def test_a_bad_spec_is_one_line_naming_file_and_field(tmp_path: Path, edit: dict[str, object], drop: str | None,
                                                      words: str) -> None:
    p = _write(tmp_path, "bad.yaml", edit, drop)
    with pytest.raises(ConfigError) as e:
        load_task(p)
    text = str(e.value)
    assert text.startswith(str(p)) and "field '" in text and words in text and "\n" not in text, text


def test_a_spec_file_that_is_not_one_is_refused_by_the_cli_in_one_line(tmp_path: Path) -> None:
    (tmp_path / "broken.yaml").write_text("version: [2\n")
    replay = tmp_path / "d.h5"
    replay.write_bytes(b"")  # never read: the spec is refused first
    for path, words in [(tmp_path / "none.yaml", "no such file"), (tmp_path / "broken.yaml", "not valid YAML"),
                        (_write(tmp_path, "bad.yaml", {"min_strokes": 0}), "min_strokes")]:
        r = CliRunner().invoke(cli, ["play", "--replay", str(replay), "--task", str(path)])
        assert r.exit_code != 0 and "Traceback" not in r.output and words in r.output, r.output
        assert len(r.output.strip().splitlines()) == 1, r.output


def test_a_spec_for_other_demonstrations_is_refused_before_anything_runs(tmp_path: Path) -> None:
    out = tmp_path / "report"
    for cmd in (["demo"], ["evaluate"]):
        r = CliRunner().invoke(cli, [*cmd, "--quick", "--out", str(out), "--task", str(default_path(
            "task_mopping.yaml"))])
        assert r.exit_code != 0 and "Traceback" not in r.output, r.output
        assert "demonstration_duration" in r.output and "lasts 13 s" in r.output, r.output
        assert not out.exists()


def test_the_reference_is_the_demonstrations_own() -> None:
    spec = load_task()
    refs = references(spec, DEMOS, "five hand-made demonstrations")
    ref = refs["pass"]
    assert ref.period == pytest.approx(10.0, abs=0.01) and ref.interval == pytest.approx(10.0, abs=0.01)
    assert ref.length == pytest.approx(0.2, abs=1e-3)
    assert ref.first_stroke_range == pytest.approx((16.0, 16.0), abs=0.01)
    # contact shares 0.80, 0.85, 0.90, 0.95, 0.99: the 10th percentile lies 0.4 of the way from the 1st to the 2nd
    bound, how = ref.contact_bound(spec.contact)
    assert bound == pytest.approx(0.82, abs=1e-3) and how == "10th percentile of 5 demonstrations"
    assert refs["strict"].contact_bound(spec.strict.contact) == (0.9, "fixed 90.0%")
    fb = Reference.fallback(spec, "no files")
    assert fb.contact_bound(spec.contact)[0] == 0.873 and "fallback" in fb.source and fb.is_fallback


def test_runs_under_the_spec_against_hand_made_strokes() -> None:
    spec = load_task()
    refs = references(spec, DEMOS, "hand-made")

    def both(name: str) -> tuple[object, object]:
        (trace, done), _ = RUNS[name]
        return tuple(judge_run(spec, p, *trace, done, refs[p]) for p in ("pass", "strict"))

    # 12 s strokes from 20 s: the fourth ends at 68 s, inside the 74 s run and its middle (62 s) in the window;
    # the period (12 s) and interval within 25% of 10 s, the pad down 84% against the demonstrations' 82%
    ok, strict = both("late and slow")
    assert ok.meets and ok.strokes.count == 4 and ok.contact_bound == pytest.approx(0.82, abs=1e-3)
    assert ok.strokes.period_mean == pytest.approx(12.0, abs=0.02)
    assert ok.first_stroke == pytest.approx(20.0, abs=0.02)  # outside the demonstrations' 16 s: reported, not judged
    assert not strict.meets and strict.strokes.count == 3
    # 10 s strokes with 4 s of rest at each turn: the tempo bound sees the rests through the interval only
    ok, strict = both("rests at the turns")
    assert ok.misses == ("stroke interval 14.00 s against 10.00 s",)
    assert ok.strokes.period_mean == pytest.approx(10.0, abs=0.02)
    assert strict.misses == ("3 of 4 strokes",)  # no interval bound there
    # a run stopped at 40 s misses by being stopped, whichever profile; a 58 s run passes strict but not the spec
    ok, strict = both("stopped, one excess")
    assert ok.misses[-1] == "stopped" and strict.misses[-1] == "stopped" and ok.excess_events == 1
    (trace, _), _ = RUNS["stopped at its end"]
    ok58, strict58 = (judge_run(spec, p, *trace, True, refs[p]) for p in ("pass", "strict"))
    assert ok58.misses == ("a 58.0 s run, not 74 s",) and strict58.meets
    # a 74 s run stopped after 58 s: the 58 s run it began with was not stopped
    t, f, xy = run_trace([16, 26, 36, 46], 10.0, 65.0, lift=0.05)
    assert judge_run(spec, "strict", t, f, xy, False, refs["strict"]).meets
    assert judge_run(spec, "pass", t, f, xy, False, refs["pass"]).misses[-1] == "stopped"
    # the verdict as metrics.json holds it
    d = ok.as_dict()
    assert d["meets_condition"] is False and d["first_stroke_start"] == pytest.approx(16.0, abs=0.02)
    assert d["contact_bound"] == ok.contact_bound and d["strokes"] == 2


@pytest.mark.parametrize("name", list(RUNS))
def test_strict_is_the_verdict_of_before(name: str) -> None:
    """The strict profile gives each run the verdict the code before the spec gave it: the misses below were
    printed by that code on these traces; and they are what the metric functions' defaults with the old
    condition (4 strokes, 25%, 90%) give on the run's first 58 s."""
    spec = load_task()
    (trace, done), before = RUNS[name]
    v = judge_run(spec, "strict", *trace, done, references(spec, DEMOS, "hand-made")["strict"])
    assert list(v.misses) == before
    t, f, xy = trace
    keep = t < 58.0
    old = PlayCondition(min_strokes=4, period=0.25, length=0.25, contact=0.9)
    ref = reference_strokes([stroke_metrics(d.time, d.extras["pad_force"], np.stack(
        [d.extras["pad_x"], d.extras["pad_y"]], axis=1), (16.0, 56.0)) for d in DEMOS])
    k = stroke_metrics(t[keep], f[keep], xy[keep], (16.0, 56.0))
    m = mopping_metrics(t[keep], f[keep], xy[keep], (16.0, 56.0))
    assert list(v.misses) == old.failures(k, m.excess_events, ref) + ([] if done else ["stopped"])


def test_a_demonstration_is_judged_without_a_run_length() -> None:
    spec = load_task()
    refs = references(spec, DEMOS, "hand-made")
    k = spec.demonstration_strokes("pass", DEMOS[:1])[0]
    assert judge(spec, "pass", k, 0, refs["pass"]).meets  # 58 s long, but not a play run


def test_the_fingerprint_follows_the_values_not_the_layout(tmp_path: Path) -> None:
    spec = load_task()
    same = tmp_path / "same.yaml"
    same.write_text(yaml.safe_dump(yaml.safe_load(default_path("task_mopping.yaml").read_text()), sort_keys=True))
    assert load_task(same).fingerprint() == spec.fingerprint()  # no comments, another order: the same spec
    fps = {spec.fingerprint()}
    for edit in ({"stroke_window": [16.0, 71.0]}, {"contact.percentile": 20}, {"version": "3"},
                 {"strict.contact.share": 0.85}, {"fallback.contact": 0.88}):
        fps.add(load_task(_write(tmp_path, "x.yaml", edit)).fingerprint())
    assert len(fps) == 6
    h = spec.header()
    assert h["version"] == "2" and h["fingerprint"] == spec.fingerprint() and h["spec"]["play_duration"] == 74.0


def test_a_resumed_evaluation_says_it_was_judged_by_another_spec(tmp_path: Path) -> None:
    from kinova_bcil.tasks.evaluate import _earlier_task

    spec, lines = load_task(), []
    report = tmp_path / "evaluate.json"
    report.write_text(json.dumps({"task": {"version": "1", "fingerprint": "0" * 64}}))
    _earlier_task(report, spec, lines.append)
    assert len(lines) == 1 and "version 1" in lines[0] and "judged anew" in lines[0]
    report.write_text(json.dumps({"task": spec.header()}))
    _earlier_task(report, spec, lines.append)
    report.write_text(json.dumps({"condition": {}}))  # an evaluation from before the spec
    _earlier_task(report, spec, lines.append)
    assert len(lines) == 2 and "no task spec" in lines[1]


def _demonstrations(path: Path) -> None:
    """Two 12 s demonstrations as a recording holds them: the master held at home (a replay that makes no
    stroke), the pad's signals two 3 s strokes of 0.2 m from 3 s, down 90% and 80% of stroke time."""
    from kinova_bcil.recording import RecordingFile
    from kinova_bcil.types import ArmSample, ArmState, CycleSample

    home, zero = np.asarray(default_arm().home), np.zeros(6)
    # written as fast as Python goes: a generous wait for room in the queue, so that no block is dropped
    with RecordingFile(path, writer="thread", put_timeout=5.0) as rf:
        for lift in (0.1, 0.2):
            t, f, xy = run_trace([3.0, 6.0], 3.0, 12.0, lift=lift)
            rec = rf.begin_episode({"control_period": DT, "mop_length": 0.5}, extras=["pad_force", "pad_x", "pad_y"])
            for k in range(t.size):
                arm = ArmSample(ArmState(home, zero, zero, zero, k * DT), zero, zero)
                rec(CycleSample(k, k * DT, arm, arm, {"pad_force": float(f[k]), "pad_x": float(xy[k, 0]),
                                                      "pad_y": float(xy[k, 1])}))
            rec.end(completed=True)


def test_play_ends_with_the_verdict_under_the_given_spec(tmp_path: Path) -> None:
    data = tmp_path / "demos.h5"
    _demonstrations(data)
    spec = _write(tmp_path, "short.yaml", {"version": "t1", "demonstration_duration": 12.0, "play_duration": 12.0,
                                           "stroke_window": [2.0, 10.0], "min_strokes": 2,
                                           "strict.play_duration": 12.0, "strict.stroke_window": [2.0, 9.0],
                                           "strict.min_strokes": 1})
    r = CliRunner().invoke(cli, ["play", "--replay", str(data), "--duration", "0.5", "--task", str(spec)])
    assert r.exit_code == 0, r.output
    out = r.output
    assert f"verdict under the task spec mopping version t1 ({load_task(spec).fingerprint()[:12]}, {spec})" in out
    assert "misses: 0 of 2 strokes; a 0.5 s run, not 12 s" in out
    # the bounds are the replayed file's demonstrations': 3 s strokes of 0.2 m, contact 80 and 90%
    assert "at least 81.0 (10th percentile of 2 demonstrations)" in out
    assert "within 25% of 3.00" in out and "within 25% of 0.19" in out  # the travel smoothed over 0.2 s
    assert f"demonstrations: the 2 demonstrations of {data}" in out
    assert "not judged; demonstrations 3.0-3.0" in out
    assert "strict (12 s, strokes in 2-9 s, pad down 90.0%): 0 strokes, misses: 0 of 1 strokes" in out
