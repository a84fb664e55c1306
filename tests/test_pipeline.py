"""The user's pipeline through the CLI: record, inspect, train, play, demo; checked with plain h5py."""

from __future__ import annotations

import json
import shutil
from pathlib import Path
from typing import TYPE_CHECKING

import h5py
import numpy as np
import pytest
from click.testing import CliRunner

from kinova_bcil.cli.main import cli
from kinova_bcil.config import (
    CalibrationConfig,
    TransportConfig,
    default_arm,
    default_loop,
    load_yaml,
    paper_calibration,
    paper_gains,
)
from kinova_bcil.tasks.demo import DemoConfig
from kinova_bcil.tasks.operator import OperatorConfig
from kinova_bcil.tasks.record import RecordPlan, record_simulated
from kinova_bcil.tasks.session import ControlSetup
from kinova_bcil.types import CycleSample

if TYPE_CHECKING:
    from conftest import QuickRun


class Copy:
    def __init__(self) -> None:
        self.t: list[float] = []
        self.theta_m: list[np.ndarray] = []
        self.tau_s: list[np.ndarray] = []
        self.cmd_s: list[np.ndarray] = []

    def __call__(self, s: CycleSample) -> None:
        self.t.append(s.t)
        self.theta_m.append(s.master.state.theta.copy())
        self.tau_s.append(s.slave.state.tau.copy())
        self.cmd_s.append(s.slave.cmd.copy())


@pytest.mark.slow
def test_recorded_values_are_exactly_what_the_loop_saw(tmp_path: Path) -> None:
    out = tmp_path / "demo.h5"
    seen = Copy()
    setup = ControlSetup(paper_gains(), paper_calibration(), default_loop(), default_arm())
    op = OperatorConfig(approach_time=2.0, settle_time=0.5, n_strokes=0)
    reports = record_simulated(
        RecordPlan(out, 1, [0.5], 3.0, 0, False, False, op), setup,
        TransportConfig(channel="master"), TransportConfig(channel="slave"), listeners=[seen],
    )
    assert reports[0].completed and reports[0].samples == 3000
    with h5py.File(out, "r") as f:
        ep = f["episodes/ep_0000"]
        t = ep["time"][:]
        assert t.shape == (3000,) and np.all(np.diff(t) > 0)
        np.testing.assert_allclose(np.diff(t), 0.001, rtol=0, atol=1e-12)  # no gap
        np.testing.assert_array_equal(t, np.asarray(seen.t))
        np.testing.assert_array_equal(ep["master/theta"][:], np.asarray(seen.theta_m))
        np.testing.assert_array_equal(ep["slave/tau"][:], np.asarray(seen.tau_s))
        np.testing.assert_array_equal(ep["slave/cmd"][:], np.asarray(seen.cmd_s))
        assert bool(ep.attrs["completed"]) and float(ep.attrs["mop_length"]) == 0.5


@pytest.mark.slow
def test_record_cli_resume_and_refusals(tmp_path: Path) -> None:
    out = tmp_path / "d.h5"
    r = CliRunner().invoke(cli, ["record", "--out", str(out), "--episodes", "2", "--mop-length", "0.46:0.55",
                                 "--duration", "1", "--quiet"])
    assert r.exit_code == 0, r.output
    again = CliRunner().invoke(cli, ["record", "--out", str(out), "--duration", "1", "--quiet"])
    assert again.exit_code != 0 and "--resume" in again.output and "Traceback" not in again.output
    r = CliRunner().invoke(cli, ["record", "--out", str(out), "--resume", "--duration", "1", "--quiet"])
    assert r.exit_code == 0, r.output
    with h5py.File(out, "r") as f:
        assert sorted(f["episodes"]) == ["ep_0000", "ep_0001", "ep_0002"]
        assert [round(float(f[f"episodes/ep_000{i}"].attrs["mop_length"]), 3) for i in range(3)] == [0.46, 0.55, 0.48]
    other = tmp_path / "other.h5"
    with h5py.File(other, "w") as f:
        f.attrs["format"] = "something-else"
    bad = CliRunner().invoke(cli, ["record", "--out", str(other), "--resume", "--duration", "1"])
    assert bad.exit_code != 0 and "Traceback" not in bad.output and len(bad.output.strip().splitlines()) == 1
    nowhere = CliRunner().invoke(cli, ["record", "--out", str(tmp_path / "no" / "dir" / "x.h5"), "--duration", "1"])
    assert nowhere.exit_code != 0 and "does not exist" in nowhere.output
    insp = CliRunner().invoke(cli, ["inspect", str(out)])
    assert insp.exit_code == 0 and "ep_0002" in insp.output


