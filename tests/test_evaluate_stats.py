"""`bcil evaluate`'s statistics and force ablation: the Wilson interval against published figures, the held torque
inputs against the training data, the interleaved job order, and `--ablate force` as a user runs it."""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
import pytest
import torch
from click.testing import CliRunner

from kinova_bcil.cli.main import cli
from kinova_bcil.config import ModelConfig
from kinova_bcil.learning.checkpoint import Checkpoint, load_checkpoint, save_checkpoint
from kinova_bcil.learning.model import BcilLSTM
from kinova_bcil.learning.normalize import MinMaxNormalizer
from kinova_bcil.learning.policy import Policy, held_torque
from kinova_bcil.tasks.schedule import Chain, Pool, Step
from kinova_bcil.tasks.stats import Z95, drop, rate, wilson_interval

if TYPE_CHECKING:
    from conftest import QuickRun

# ---- the Wilson score interval ----------------------------------------------------------------------------------

# Newcombe (1998), "Two-sided confidence intervals for the single proportion", Stat. Med. 17:857, Table I, method 3
# (the score interval without continuity correction), to the four places printed there
NEWCOMBE = [((81, 263), (0.2553, 0.3662)), ((15, 148), (0.0624, 0.1605)), ((0, 20), (0.0, 0.1611)),
            ((1, 29), (0.0061, 0.1718))]


@pytest.mark.parametrize(("kn", "want"), NEWCOMBE)
def test_wilson_interval_matches_newcombes_table(kn: tuple[int, int], want: tuple[float, float]) -> None:
    lo, hi = wilson_interval(*kn)
    assert (round(lo, 4), round(hi, 4)) == want


def test_wilson_interval_by_hand_and_its_edges() -> None:
    # 5 of 10 at z = 1.96, by hand: centre (0.5 + 1.96^2 / 20) / (1 + 1.96^2 / 10) = 0.5; half-width
    # 1.96 sqrt(0.025 + 1.96^2 / 400) / 1.38416 = 0.26341
    lo, hi = wilson_interval(5, 10, z=1.96)
    assert lo == pytest.approx(0.23659, abs=1e-5) and hi == pytest.approx(0.76341, abs=1e-5)
    assert abs(Z95 - 1.959964) < 1e-6
    # 3 of 3 (every seed meets): not the point [1, 1] the normal approximation gives, and exactly 1 at the top
    lo, hi = wilson_interval(3, 3)
    assert hi == 1.0 and lo == pytest.approx(3 / (3 + Z95**2), rel=1e-12)  # k = n: n / (n + z^2)
    assert wilson_interval(0, 3) == (0.0, pytest.approx(1 - 3 / (3 + Z95**2), rel=1e-12))
    for n in (1, 2, 3, 7, 51):  # symmetric in successes and failures, and holding the rate itself
        for k in range(n + 1):
            lo, hi = wilson_interval(k, n)
            lo2, hi2 = wilson_interval(n - k, n)
            assert lo == pytest.approx(1 - hi2, abs=1e-12) and hi == pytest.approx(1 - lo2, abs=1e-12)
            assert 0.0 <= lo <= k / n <= hi <= 1.0
    assert wilson_interval(0, 0) == (0.0, 1.0)  # no runs: nothing known
    for bad in ((4, 3), (-1, 3)):
        with pytest.raises(ValueError, match="0 <= k <= n"):
            wilson_interval(*bad)
    r = rate(2, 3)
    assert r["met_rate"] == 2 / 3 and (r["met_rate_lo"], r["met_rate_hi"]) == wilson_interval(2, 3)
    full = {"met_rate": 1.0, "strokes_mean": 4.0, "stroke_length_mean_mean": 0.2, "stroke_contact_share_mean": 0.98}
    held = {"met_rate": 1 / 3, "strokes_mean": 2.5, "stroke_length_mean_mean": 0.15, "stroke_contact_share_mean": 0.9}
    assert drop(full, held) == pytest.approx({"met_rate": 2 / 3, "strokes_mean": 1.5, "stroke_length_mean_mean": 0.05,
                                              "stroke_contact_share_mean": 0.08})


