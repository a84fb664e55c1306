from __future__ import annotations

import contextlib
import fcntl
import os
import shutil
import tempfile
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

# Under pytest-xdist every worker is one process per core: torch's own intra-op threads (one per core by default)
# would oversubscribe the cores, and its spinning threads then slow training tests down 30-fold on a loaded
# machine (seen: a 18 s fixture took 544 s). One thread a worker; set before any test module imports torch.
if os.environ.get("PYTEST_XDIST_WORKER"):
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    os.environ.setdefault("MKL_NUM_THREADS", "1")

import pytest

from kinova_bcil.drivers.sim import registry


@pytest.fixture(autouse=True)
def _fresh_sim_worlds() -> Iterator[None]:
    """Every test starts and ends with no simulated arm left in the process-wide registry."""
    registry.clear()
    yield
    registry.clear()


# ---- the fake Kinova SDK (built from its C source, cheaply): one build for each module that uses it --------------
@pytest.fixture(scope="module")
def fake_dir(tmp_path_factory: pytest.TempPathFactory) -> str:
    from kinova_bcil.drivers.kinova_sdk.fake import build

    return str(build(tmp_path_factory.mktemp("fake-kinova")))


@pytest.fixture
def fk(fake_dir: str) -> Iterator[Any]:
    """The fake SDK, reset after each test; a test fails if its backend raised into C."""
    from kinova_bcil.drivers.kinova_sdk.fake import fake_sdk

    f = fake_sdk(fake_dir)
    yield f
    assert not f.errors, f.errors  # the backend never raised into C
    f.reset()


# ---- the cores: a run whose loop timing a test bounds has the machine to itself ----------------------------------
class Machine:
    """Every test holds a shared lock on the machine from its setup to its teardown (`pytest_runtest_protocol`
    below); `with cores(): ...` trades it for the exclusive one, so a timed run starts only once the other workers'
    tests have ended, and no test starts until it is done. A real-time loop stops on a cycle four periods late, and
    beside a demo, a training or a second simulator (two or more busy threads on two cores) 16 ms stalls happened.

    A gate file gives the waiting timed run precedence: a test takes the gate's shared lock only while it takes its
    own, so once a timed run holds the gate no new test starts. One pair of files for all xdist workers."""

    def __init__(self, folder: str) -> None:
        self.gate, self.lock = Path(folder) / "gate", Path(folder) / "lock"
        self._held: Any = None

    def share(self) -> None:
        with open(self.gate, "a") as g:
            fcntl.flock(g, fcntl.LOCK_SH)  # waits while a timed run holds or waits for the machine
            f = open(self.lock, "a")  # noqa: SIM115 - held across the test, released in unshare
            fcntl.flock(f, fcntl.LOCK_SH)
        self._held = f

    def unshare(self) -> None:
        if self._held is not None:
            fcntl.flock(self._held, fcntl.LOCK_UN)  # explicit: a child process that inherited it holds it no longer
            self._held.close()
            self._held = None

    @contextlib.contextmanager
    def alone(self) -> Iterator[None]:
        was_shared = self._held is not None
        self.unshare()  # this process's own shared lock would block its exclusive one
        with open(self.gate, "a") as g, open(self.lock, "a") as f:
            fcntl.flock(g, fcntl.LOCK_EX)
            fcntl.flock(f, fcntl.LOCK_EX)
            try:
                yield
            finally:
                fcntl.flock(f, fcntl.LOCK_UN)
                fcntl.flock(g, fcntl.LOCK_UN)
        if was_shared:
            self.share()


class _LockFolder:
    """xdist: the controller makes the lock folder and hands it to each worker."""

    @staticmethod
    def pytest_configure_node(node: Any) -> None:
        node.workerinput["bcil_cores_dir"] = node.config.bcil_cores_dir