@pytest.mark.slow
def test_train_then_play_policy_and_replay(tmp_path: Path) -> None:
    data = tmp_path / "d.h5"
    r = CliRunner().invoke(cli, ["record", "--out", str(data), "--episodes", "2", "--duration", "3", "--quiet"])
    assert r.exit_code == 0, r.output
    model = tmp_path / "m"
    r = CliRunner().invoke(cli, ["train", str(data), "--out", str(model), "--epochs", "1", "--hidden", "8",
                                 "--layers", "1", "--window", "20", "--stride", "10", "--quiet"])
    assert r.exit_code == 0, r.output
    log = tmp_path / "play.h5"
    r = CliRunner().invoke(cli, ["play", str(model), "--duration", "2", "--change-length", "1:0.53:0.5",
                                 "--record", str(log)])
    assert r.exit_code == 0, r.output
    assert "contact share of stroke time" in r.output
    # the verdict under the default spec, against the demonstrations the model was trained on (3 s, no stroke)
    assert "verdict under the task spec mopping version 2" in r.output
    assert "misses: 0 of 4 strokes; a 2.0 s run, not 74 s" in r.output
    assert f"demonstrations: the 2 demonstrations of the model's training files ({data})" in r.output
    assert "no demonstration stroke to take a percentile of" in r.output
    with h5py.File(log, "r") as f:
        ep = f["episodes/ep_0000"]
        assert ep["time"].shape == (2000,)
        length = ep["extras/mop_length"][:]
        assert length[0] == pytest.approx(0.48) and length[-1] == pytest.approx(0.53)  # the change happened
    r = CliRunner().invoke(cli, ["play", "--replay", str(data), "--episode", "1", "--duration", "2"])
    assert r.exit_code == 0, r.output
    assert f"demonstrations: the 2 demonstrations of {data}" in r.output
    # the training data gone: the verdict says so and takes the spec's fallback figures, labelled
    data.rename(tmp_path / "elsewhere.h5")
    r = CliRunner().invoke(cli, ["play", str(model), "--duration", "0.2"])
    assert r.exit_code == 0, r.output
    assert f"the model's training file {data} is not reachable; the task spec's fallback figures" in r.output
    assert "at least 87.3 (the task spec's fallback for the 10th percentile)" in r.output
    bad = CliRunner().invoke(cli, ["play", str(model), "--change-length", "soon"])
    assert bad.exit_code != 0 and "T:L" in bad.output
    none = CliRunner().invoke(cli, ["play"])
    assert none.exit_code != 0 and "MODEL" in none.output


