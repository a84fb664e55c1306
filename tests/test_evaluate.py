"""`bcil evaluate` as a user runs it: the quick sweep end to end, and bad input as one line."""

from __future__ import annotations

import importlib.util
import json
import shutil
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
import pytest
from click.testing import CliRunner

from kinova_bcil.cli.main import cli

if TYPE_CHECKING:
    from conftest import QuickRun


@pytest.mark.slow
def test_evaluate_quick_trains_seeds_plays_every_method_and_summarises(quick_evaluate: QuickRun,
                                                                       tmp_path: Path) -> None:
    out, output = quick_evaluate.out, quick_evaluate.output
    doc = json.loads((out / "evaluate.json").read_text(), parse_constant=lambda c: pytest.fail(f"{c} in JSON"))
    assert doc["conditions"] == ["500 mm", "480 -> 530 mm", "530 -> 480 mm"] and doc["seeds"] == 2
    runs = doc["runs"]
    assert len(runs) == 3 * 2 * 3
    for m in ("policy", "motion copying", "conventional IL"):
        for name in doc["conditions"]:
            mine = [x for x in runs if x["method"] == m and x["condition"] == name]
            assert sorted(x["seed"] for x in mine) == [0, 1]
            s = doc["summary"][m][name]
            assert s["met"] == sum(x["meets_condition"] for x in mine) and s["seeds"] == 2
            assert s["met_strict"] == sum(x["strict"]["meets_condition"] for x in mine)
            k = [x["strokes"] for x in mine]  # the summary is the runs' own mean and range
            assert (s["strokes_mean"], s["strokes_min"], s["strokes_max"]) == (np.mean(k), min(k), max(k))
            first = [x["stroke_starts"][0] for x in mine if x["stroke_starts"]]  # null in JSON without a stroke
            assert s["first_stroke_start_mean"] == (float(np.mean(first)) if first else None)
    changes = {tuple(x["change"]) for x in runs if x["change"]}
    assert changes == {(6.0, 0.53, 3.0), (6.0, 0.48, 3.0)}  # extended and shortened mid-run
    # two seeds are two trainings: different weights from the same demonstrations
    assert (out / "model_seed0" / "best.pt").read_bytes() != (out / "model_seed1" / "best.pt").read_bytes()
    assert (out / "model_il_seed1" / "best.pt").is_file()
    # each seed's DAgger round: its own policy led its own recordings, and that round's network is what played
    import h5py

    for seed in (0, 1):
        leader = set()
        for path in sorted(out.glob(f"dagger1_seed{seed}_*.h5")):  # one file per simulator process, as the demo
            with h5py.File(path, "r") as f:
                leader |= {f["episodes"][e].attrs["policy"] for e in f["episodes"]}
        assert leader == {str(out / f"model_seed{seed}" / "selected.pt")}  # chosen by the demo's selection
    assert {x["checkpoint"] for x in runs if x["method"] == "policy"} == {"model_dagger1_seed0/selected.pt",
                                                                          "model_dagger1_seed1/selected.pt"}
    # the selection's candidates, as the demo's: every snapshot of the DAgger round's training
    assert [[c["epoch"] for c in doc["selection"][s]] for s in ("0", "1")] == [[1, 2], [1, 2]]
    assert (out / "evaluate.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    text = (out / "evaluate.md").read_text()
    rows = sum(ln.startswith(("| 500 mm |", "| 480 -> 530 mm |", "| 530 -> 480 mm |")) for ln in text.splitlines())
    assert rows == 3 * 3 + 3  # a row per method and condition, and the force ablation's row per condition
    assert "meets the condition in" in output
    # judged by the quick runs' task spec, which the summary and the report embed with its version
    assert doc["task"]["version"] == "2-quick" and doc["condition"]["strict"]["contact"] == 0.9
    assert f"judged by the task spec mopping version 2-quick ({doc['task']['fingerprint'][:12]}" in text
    assert "## Task spec" in text and doc["task"]["fingerprint"] in text
    again = tmp_path / "again"  # the evaluation is shared: the second one goes into a copy of its folder
    shutil.copytree(out, again)
    _resume_keeps_what_matches(again)


def _resume_keeps_what_matches(out: Path) -> None:
    """A second evaluation into the same folder: refused unasked; --resume keeps the matching trainings."""
    import dataclasses

    from kinova_bcil.learning.dataset import fingerprint
    from kinova_bcil.learning.trainer import load_checkpoint
    from kinova_bcil.tasks.demo.chain import reuse
    from kinova_bcil.tasks.evaluate import EvaluateConfig

    before = {p: p.read_bytes() for p in sorted(out.glob("model_*/*.pt"))}
    report = (out / "evaluate.json").read_bytes()
    r = CliRunner().invoke(cli, ["evaluate", "--quick", "--out", str(out)])
    assert r.exit_code != 0 and "Traceback" not in r.output and "--resume keeps" in r.output, r.output
    assert (out / "evaluate.json").read_bytes() == report  # refused before anything was touched
    r = CliRunner().invoke(cli, ["evaluate", "--quick", "--out", str(out), "--resume", "--force"])
    assert r.exit_code != 0 and "give one" in r.output, r.output

    # the decision itself, against the checkpoint the first run wrote
    d = EvaluateConfig.quick().demo
    ck = load_checkpoint(out / "model_seed0" / "last.pt")
    tcfg = d.train.model_copy(update={"seed": 0, "snapshot_epochs": sorted(set(d.select_epochs))})
    fp = fingerprint(sorted(str(f) for f in out.glob("demos*.h5")))
    assert fp == ck.fingerprint and ck.epoch == tcfg.max_epochs
    assert reuse(ck, fp, d, tcfg) == "keep"
    assert reuse(ck, fp, d, tcfg.model_copy(update={"threads": 3, "device": "cpu"})) == "keep"  # speed, not model
    assert reuse(dataclasses.replace(ck, epoch=ck.epoch - 1), fp, d, tcfg) == "continue"
    assert reuse(ck, "0" * 64, d, tcfg) == "retrain"  # other data
    assert reuse(ck, fp, d, tcfg.model_copy(update={"seed": 1})) == "retrain"
    assert reuse(ck, fp, d, tcfg.model_copy(update={"max_epochs": ck.epoch + 1})) == "retrain"

    # which DAgger recording a resumed round keeps: the one its own leader's bytes made, with its operators and share
    from kinova_bcil.tasks.cycles import ShareSchedule
    from kinova_bcil.tasks.evaluate import led_by

    dl, dops = d.dagger_demonstrations(1)
    dl, dops = dl[:1], dops[:1]  # the first of two processes' files holds the first episode (dealt round-robin)
    rec, leader = out / "dagger1_seed0_0.h5", out / "model_seed0" / "selected.pt"
    assert led_by(rec, leader, dl, dops, d.dagger_schedule())
    assert not led_by(rec, out / "model_seed1" / "selected.pt", dl, dops, d.dagger_schedule())  # other weights
    assert not led_by(rec, leader, dl, dops, ShareSchedule(0.5))  # another share
    assert not led_by(rec, leader, dl[:-1], dops[:-1], d.dagger_schedule())  # not the planned episodes
    assert not led_by(rec, leader, dl, d.dagger_demonstrations(2)[1][:1], d.dagger_schedule())  # other operators
    assert not led_by(out / "dagger9_seed0_0.h5", leader, dl, dops, d.dagger_schedule())

    # one seed again: its trainings, its DAgger recording and so its DAgger training are kept to the byte
    dagger = {p: p.read_bytes() for p in sorted(out.glob("dagger1_seed0_*.h5"))}
    assert len(dagger) == 2
    r = CliRunner().invoke(cli, ["evaluate", "--quick", "--out", str(out), "--resume", "--seeds", "1"])
    assert r.exit_code == 0, r.output
    assert "kept the 2 recorded in" in r.output  # its own demonstrations, so the same data
    for name in ("model_seed0", "model_il_seed0", "model_dagger1_seed0"):
        assert f"seed 0: {name}: kept the finished training" in r.output, r.output
    assert "seed 0: dagger1_seed0_0.h5, dagger1_seed0_1.h5: kept the recording already there" in r.output
    assert all(p.read_bytes() == data for p, data in dagger.items())
    for p, data in before.items():
        assert p.read_bytes() == data, p  # seed 1's models are not touched either
    assert json.loads((out / "evaluate.json").read_text())["seeds"] == 1


def test_evaluate_refuses_bad_input_in_one_line(tmp_path: Path) -> None:
    cases = [(["--lengths", "0.5:0.4:0.01"], "LO <= HI"), (["--lengths", "wide"], "LO:HI:STEP"),
             (["--demos", str(tmp_path)], "not a demo report")]
    if importlib.util.find_spec("ray") is None:  # the optional extra is missing: say how to get it
        cases.append((["--ray", "127.0.0.1:1"], "pip install 'kinova-bcil[ray]'"))
    for args, words in cases:
        r = CliRunner().invoke(cli, ["evaluate", "--quick", "--out", str(tmp_path / "x"), *args])
        assert r.exit_code != 0 and "Traceback" not in r.output and words in r.output, (args, r.output)


@pytest.mark.slow
def test_evaluate_trains_the_demos_model_to_the_bit(quick_demo: QuickRun, quick_evaluate: QuickRun) -> None:
    """`bcil evaluate` runs the demo's chain: its seed 0's selected checkpoints are the demo's, tensor for tensor,
    and so are conventional IL's weights and the recordings they were trained on. Seed 0 is trained as it would
    be with `--seeds 1`: each seed's chain is its own (its seed, its files, the same CPU threads), whatever runs
    beside it."""
    import torch

    from kinova_bcil.learning.dataset import load_episodes
    from kinova_bcil.learning.trainer import load_checkpoint

    demo, ev = quick_demo.out, quick_evaluate.out
    for stem in ("demos", "dagger1"):  # the same episodes in the same files: the demo's deal over two processes
        mine, theirs = sorted(demo.glob(f"{stem}_*.h5")), sorted(ev.glob(f"{stem}*_*.h5" if stem == "demos"
                                                                          else f"{stem}_seed0_*.h5"))
        assert len(mine) == len(theirs) == 2
        for a, b in zip(load_episodes([str(f) for f in mine]), load_episodes([str(f) for f in theirs]), strict=True):
            assert np.array_equal(a.slave.theta, b.slave.theta) and np.array_equal(a.master.tau, b.master.tau)
    doc = json.loads((ev / "evaluate.json").read_text())
    played = json.loads((demo / "metrics.json").read_text())["selected"]
    best = max(doc["selection"]["0"], key=lambda c: c["rank"])
    assert played == f"epoch {best['epoch']}"  # the same choice, by the same runs
    pairs = [("model/selected.pt", "model_seed0/selected.pt"),
             ("model_dagger1/selected.pt", "model_dagger1_seed0/selected.pt"),
             ("model_il/best.pt", "model_il_seed0/best.pt")]
    for a, b in pairs:
        ca, cb = load_checkpoint(demo / a), load_checkpoint(ev / b)
        sa, sb = ca.model.state_dict(), cb.model.state_dict()
        assert sa.keys() == sb.keys() and all(torch.equal(sa[k], sb[k]) for k in sa), (a, b)
        for na, nb in ((ca.x_norm, cb.x_norm), (ca.y_norm, cb.y_norm)):
            assert np.array_equal(na.lo, nb.lo) and np.array_equal(na.hi, nb.hi)
        assert (ca.epoch, ca.best_val) == (cb.epoch, cb.best_val)
    # the played weights are the DAgger round's, not the first training's: the comparison covers the whole chain
    first, last = (load_checkpoint(demo / p).model.state_dict() for p in ("model/selected.pt",
                                                                           "model_dagger1/selected.pt"))
    assert not all(torch.equal(first[k], last[k]) for k in first)