def test_summaries_give_the_rate_with_its_interval() -> None:
    from kinova_bcil.tasks.evaluate import _summaries

    rows = [{"meets_condition": m, "strokes": k, "strict": {"meets_condition": False}, "stroke_starts": [17.0]}
            for m, k in ((True, 4), (False, 3), (True, 4))]
    s = _summaries(rows)
    assert (s["met"], s["seeds"], s["met_rate"]) == (2, 3, 2 / 3)
    assert (s["met_rate_lo"], s["met_rate_hi"]) == wilson_interval(2, 3)
    assert (s["strokes_mean"], s["strokes_min"], s["strokes_max"]) == (11 / 3, 3, 4)


def test_the_figure_draws_each_rate_with_its_wilson_interval(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    import matplotlib.pyplot as plt
    from matplotlib.container import ErrorbarContainer

    from kinova_bcil.tasks.evaluate import EvaluateConfig, _figure

    kept: list[Any] = []
    monkeypatch.setattr(plt, "close", kept.append)  # keep the figure _figure draws, to read its error bars
    cfg = EvaluateConfig(seeds=3, lengths=[0.48, 0.5], methods=["policy", "motion copying"])
    met = {("policy", 0.48): [True, True, True], ("policy", 0.5): [True, False, False],
           ("motion copying", 0.48): [False] * 3, ("motion copying", 0.5): [True, False, True]}
    runs = [{"method": m, "change": None, "mop_length": L, "meets_condition": ok, "strokes": 4 if ok else 2}
            for (m, L), oks in met.items() for ok in oks]
    _figure(tmp_path / "evaluate.png", cfg, runs, 4)
    assert (tmp_path / "evaluate.png").read_bytes()[:4] == b"\x89PNG"
    (fig,) = kept
    bars = [c for c in fig.axes[0].containers if isinstance(c, ErrorbarContainer)]
    assert len(bars) == 2  # one set of error bars a method
    for m, c in zip(cfg.methods, bars, strict=True):
        (segments,) = c.lines[2]  # the vertical bar of each length, from the interval's bottom to its top
        for L, seg in zip(cfg.lengths, segments.get_segments(), strict=True):
            k = sum(met[(m, L)])
            assert (seg[0][1], seg[1][1]) == pytest.approx(wilson_interval(k, 3), abs=1e-12)
    monkeypatch.undo()
    plt.close(fig)


# ---- the force ablation's held inputs ----------------------------------------------------------------------------

def _checkpoint(seed: int = 0) -> tuple[Checkpoint, np.ndarray]:
    """A small random network and a normaliser fitted on samples whose torque channels' mean is known by
    construction: every sample's tau is the mean plus a deviation whose opposite is also a sample."""
    rng = np.random.default_rng(seed)
    lo = np.r_[np.full(6, -1.5), np.full(6, -2.0), np.full(6, -8.0)]
    hi = -lo
    half = rng.uniform(0.2, 1.0, (100, 18)) * hi * rng.choice([-1, 1], (100, 18))
    tau_mean = np.array([0.5, -2.0, 1.25, 0.0, -0.75, 3.0])
    x = np.concatenate([half, -half])
    x[:, 12:18] += tau_mean  # the deviations cancel in pairs: the tau mean is tau_mean (up to rounding)
    x = np.concatenate([x, lo[None], hi[None] + np.r_[np.zeros(12), tau_mean][None]])
    torch.manual_seed(seed)
    model = BcilLSTM(ModelConfig(hidden_size=8, num_layers=1))
    norm = MinMaxNormalizer.fit(x)
    assert norm.mean is not None
    # the mean the fit kept is the data's own (here by a sum of its own, not the normaliser's code)
    assert np.allclose(norm.mean, x.sum(axis=0) / len(x), rtol=0, atol=1e-12)
    return Checkpoint.untrained(model, norm), x


def _play(p: Policy, theta: np.ndarray, dtheta: np.ndarray, tau: np.ndarray) -> np.ndarray:
    p.reset()
    return np.array([np.concatenate(p.step(a, b, c)) for a, b, c in zip(theta, dtheta, tau, strict=True)])


@pytest.mark.parametrize("backend", ["fast", "torch"])
def test_held_torque_inputs_are_the_training_mean_and_only_the_rest_moves_the_output(backend: str) -> None:
    ck, x = _checkpoint()
    assert ck.x_norm.mean is not None
    held = Policy(ck, backend, hold_torque=True)  # type: ignore[arg-type]
    free = Policy(ck, backend)  # type: ignore[arg-type]
    assert held.held is not None and held.held_from == "training mean" and free.held is None
    assert np.array_equal(held.held, ck.x_norm.mean[12:18])  # exactly the normaliser's training mean
    assert np.allclose(held.held, x[:, 12:18].mean(axis=0), rtol=0, atol=1e-12)

    rng = np.random.default_rng(1)
    n = 40  # inputs inside the training range, so no clipping can make two inputs alike
    theta, dtheta = rng.uniform(-1.4, 1.4, (n, 6)), rng.uniform(-1.9, 1.9, (n, 6))
    tau_a, tau_b = rng.uniform(-7, 7, (n, 6)), rng.uniform(-7, 7, (n, 6))
    y_a = _play(held, theta, dtheta, tau_a)
    assert np.array_equal(y_a, _play(held, theta, dtheta, tau_b))  # the torques it is given change nothing
    # ... because the network sees the mean instead: the same outputs as the free policy given the mean
    assert np.array_equal(y_a, _play(free, theta, dtheta, np.tile(held.held, (n, 1))))
    # while the other inputs still move it, and without the hold the torques do too (the test can tell)
    assert not np.allclose(y_a, _play(held, theta + 0.1, dtheta, tau_a), atol=1e-6)
    assert not np.allclose(y_a, _play(held, theta, dtheta - 0.1, tau_a), atol=1e-6)
    assert not np.allclose(_play(free, theta, dtheta, tau_a), _play(free, theta, dtheta, tau_b), atol=1e-6)
    assert held.out_of_range_count == 0 == free.out_of_range_count


def test_the_training_mean_survives_the_checkpoint_and_an_older_one_holds_the_midpoint(tmp_path: Path) -> None:
    ck, _ = _checkpoint(2)
    save_checkpoint(tmp_path / "best.pt", ck)
    back = load_checkpoint(tmp_path / "best.pt")
    assert back.x_norm.mean is not None and ck.x_norm.mean is not None
    assert np.array_equal(back.x_norm.mean, ck.x_norm.mean)
    values, what = held_torque(back.x_norm)
    assert what == "training mean" and np.array_equal(values, ck.x_norm.mean[12:18])
    # a checkpoint written before the mean was kept: its normaliser has the range alone
    old = MinMaxNormalizer.from_dict({k: v for k, v in ck.x_norm.to_dict().items() if k != "mean"})
    values, what = held_torque(old)
    assert what == "midpoint of the training range"
    assert np.array_equal(values, 0.5 * (ck.x_norm.lo[12:18] + ck.x_norm.hi[12:18]))
    from kinova_bcil.errors import LearningError

    with pytest.raises(LearningError, match="mean does not fit"):
        MinMaxNormalizer.from_dict({**ck.x_norm.to_dict(), "mean": [0.0] * 5})


# ---- the job order ------------------------------------------------------------------------------------------------

def test_the_job_order_alternates_methods_and_seeds() -> None:
    from kinova_bcil.tasks.evaluate import METHODS, job_order

    assert job_order(METHODS, 2) == [("policy", 0), ("motion copying", 0), ("conventional IL", 0),
                                     ("policy", 1), ("motion copying", 1), ("conventional IL", 1)]

    def plays(n: int) -> Chain:  # a sweep of n runs of equal cost, as evaluate's play steps are
        return (yield Step(time.monotonic, [()] * n, "play", "play", cost=10.0))

    with Pool(1) as pool:  # one worker: the order the jobs ran is the order they were chosen
        got = pool.run({key: plays(3) for key in job_order(["policy", "motion copying"], 2)}, lambda _s: None)
    order = sorted((t, key, i) for key, ts in got.items() for i, t in enumerate(ts))
    # a run of each method and seed in turn, never one method's or one seed's runs as a block
    assert [(key, i) for _, key, i in order] == [(k, i) for i in range(3) for k in job_order(
        ["policy", "motion copying"], 2)]


# ---- --ablate force as a user runs it ---------------------------------------------------------------------------

@pytest.mark.slow
def test_evaluate_ablate_force_reports_the_drop_beside_every_method(quick_evaluate: QuickRun) -> None:
    from kinova_bcil.learning.dataset import load_episodes, split_episodes
    from kinova_bcil.tasks.evaluate import EvaluateConfig

    out, output = quick_evaluate.out, quick_evaluate.output
    doc = json.loads((out / "evaluate.json").read_text(), parse_constant=lambda c: pytest.fail(f"{c} in JSON"))
    runs, ab = doc["runs"], doc["ablation"]
    assert len(runs) == 3 * 2 * 3 and all("ablation" not in x for x in runs)  # the full runs as without --ablate
    assert ab["inputs"] == "force" and ab["methods"] == ["policy", "conventional IL"]
    assert ab["held_at"] == ["training mean"]
    held = ab["runs"]
    assert sorted((x["method"], x["condition"], x["seed"]) for x in held) == sorted(
        (m, c, seed) for m in ab["methods"] for c in doc["conditions"] for seed in (0, 1))
    for x in held:
        assert x["ablation"] == "force" and "torque held" in x["label"]
        ck = load_checkpoint(out / x["checkpoint"])  # the same network as the full run's, its inputs held
        assert x["checkpoint"] == next(y["checkpoint"] for y in runs if (y["method"], y["seed"]) == (x["method"],
                                                                                                    x["seed"]))
        assert ck.x_norm.mean is not None and x["held_torque"] == ck.x_norm.mean[12:18].tolist()
    # conventional IL's held torques are the mean of the slave's torques over its training episodes, from the data
    d = EvaluateConfig.quick().demo
    eps = load_episodes(sorted(str(f) for f in out.glob("demos*.h5")))
    tr, _ = split_episodes(len(eps), d.data.val_fraction, d.data.val_episodes, d.data.seed)
    tau = np.concatenate([np.asarray(eps[i].slave.tau) for i in tr])
    il = next(x for x in held if x["method"] == "conventional IL")
    assert np.allclose(il["held_torque"], tau.mean(axis=0), rtol=0, atol=1e-9)
    for m in ab["methods"]:
        for name in doc["conditions"]:
            mine = [x for x in held if x["method"] == m and x["condition"] == name]
            s, full = ab["summary"][m][name], doc["summary"][m][name]
            k = sum(x["meets_condition"] for x in mine)
            assert (s["met"], s["seeds"]) == (k, 2) and len(mine) == 2
            assert (s["met_rate_lo"], s["met_rate_hi"]) == pytest.approx(wilson_interval(k, 2))
            assert ab["drop"][m][name]["met_rate"] == pytest.approx(full["met_rate"] - s["met_rate"])
        # holding the torques changed what the network did (the hold reached the play, not only the report)
        pairs = [(x, y) for x in held for y in runs if x["method"] == y["method"] == m
                 and (x["condition"], x["seed"]) == (y["condition"], y["seed"])]
        what = ("stroke_length", "stroke_frequency", "force_mean")  # the pad's motion, defined without a stroke too
        assert any([x[k] for k in what] != [y[k] for k in what] for x, y in pairs)
    for m in doc["methods"]:
        for s in doc["summary"][m].values():
            assert (s["met_rate_lo"], s["met_rate_hi"]) == pytest.approx(wilson_interval(s["met"], s["seeds"]))
    text = (out / "evaluate.md").read_text()
    table = text.split("## Force ablation", 1)[1].split("\n\n", 2)[2].split("\n\n")[0].splitlines()
    assert table[0].startswith("| condition | policy | policy, torque held | drop (points) |")
    assert [ln.split(" | ")[0] for ln in table[2:]] == [f"| {c}" for c in doc["conditions"]]
    assert "training mean" in text and "95% Wilson" in text
    assert "policy, torque held" in output and "meets the condition in" in output


def test_evaluate_refuses_an_unknown_ablation_in_one_line(tmp_path: Path) -> None:
    r = CliRunner().invoke(cli, ["evaluate", "--quick", "--ablate", "theta", "--out", str(tmp_path / "x")])
    assert r.exit_code != 0 and "Traceback" not in r.output and "'force'" in r.output, r.output
    assert not (tmp_path / "x").exists()