@pytest.mark.slow
def test_demo_quick_writes_a_complete_report(quick_demo: QuickRun, tmp_path: Path) -> None:
    out, output = quick_demo.out, quick_demo.output
    text = (out / "report.md").read_text()
    for section in ("## Stage wall times", "## Identification", "## Demonstrations", "## Training",
                    "## Autonomous mopping", "## The paper's two observations", "## Loop timing", "## Figures"):
        assert section in text
    assert text.count("| policy ") == 3 and text.count("| baseline ") == 3
    obs = json.loads((out / "observations.json").read_text())["observations"]
    assert obs["demo_lengths"] == [0.46, 0.55] and obs["demo_tau1_amp_480"] > 0 and obs["force_mean_530"] >= 0
    if not obs["torque_holds"]:  # the explanation quotes the run's own numbers
        assert f"{obs['force_mean_480']:.1f} N at 480 mm" in text and f"{obs['demo_tau1_amp_480']:.2f} against" in text
    # one row per demonstration, named by file and episode (each file numbers its own from 0)
    assert "| demos_0/ep_0000 | 0.460 |" in text and "| demos_1/ep_0000 | 0.550 |" in text
    with h5py.File(out / "demos_0.h5", "r") as f:
        assert json.loads(f["episodes/ep_0000"].attrs["slave_push"]) == [12.0, 1.0]  # the demo pushes the slave
    for fig in ("fig_angle_480.png", "fig_torque_530.png"):
        assert (out / fig).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    cal = load_yaml(out / "calibration.yaml", CalibrationConfig)
    assert cal.inertia_stderr is not None
    n_played = 0
    for path in sorted(out.glob("play*.h5")):
        with h5py.File(path, "r") as f:
            n_played += len(f["episodes"])
            # autonomous runs, as bcil play records them: `bcil train` leaves them out unless asked
            assert {f["episodes"][e].attrs["kind"] for e in f["episodes"]} == {"play"}
    assert n_played == 9  # policy, motion copying and conventional IL at three conditions; not the selection runs
    # every run's figures in strict JSON: 2 demonstrations, 2 epochs x 2 selection runs, 3 methods x 3 conditions
    doc = json.loads((out / "metrics.json").read_text(), parse_constant=lambda c: pytest.fail(f"{c} in JSON"))
    runs = doc["runs"]
    # the selection runs of both trainings: the first, and DAgger's round 1 (its recordings led by the policy)
    assert [e["role"] for e in runs] == ["demonstration"] * 2 + ["select"] * 8 + ["play"] * 9
    assert [e["round"] for e in runs if e["role"] == "select"] == [0] * 4 + [1] * 4
    assert doc["model"] == "model_dagger1" and doc["dagger"][0]["episodes"] == 2 and "## DAgger" in text
    d = DemoConfig.quick()
    for path in sorted(out.glob("dagger1*.h5")):
        with h5py.File(path, "r") as f:
            for e in f["episodes"]:
                # the policy's share: none while reaching, ramping to the round's share after it
                assert f["episodes"][e].attrs["policy_share"] == d.dagger_share == 0.3
                assert json.loads(f["episodes"][e].attrs["policy_share_reach"]) == [0.0, d.operator.approach_time,
                                                                                   2.0]
                assert f["episodes"][e].attrs["policy"] == str(out / "model" / "selected.pt")
    plays = [e for e in runs if e["role"] == "play"]
    assert sorted({e["method"] for e in plays}) == ["conventional IL", "motion copying", "policy"]
    assert all(e["seed"] == 0 and e["mop_length"] in (0.48, 0.53) for e in plays)
    assert [e["change"] for e in plays if e["method"] == "policy"] == [None, None, [6.0, 0.53, 3.0]]
    for e in plays:  # the report's verdict and the file's agree, run by run
        assert e["meets_condition"] == (not e["misses"]) and e["strokes"] == len(e["stroke_periods"])
        assert ("| " + e["label"] + " | " + str(e["strokes"]) + " |") in text
    assert doc["condition"]["min_strokes"] == 1 and doc["condition"]["reference_period"] > 0
    # judged by the quick runs' task spec, embedded with its version; every run by its strict profile beside it
    assert doc["task"]["version"] == "2-quick" and doc["task"]["spec"]["play_duration"] == 13.0
    assert f"judged by the task spec mopping version 2-quick ({doc['task']['fingerprint'][:12]}" in text
    assert doc["condition"]["strict"]["contact"] == 0.9 and doc["condition"]["contact_rule"].startswith("10th")
    for e in runs:
        assert e["strict"]["meets_condition"] == (not e["strict"]["misses"]) and "first_stroke_start" in e
    assert all(e["contact_bound"] == doc["condition"]["contact"] for e in plays)
    # the played checkpoint is one of the two snapshots, byte for byte, and the report says which and why
    assert "## Checkpoint selection" in text and "[4/5] play (selected.pt)" in output
    snaps = {e: (out / "model_dagger1" / f"epoch_{e:03d}.pt").read_bytes() for e in (1, 2)}
    chosen = (out / "model_dagger1" / "selected.pt").read_bytes()
    picked = [e for e, b in snaps.items() if b == chosen]
    assert len(picked) == 1 and f"Played: **epoch {picked[0]}**" in text
    section = text.split("## Checkpoint selection", 1)[1].split("\n## ", 1)[0]
    rows = [ln for ln in section.splitlines() if ln.startswith("| ") and ln[2].isdigit()]
    assert [int(ln.split("|")[1]) for ln in rows] == [1, 2]  # one row per candidate epoch
    assert "| select |" in text and "select epoch" not in text  # a stage time; the runs are not in the play table
    assert "clipped: 480 mm " in text  # the per-run count of clipped network inputs
    # the validation error per channel in SI units: theta, dtheta and tau rows of six joints
    assert all(any(ln.startswith(f"| {n} ") and ln.count("|") == 8 for ln in text.splitlines())
               for n in ("theta (mrad)", "dtheta (mrad/s)", "tau (Nm)"))
    # theta_m - theta_s of the demonstrations and of each policy run, six joints each
    err = text.split("theta_m - theta_s, RMS over the stroke phase (mrad):", 1)[1].split("\n\n", 2)[1]
    rows = [ln for ln in err.splitlines() if ln.startswith(("| demonstrations", "| play "))]
    assert len(rows) == 4 and all(len(ln.strip("|").split("|")) == 7 for ln in rows)
    # a second demo into the same folder (a copy of it: the first is shared) replaces its own files, the
    # baseline's model too, and makes the same report
    again = tmp_path / "again"
    shutil.copytree(out, again)
    il_before = (again / "model_il" / "best.pt").stat().st_mtime_ns
    r = CliRunner().invoke(cli, ["demo", "--quick", "--out", str(again)])
    assert r.exit_code == 0, r.output
    assert (again / "model_il" / "best.pt").stat().st_mtime_ns != il_before and (again / "report.md").is_file()
    first, second = (json.loads((d / "metrics.json").read_text())["runs"] for d in (out, again))
    assert [e["strokes"] for e in first] == [e["strokes"] for e in second]