def pytest_configure(config: pytest.Config) -> None:
    worker = getattr(config, "workerinput", None)
    if worker is None:  # the controller, or a run without xdist
        config.bcil_cores_dir = tempfile.mkdtemp(prefix="bcil-cores-")  # type: ignore[attr-defined]
        if config.pluginmanager.hasplugin("xdist"):
            config.pluginmanager.register(_LockFolder())
        folder = config.bcil_cores_dir  # type: ignore[attr-defined]
    else:
        folder = worker["bcil_cores_dir"]
    config.bcil_machine = Machine(folder)  # type: ignore[attr-defined]


def pytest_unconfigure(config: pytest.Config) -> None:
    if getattr(config, "workerinput", None) is None and hasattr(config, "bcil_cores_dir"):
        shutil.rmtree(config.bcil_cores_dir, ignore_errors=True)


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_protocol(item: pytest.Item, nextitem: pytest.Item | None) -> Iterator[None]:
    machine: Machine = item.config.bcil_machine  # type: ignore[attr-defined]
    machine.share()  # over setup too: a shared fixture's demo or evaluation is built inside it
    try:
        yield
    finally:
        machine.unshare()


@pytest.fixture(scope="session")
def cores(pytestconfig: pytest.Config) -> Callable[[], contextlib.AbstractContextManager[None]]:
    """`with cores(): ...` runs a loop whose timing a test bounds with no other test running (`Machine`)."""
    return pytestconfig.bcil_machine.alone  # type: ignore[attr-defined, no-any-return]


# ---- the quick demo and the quick evaluation, each run once for every test that reads them ----------------------
@dataclass(frozen=True)
class QuickRun:
    """A command's output folder and what it printed. Tests read it and never write into it: one that needs to
    change it works on a copy."""

    out: Path
    output: str


def _quick(tmp_path_factory: pytest.TempPathFactory, name: str, args: list[str]) -> QuickRun:
    from click.testing import CliRunner

    from kinova_bcil.cli.main import cli

    out = tmp_path_factory.mktemp(name) / name
    r = CliRunner().invoke(cli, [*args, "--out", str(out)])
    assert r.exit_code == 0, r.output
    return QuickRun(out, r.output)


@pytest.fixture(scope="session")
def quick_demo(tmp_path_factory: pytest.TempPathFactory) -> QuickRun:
    """`bcil demo --quick`, as a user runs it."""
    return _quick(tmp_path_factory, "demo", ["demo", "--quick"])


@pytest.fixture(scope="session")
def quick_evaluate(tmp_path_factory: pytest.TempPathFactory) -> QuickRun:
    """`bcil evaluate --quick --ablate force`: two seeds, every method and condition, each network again with its
    torque inputs held."""
    return _quick(tmp_path_factory, "ev", ["evaluate", "--quick", "--ablate", "force"])


SHARED = {"quick_demo", "quick_evaluate"}  # session fixtures: their tests go to one worker, which builds them once


