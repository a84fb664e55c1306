"""The demo's plan, ETA and recipes: the plan's batch counts against the trainer's own batching, its estimates
against the rates it is given, the ETA's refresh, and `bcil demo --recipe/--budget` as a user runs them."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from click.testing import CliRunner

from kinova_bcil.cli.main import cli
from kinova_bcil.learning.dataset import prepare
from kinova_bcil.tasks.demo import DemoConfig
from kinova_bcil.tasks.demo import plan as P
from kinova_bcil.tasks.demo.recipes import ORDER, RECIPES
from kinova_bcil.tasks.spec import load_task

RATES = P.Rates(batch_full=1.0, batch_part=0.5, part_size=40, forward=0.3, record=0.25, replay=0.1,
                policy_step=0.0002, precision="float32", cores=2, seconds=1.0)


@dataclass
class _Arm:
    theta: np.ndarray
    dtheta: np.ndarray
    tau: np.ndarray


@dataclass
class _Ep:
    name: str
    time: np.ndarray
    master: _Arm
    slave: _Arm
    attrs: dict[str, Any] = field(default_factory=dict)


def _episodes(n: int, seconds: float) -> list[_Ep]:
    rng = np.random.default_rng(0)
    k = round(seconds / 0.001)
    arm = lambda: _Arm(*(rng.standard_normal((k, 6)) for _ in range(3)))  # noqa: E731
    return [_Ep(f"ep_{i}", np.arange(k) * 0.001, arm(), arm(), {"control_period": 0.001}) for i in range(n)]


def test_the_plans_batches_are_the_trainers() -> None:
    cfg = DemoConfig.quick().model_copy(update={"n_demos": 7})
    durations = [op.duration for op in cfg.demonstrations()[1]]
    eps = [_episodes(1, d)[0] for d in durations]  # recordings as long as their operators' scripts
    data = prepare(eps, cfg.data)
    order = np.random.default_rng(0).permutation(data.train.n_series)
    batches = sum(length // cfg.data.window for _, length in data.train.series_batches(order, 100))
    _, planned = P._training(cfg, RATES, durations, 1)
    assert planned == batches


def test_a_training_estimate_is_its_batches_at_the_measured_rates() -> None:
    cfg = RECIPES["standard"].apply(DemoConfig())
    durations = [56.0] * 15
    seconds, per_epoch = P._training(cfg, RATES, durations, 12)
    windows = (56000 // 20 - 1) // 200  # the shortest of the 20 phase series, in 4 s windows
    # 12 training episodes x 20 phase series = batches of 100, 100 and 40 series; 3 validation episodes = 60 series
    assert per_epoch == 3 * windows
    assert seconds == pytest.approx(12 * windows * ((1.0 + 1.0 + 0.5) + 0.3 * 60 / 100))


def test_the_plan_names_the_stages_the_pipeline_times() -> None:
    for name in ORDER:
        cfg = RECIPES[name].apply(DemoConfig())
        stages = P.plan(cfg, load_task(), RATES)
        rounds = [f"DAgger {r}: {what}" for r in range(1, cfg.dagger_rounds + 1) for what in ("record", "train")]
        assert [s.name for s in stages] == ["identify", "record", "train", "train conventional IL", *rounds,
                                           "select", "play", "report"]
        assert all(s.estimate > 0 for s in stages)
    assert [RECIPES[n].apply(DemoConfig()).dagger_rounds for n in ORDER] == [1, 2, 1]
    eta = {n: P.total(P.plan(RECIPES[n].apply(DemoConfig()), load_task(), RATES)) for n in ORDER}
    assert eta["lean"] < eta["standard"] < eta["paper"]


def test_the_paper_recipe_is_the_demo_as_configured() -> None:
    paper, plain = RECIPES["paper"].apply(DemoConfig()), DemoConfig()
    assert paper.train == plain.train and paper.select_epochs == plain.select_epochs
    assert paper.dagger_epochs() == paper.il_max_epochs() == plain.train.max_epochs == 24
    assert paper.dagger_warm_epochs is None and paper.dagger_candidates() == plain.select_epochs
    std = RECIPES["standard"].apply(DemoConfig())
    assert (std.train.max_epochs, std.dagger_epochs(), std.il_max_epochs()) == (12, 4, 12)
    assert std.dagger_candidates() == [3, 4] and std.model == plain.model and std.data == plain.data


def test_the_eta_scales_what_is_left_by_how_the_finished_stages_ran() -> None:
    stages = [P.Stage("a", "train", "", 100.0), P.Stage("b", "sim", "", 10.0), P.Stage("c", "train", "", 50.0),
              P.Stage("d", "sim", "", 20.0)]
    prog = P.Progress(stages)
    assert prog.remaining() == pytest.approx(180.0)
    prog.done("a", 150.0)  # training ran 1.5x its estimate
    prog.done("b", 5.0)  # the simulator 0.5x
    assert prog.remaining() == pytest.approx(1.5 * 50 + 0.5 * 20)
    assert prog.table()[0] == ("a", 100.0, 150.0) and prog.table()[3] == ("d", 20.0, None)


def test_measure_times_the_machine_at_the_quick_shapes() -> None:
    r = P.measure(DemoConfig.quick())
    assert r.batch_full > 0 and r.batch_part > 0 and r.forward > 0
    assert r.record > 0 and r.replay > 0 and r.policy_step > 0
    assert r.precision in ("float32", "bf16")


class _Stop(Exception):
    pass


@pytest.fixture
def fake_demo(monkeypatch: pytest.MonkeyPatch) -> list[DemoConfig]:
    """`bcil demo` up to the run: measure gives RATES, run_demo records the config it was given and stops."""
    import kinova_bcil.tasks.demo as demo_pkg

    seen: list[DemoConfig] = []
    monkeypatch.setattr(P, "measure", lambda cfg, emit=None: RATES)

    def run(out: Path, cfg: DemoConfig, **_kw: Any) -> Any:
        seen.append(cfg)
        raise _Stop

    monkeypatch.setattr(demo_pkg, "run_demo", run)
    return seen


def _eta_min(name: str) -> float:
    return P.total(P.plan(RECIPES[name].apply(DemoConfig()), load_task(), RATES)) / 60


def test_budget_takes_the_largest_recipe_that_fits(fake_demo: list[DemoConfig], tmp_path: Path) -> None:
    budget = (_eta_min("standard") + _eta_min("paper")) / 2
    res = CliRunner().invoke(cli, ["demo", "--out", str(tmp_path / "r"), "--budget", f"{budget:.1f}"])
    assert fake_demo, res.output
    assert fake_demo[-1].recipe == "standard" and fake_demo[-1].train.max_epochs == 12
    assert f"recipe standard (ETA {_eta_min('standard'):.0f} min" in res.output


def test_a_budget_nothing_fits_is_one_line(fake_demo: list[DemoConfig], tmp_path: Path) -> None:
    res = CliRunner().invoke(cli, ["demo", "--out", str(tmp_path / "r"), "--budget", "1"])
    assert res.exit_code != 0 and not fake_demo
    err = [ln for ln in res.output.splitlines() if ln.startswith("Error:")]
    assert len(err) == 1 and "no recipe fits 1 min" in err[0] and "the smallest (lean)" in err[0]
    assert not (tmp_path / "r").exists()


@pytest.mark.parametrize("args, says", [
    (["--quick", "--recipe", "paper"], "--quick is its own small size"),
    (["--recipe", "paper", "--budget", "60"], "give --recipe or --budget, not both"),
    (["--budget", "60", "--epochs", "3"], "--budget chooses the epochs"),
])
def test_recipe_options_that_conflict_are_one_line(fake_demo: list[DemoConfig], tmp_path: Path, args: list[str],
                                                   says: str) -> None:
    res = CliRunner().invoke(cli, ["demo", "--out", str(tmp_path / "r"), *args])
    assert res.exit_code != 0 and not fake_demo and says in res.output
    assert "Traceback" not in res.output


def test_the_recipe_option_picks_the_recipe(fake_demo: list[DemoConfig], tmp_path: Path) -> None:
    res = CliRunner().invoke(cli, ["demo", "--out", str(tmp_path / "r"), "--recipe", "paper"])
    assert fake_demo, res.output
    assert fake_demo[-1].recipe == "paper" and fake_demo[-1].dagger_warm_epochs is None
    res = CliRunner().invoke(cli, ["demo", "--out", str(tmp_path / "s")])
    assert fake_demo[-1].recipe == "standard" and fake_demo[-1].dagger_warm_epochs == 4


@pytest.fixture
def fake_evaluate(monkeypatch: pytest.MonkeyPatch) -> list[Any]:
    """`bcil evaluate` up to the run: run_evaluate records the config it was given and stops."""
    import kinova_bcil.tasks.evaluate as ev

    seen: list[Any] = []

    def run(out: Path, cfg: Any, *_a: Any, **_kw: Any) -> Any:
        seen.append(cfg)
        raise _Stop

    monkeypatch.setattr(ev, "run_evaluate", run)
    return seen


@pytest.mark.parametrize("recipe", [None, *ORDER])
def test_evaluate_runs_the_demos_sizes(fake_demo: list[DemoConfig], fake_evaluate: list[Any], tmp_path: Path,
                                       recipe: str | None) -> None:
    """Without options and with each --recipe, one evaluation seed is set up as `bcil demo` is: the same chain."""
    extra = [] if recipe is None else ["--recipe", recipe]
    CliRunner().invoke(cli, ["demo", "--out", str(tmp_path / "d"), *extra])
    CliRunner().invoke(cli, ["evaluate", "--out", str(tmp_path / "e"), *extra])
    assert fake_demo and fake_evaluate
    assert fake_evaluate[-1].demo == fake_demo[-1]
    assert fake_demo[-1].recipe == (recipe or "standard")
    CliRunner().invoke(cli, ["demo", "--quick", "--out", str(tmp_path / "dq")])
    CliRunner().invoke(cli, ["evaluate", "--quick", "--out", str(tmp_path / "eq")])
    assert fake_evaluate[-1].demo == fake_demo[-1] == DemoConfig.quick()


def test_evaluate_refuses_quick_with_a_recipe_in_one_line(fake_evaluate: list[Any], tmp_path: Path) -> None:
    res = CliRunner().invoke(cli, ["evaluate", "--quick", "--recipe", "lean", "--out", str(tmp_path / "e")])
    assert res.exit_code != 0 and not fake_evaluate and "--quick is its own small size" in res.output
    assert "Traceback" not in res.output


@pytest.mark.parametrize("name", ORDER)
def test_the_chains_trainings_are_the_recipes(name: str) -> None:
    """Each training of the chain (the first, DAgger's, conventional IL's) runs the epochs the recipe names, with its
    snapshots where selection chooses, and a warm-started DAgger round at its share of the learning rate."""
    from kinova_bcil.tasks.demo.chain import IL, POLICY, train_settings

    r, cfg = RECIPES[name], RECIPES[name].apply(DemoConfig())
    first, dagger, il = (train_settings(cfg, POLICY, 7, 0), train_settings(cfg, POLICY, 7, 1),
                         train_settings(cfg, IL, 7))
    assert (first.max_epochs, first.snapshot_epochs, first.seed) == (r.epochs, list(r.select_epochs), 7)
    assert (il.max_epochs, il.snapshot_epochs, il.seed) == (r.il_epochs, [], 7)
    assert dagger.max_epochs == (r.dagger_warm_epochs or r.epochs)
    assert dagger.snapshot_epochs == list(r.dagger_select_epochs or r.select_epochs)
    assert dagger.lr == pytest.approx(cfg.train.lr * (cfg.dagger_warm_lr if r.dagger_warm_epochs else 1.0))


def test_run_here_takes_a_step_of_each_chain_in_turn() -> None:
    """The demo's order: the policy's training, conventional IL's, then the policy's selection and the rest; each
    chain resumed with its own step's results."""
    from kinova_bcil.tasks.demo.chain import run_here
    from kinova_bcil.tasks.schedule import Chain, Step

    ran: list[str] = []

    def chain(name: str, n: int) -> Chain:
        total = 0
        for k in range(n):
            (got,) = yield Step(len, [(f"{name}{k}",)], f"{name} {k}", name)
            total += got
        return name, total

    def execute(step: Step) -> list[Any]:
        ran.append(step.what)
        return [step.fn(*job) for job in step.jobs]

    done = run_here({"policy": chain("policy", 3), "il": chain("il", 1)}, execute)
    assert ran == ["policy 0", "il 0", "policy 1", "policy 2"]
    assert done == {"policy": ("policy", 21), "il": ("il", 3)}