def test_demo_operators_spread_the_reach_gap_and_keep_the_other_draws() -> None:
    from kinova_bcil.tasks.mopping import demo_operators

    plain = demo_operators(6, seed=3)
    gapped = demo_operators(6, seed=3, clearance=(0.005, 0.04))
    gaps = [o.posture_clearance for o in gapped]
    assert all(g is not None and 0.005 <= g <= 0.04 for g in gaps) and len(set(gaps)) == 6
    for a, b in zip(plain, gapped, strict=True):
        assert a.model_dump(exclude={"posture_clearance"}) == b.model_dump(exclude={"posture_clearance"})
    assert gapped == demo_operators(6, seed=3, clearance=(0.005, 0.04))


@pytest.mark.slow
def test_an_operator_stopping_40_mm_short_finds_the_desk_before_the_strokes() -> None:
    """The widest reach gap of the demo, with the shortest mop: the operator presses down until the pad touches,
    before the strokes begin (the simulator's pad force is the truth; with a 5 mm gap it touches at 12.8 s, with
    40 mm at 15.0 s, and the strokes start at 16 s)."""
    from kinova_bcil.tasks.mopping import build_world
    from kinova_bcil.tasks.session import run_teleop

    op = OperatorConfig(posture_clearance=0.04)
    world = build_world(0.46, op)
    forces: list[tuple[float, float]] = []
    setup = ControlSetup(paper_gains(), paper_calibration(), default_loop(), default_arm())
    try:
        r = run_teleop(TransportConfig(channel="master"), TransportConfig(channel="slave"), setup,
                       op.strokes_start, extras=world.extras,
                       listeners=[lambda s: forces.append((s.t, s.extras.get("pad_force", 0.0)))])
    finally:
        world.release()
    assert r.completed, r.reason
    t, f = np.asarray(forces).T
    assert not np.any(f[t < op.approach_time - 2.0] > 0.5), "the pad touched during the reach, 40 mm short"
    touched = t[f > 0.5]
    assert touched.size and touched[0] < op.strokes_start, "the desk was not found before the strokes"
    assert f.max() < 60.0