# ---- scheduling on the cores: long poles first, a module's expensive fixture built once --------------------------
# Rough seconds each on an idle 2-core AVX2 machine (from `pytest -n 2 --durations` on 2026-12-22, scaled to idle);
# only their order matters: under `-n 2` the longest work starts first, so that no pole starts last and runs alone.
# A nodeid prefix (a parametrized test's every case) -> seconds. Tests not named here count as 1 s.
POLES = {
    "test_pipeline.py::test_demo_quick_writes_a_complete_report": 60,  # beside the quick runs (FIXTURES)
    "test_evaluate.py::test_evaluate_quick_trains_seeds_plays_every_method_and_summarises": 20,
    "test_faults.py::test_one_percent_drops_on_both_arms_for_60_s": 40,
    "test_teleop.py::test_stroke_position_error_follows_the_linear_model_and_force_is_felt": 30,
    "test_teleop.py::test_every_mop_length_is_stable_and_mops": 25,
    "test_teleop.py::test_steady_pressing_balances_forces_and_positions": 25,
    "test_reliability.py::test_excess_force_is_warned_counted_and_recorded": 20,
    "test_train_safety.py::test_the_demo_names_its_stage_in_an_unexpected_error": 20,
    "test_train_safety.py::test_without_bf16_auto_falls_back_and_explicit_bf16_is_refused": 18,
    "test_train_safety.py::test_torchrun_two_processes_train_as_one": 15,
    "test_teleop.py::test_free_motion_position_error_settles": 12,
    "test_reliability.py::test_force_above_the_stop_force_stops_the_run": 12,
    "test_reliability.py::test_disk_full": 12,
    "test_outputs.py::test_a_file_size_limit_is_one_line_for_every_writer": 13,
    "test_outputs.py::test_a_full_disk_is_one_line_for_every_writer": 13,
    "test_gravity.py::test_bcil_identify_fits_the_gravity_of_a_heavier_arm": 13,
    "test_periods.py::test_a_mopping_run_is_stable_and_mops": 10,
    "test_periods.py::test_steady_pressing_balances_forces": 9,
    "test_signals.py::test_demo_stops_its_recording_workers_at_once": 9,
    "test_signals.py::test_a_hangup_stops_the_demo_and_its_starting_workers": 8,
    "test_signals.py::test_ctrl_c_at_a_terminal_stops_the_demo_and_its_workers": 8,
    "test_fuzz.py::test_validate_raises_only_config_error": 8,
    "test_train_safety.py::test_train_on_a_read_only_or_full_disk_is_one_line": 7,
    "test_train_safety.py::test_ctrl_c_in_train_does_not_speak_of_arms": 7,
    "test_learning.py::test_stateful_training_runs_whole_series_from_t0": 7,
    "test_signals.py::test_train_stops_between_batches_and_keeps_its_checkpoint": 6,
    "test_signals.py::test_a_pool_left_on_an_error_ends_its_busy_worker_at_once": 6,
    "test_signals.py::test_workers_end_when_their_parent_is_killed": 6,
    "test_signals.py::test_evaluate_ends_its_recording_worker": 5,
    "test_shipped.py::test_the_shipped_demo_policy_plays_as_its_report_says": 20,
    "test_bad_inputs.py::test_a_bad_input": 0.2,  # 309 cases in process, most refused at once
}
# a module fixture's own build, counted once for its group
FIXTURES = {"test_identify.py": 45, "test_bad_inputs.py": 10, "quick": 150}


def _estimate(item: pytest.Item) -> float:
    rel = item.nodeid.split("tests/", 1)[-1]
    return max((s for p, s in POLES.items() if rel.startswith(p)), default=1.0)


def _module_fixture(item: pytest.Item) -> bool:
    """Whether the test uses a module- (or wider-) scoped fixture of its own module: a worker that runs any of the
    module's such tests builds that fixture, so they all belong on one worker."""
    module = item.nodeid.split("::", 1)[0]
    info = getattr(item, "_fixtureinfo", None)
    if info is None:
        return False
    return any(fd.scope in ("module", "package", "session") and fd.baseid == module
               for defs in info.name2fixturedefs.values() for fd in defs)


def pytest_collection_modifyitems(session: pytest.Session, config: pytest.Config, items: list[pytest.Item]) -> None:
    """Group the tests of a module fixture (run with `--dist loadgroup`: pyproject's addopts), then order the work
    longest first. A group's tests stay together and in their order, so a module fixture is set up once per worker
    (pytest tears a module fixture down when the next test is in another module) and the order within a file holds.
    The order is the same on every worker (xdist requires it): it depends on the nodeids alone."""
    units: dict[str, list[pytest.Item]] = {}
    for item in items:
        key = item.nodeid
        if SHARED & set(getattr(item, "fixturenames", ())):
            key = "fixture:quick"
            item.add_marker(pytest.mark.xdist_group(key))
        elif _module_fixture(item):
            key = "fixture:" + item.nodeid.split("::", 1)[0]
            item.add_marker(pytest.mark.xdist_group(key))
        units.setdefault(key, []).append(item)

    def cost(key: str) -> float:
        own = FIXTURES.get(key.removeprefix("fixture:").removeprefix("tests/"), 0.0) if key.startswith("fixture:") \
            else 0.0
        return own + sum(_estimate(i) for i in units[key])

    order = sorted(units, key=lambda k: -cost(k))  # stable: equal costs keep the collection's order
    items[:] = [i for k in order for i in units[k]]