@pytest.mark.slow
def test_record_cli_reach_gap_reaches_the_operators_and_refuses_nonsense(tmp_path: Path) -> None:
    out = tmp_path / "gap.h5"
    r = CliRunner().invoke(cli, ["record", "--out", str(out), "--episodes", "2", "--duration", "1",
                                 "--reach-gap", "0.01:0.03", "--quiet"])
    assert r.exit_code == 0, r.output
    with h5py.File(out, "r") as f:
        gaps = [json.loads(f["episodes"][k].attrs["operator"])["posture_clearance"] for k in sorted(f["episodes"])]
    assert len(gaps) == 2 and all(0.01 <= g <= 0.03 for g in gaps) and gaps[0] != gaps[1]
    for bad in ("0.5", "0.03:0.01", "wide"):
        r = CliRunner().invoke(cli, ["record", "--out", str(tmp_path / "no.h5"), "--reach-gap", bad])
        assert r.exit_code != 0 and "--reach-gap" in r.output and "Traceback" not in r.output
        assert not (tmp_path / "no.h5").exists()


def test_push_slave_is_a_random_force_of_the_asked_size_and_memory() -> None:
    """The push on the slave (noise injected into the demonstrations) against the analytic Ornstein-Uhlenbeck
    process: per-axis standard deviation std, autocorrelation exp(-lag / time constant). The truth is the force
    the simulator applies at the grasp point, read back from the arm after each update."""
    from kinova_bcil.tasks.mopping import build_world

    world = build_world(0.50, with_master=False, slave_channel="push-slave")
    try:
        arm = world.slave
        world.push_slave(6.0, 1.0, seed=3)
        hook = arm._hooks[-1]
        every = 5
        forces = []
        for k in range(300_000):  # 300 s of pushing, 300 correlation times, without stepping the physics
            hook(arm)
            if k % every == 0:
                forces.append(arm.external_force)
        f = np.array(forces)[200:]  # past the start from zero
    finally:
        world.release()
    assert abs(f.std(axis=0).mean() / 6.0 - 1.0) < 0.1
    lag = round(1.0 / (every * 1e-3))  # one correlation time, in updates
    acf = np.mean([np.corrcoef(f[:-lag, i], f[lag:, i])[0, 1] for i in range(3)])
    acf5 = np.mean([np.corrcoef(f[:-5 * lag, i], f[5 * lag:, i])[0, 1] for i in range(3)])
    assert abs(acf - np.exp(-1.0)) < 0.1 and abs(acf5) < 0.1
    with pytest.raises(ValueError):
        world.push_slave(-1.0, 1.0, seed=0)


@pytest.mark.slow
def test_record_cli_slave_push_reaches_the_episode_and_moves_the_slave(tmp_path: Path) -> None:
    """Recorded with and without the push, from the same operator: the slave's path differs (the push acts), the
    coupling still holds master and slave together, and each episode says how it was pushed (h5py reads it)."""
    runs = {}
    for push in ("12:0.5", "0"):
        out = tmp_path / f"push_{push.replace(':', '_')}.h5"
        r = CliRunner().invoke(cli, ["record", "--out", str(out), "--episodes", "1", "--duration", "3",
                                     "--slave-push", push, "--quiet"])
        assert r.exit_code == 0, r.output
        with h5py.File(out, "r") as f:
            ep = f["episodes"][sorted(f["episodes"])[0]]
            runs[push] = (ep.attrs.get("slave_push"), ep["slave"]["theta"][()], ep["master"]["theta"][()])
    (attr, th_s, th_m), (attr0, th_s0, _) = runs["12:0.5"], runs["0"]
    assert json.loads(attr) == [12.0, 0.5] and attr0 is None
    assert np.abs(th_s - th_s0).max() > 1e-3
    assert np.abs(th_m - th_s).max() < 0.02
    for bad in ("-1:1", "5", "5:0", "hard"):
        r = CliRunner().invoke(cli, ["record", "--out", str(tmp_path / "no.h5"), "--slave-push", bad])
        assert r.exit_code != 0 and "--slave-push" in r.output and "Traceback" not in r.output
        assert not (tmp_path / "no.h5").exists()
