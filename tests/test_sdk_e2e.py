"""Every command a user runs on real arms, end to end through the fake Kinova SDK with the Gen2 timing model on
(fake/timing.py: USB latencies, the base's own 10 ms tick and FIFO, drifting offsets, a noisy velocity reading), on
both SDK paths: the base's velocity API (kinova-api, 10 ms) and RS-485 to the actuators (kinova-usb, 4 ms).

identify -> teleop -> record -> train -> play, each run as a user runs it (CliRunner; a pseudo-terminal for the
question identify asks), each judged against the simulated arms' own truth. The arms are heavier in the upper arm
and forearm than the nominal model, so the identified calibration is what makes teleop, record and play right.
Each command's run reports its loop's overruns; `-s` prints what each path held (docs/hardware.md quotes them)."""

from __future__ import annotations

import os
import pty
import select
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from click.testing import CliRunner, Result

from kinova_bcil.cli.main import cli
from kinova_bcil.config import CalibrationConfig, default_arm, default_path, load_yaml
from kinova_bcil.drivers.gravity import ArmGravity
from kinova_bcil.drivers.kinova_sdk.fake import FakeKinova, TimedBase, find_compiler, sdk_dir_of
from kinova_bcil.drivers.kinova_sdk.fake.timing import gen2
from kinova_bcil.drivers.sim import registry
from kinova_bcil.drivers.sim.arm import SimArm
from kinova_bcil.drivers.sim.config import SimConfig
from kinova_bcil.recording.reader import read_episodes
from kinova_bcil.tasks.hw import RestBounds
from kinova_bcil.tasks.mopping import sim_timing

pytestmark = pytest.mark.skipif(find_compiler() is None, reason="no C compiler (cc, gcc, clang) to build the fake SDK")

PATHS = {"kinova-api": (0.01, "loop_api_10ms.yaml"), "kinova-usb": (0.004, "loop_rs485_4ms.yaml")}
ARM = default_arm()
START = (np.array(ARM.home) + np.array([0.0, -0.2, 0.3, 0.0, 0.0, 0.0])).tolist()  # the mop's pad clear of the desk
LINKS = [1.0, 1.8, 1.8, 1.0, 1.0, 1.0]  # upper arm and forearm 80% heavier than the nominal model (cables, a sleeve)
MOP = 0.50
OFFSET = 0.02  # rad: the master starts this far from the slave on every joint; the coupling pulls it in
# identification kept short: 12 static poses within 0.3 rad, then joint 5 excited for 3 s (about 28 s of motion)
POSES = 12
IDENTIFY = ["--tool", "mop", "--mop-length", f"{MOP}", "--poses", f"{POSES}", "--reach", "0.3", "--joints", "5",
            "--duration", "3", "--quiet"]



@pytest.fixture(scope="module")
def work(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Files one command writes and the next reads (calibration, recordings, model), kept across this module."""
    return tmp_path_factory.mktemp("e2e")



class Peak:
    """The simulated slave's largest speed and excursion from its start on each joint: the truth of how it moved."""

    def __init__(self, arm: SimArm) -> None:
        self.q0 = arm.qpos.copy()
        self.speed = np.zeros(6)
        self.excursion = np.zeros(6)
        step = arm.step

        def watched() -> None:
            step()
            np.maximum(self.speed, np.abs(arm.qvel), out=self.speed)
            np.maximum(self.excursion, np.abs(arm.qpos - self.q0), out=self.excursion)

        arm.step = watched  # type: ignore[method-assign]


def arms(fk: FakeKinova, path: str, master: bool = True) -> tuple[SimArm | None, SimArm]:
    """Fresh simulated arms at the start pose, the slave holding its mop behind the fake SDK's serial FAKE-S with
    the Gen2 timing on; the master (bare, on kinova-sim) OFFSET away. Both have the heavier links."""
    fk.reset()
    registry.clear()
    T = PATHS[path][0]
    s = registry.create("slave", SimConfig(tool="mop", mop_length=MOP, link_mass_scale=LINKS, initial_pose=START,
                                           **sim_timing(T)))
    m = None
    if master:
        m = registry.create("master", SimConfig(tool="none", link_mass_scale=LINKS,
                                                initial_pose=(np.array(START) + OFFSET).tolist(), **sim_timing(T)))
    fk.set_timing(gen2())
    fk.add_device("FAKE-S", "slave")
    return m, s


def sdk(fk: FakeKinova, path: str) -> list[str]:
    return ["--sdk-dir", sdk_dir_of(fk), "--confirm-rs485", "--loop", str(default_path(PATHS[path][1]))]


def slave(fk: FakeKinova, path: str) -> list[str]:
    return ["--slave-interface", path, "--slave-channel", "FAKE-S", *sdk(fk, path), "--mop-length", f"{MOP}"]


def stat(output: str, name: str) -> float:
    """A figure of the cycle-statistics table a run prints."""
    row = next(line for line in output.splitlines() if line.split()[:1] == [name])
    return float(row.split()[1])


def held(label: str, path: str, output: str, cycles: int) -> None:
    """The run's loop timing, printed for the docs; the run held its period: overruns (a cycle starting a whole
    period late) in at most 2% of its cycles, on a loaded machine."""
    ov, p99, work = stat(output, "overruns"), stat(output, "period_error_p99_us"), stat(output, "work_p99_us")
    print(f"\n{label} {path} at {PATHS[path][0] * 1000:g} ms: {cycles} cycles, {ov:g} overruns, work p99 "
          f"{work / 1000:.1f} ms, period error p99 {p99 / 1000:.2f} ms")
    assert ov <= 0.02 * cycles, output


def base_kept_up(fk: FakeKinova, path: str, cycles: int) -> None:
    """kinova-api: the base applied every velocity point the run sent, on its own tick, and none piled up (points
    sent faster than its tick would queue and move the arm on after the host stopped: the kinova-ros README)."""
    if path != "kinova-api":
        return
    base = fk.devices[0].base
    assert isinstance(base, TimedBase)
    assert base.dropped == 0 and len(base.fifo) <= 1, (base.dropped, len(base.fifo))
    assert base.applied >= cycles - 2, (base.applied, cycles)


# ------------------------------------------------------------------------------------------ the chain's runs


class Chain:
    """Each command's run once per path, in the order a user runs them; a test asks for the step it checks and
    the steps before it run first (so `-k` picks any one)."""

    def __init__(self, work: Path, cores: Callable[[], Any]) -> None:
        self.work = work
        self.cores = cores
        self.done: dict[tuple[str, str], Any] = {}

    def identify(self, fk: FakeKinova, path: str) -> tuple[Result, Path, Peak, SimArm]:
        key = ("identify", path)
        if key not in self.done:
            _, s = arms(fk, path, master=False)
            peak = Peak(s)
            out = self.work / f"cal-{path}.yaml"
            with self.cores():  # real time: a cycle over four periods late stops the run
                r = CliRunner().invoke(cli, ["identify", "--interface", path, "--channel", "FAKE-S",
                                             *sdk(fk, path), *IDENTIFY, "--realtime", "--yes", "--out", str(out)])
            self.done[key] = (r, out, peak, s)
        return self.done[key]

    def calibration(self, fk: FakeKinova, path: str) -> Path:
        r, out, _, _ = self.identify(fk, path)
        assert r.exit_code == 0, r.output
        return out

    def record(self, fk: FakeKinova, path: str) -> tuple[Result, Path]:
        key = ("record", path)
        if key not in self.done:
            cal = self.calibration(fk, path)
            arms(fk, path)
            out = self.work / f"rec-{path}.h5"
            with self.cores():  # its loop timing is bounded
                r = CliRunner().invoke(cli, ["record", *slave(fk, path), "--calibration", str(cal), "--out",
                                             str(out), "--episodes", "2", "--duration", "1.5", "--realtime", "--quiet"],
                                       input="tester\n\n\n")  # the demonstrator's name, Enter for each episode
            self.done[key] = (r, out)
        return self.done[key]

    def recording(self, fk: FakeKinova, path: str) -> Path:
        r, out = self.record(fk, path)
        assert r.exit_code == 0, r.output
        return out

    def train(self, fk: FakeKinova, path: str) -> tuple[Result, Path]:
        key = ("train", path)
        if key not in self.done:
            rec = self.recording(fk, path)
            model = self.work / f"model-{path}"
            r = CliRunner().invoke(cli, ["train", str(rec), "--out", str(model), "--epochs", "2", "--hidden", "8",
                                         "--layers", "1", "--window", "10", "--stride", "5", "--quiet"])
            self.done[key] = (r, model)
        return self.done[key]


@pytest.fixture(scope="module")
def chain(work: Path, cores: Callable[[], Any]) -> Chain:
    return Chain(work, cores)


# ------------------------------------------------------------------------------------------ identify


def _bcil_in_a_terminal(fake: str, args: list[str], answer: str) -> tuple[int, str, np.ndarray, np.ndarray]:
    """`bcil identify ARGS` in a subprocess on a pseudo-terminal (a user at a shell), its arm a fake SDK device:
    answers the question with `answer`; returns the exit code, what the terminal showed, the arm's pose before
    and after."""
    code = (
        "import sys, numpy as np\n"
        "from kinova_bcil.drivers.kinova_sdk.fake import fake_sdk\n"
        "from kinova_bcil.drivers.kinova_sdk.fake.timing import gen2\n"
        "from kinova_bcil.drivers.sim import registry\n"
        "from kinova_bcil.drivers.sim.config import SimConfig\n"
        f"arm = registry.create('slave', SimConfig(tool='none', initial_pose={START!r}, control_period=0.01, "
        "substeps=20))\n"
        f"fk = fake_sdk({fake!r}); fk.set_timing(gen2()); fk.add_device('FAKE-S', 'slave')\n"
        "q0 = arm.qpos.copy()\n"
        "from kinova_bcil.cli.main import cli\n"
        "try:\n"
        "    cli(sys.argv[1:])\n"
        "finally:\n"
        "    print('POSE', *q0, '|', *arm.qpos, file=sys.stderr)\n"
    )
    main, child = pty.openpty()
    root = str(Path(__file__).resolve().parents[1])  # this checkout's package, as the tests import it
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([root, os.environ.get("PYTHONPATH", "")])}
    p = subprocess.Popen([sys.executable, "-c", code, *args], stdin=child, stdout=child, stderr=child, env=env,
                         close_fds=True)
    os.close(child)
    shown, answered, deadline = b"", False, time.monotonic() + 120
    while time.monotonic() < deadline:
        ready, _, _ = select.select([main], [], [], 0.2)
        if ready:
            try:
                chunk = os.read(main, 4096)
            except OSError:  # the child closed the terminal
                break
            shown += chunk
            if not answered and b"Move it?" in shown:
                os.write(main, answer.encode() + b"\n")
                answered = True
        elif p.poll() is not None:
            break
    rc = p.wait(timeout=30)
    os.close(main)
    text = shown.decode(errors="replace").replace("\r\n", "\n")
    pose = next(line for line in text.splitlines() if line.startswith("POSE")).split()[1:]
    cut = pose.index("|")
    return rc, text, np.array(pose[:cut], float), np.array(pose[cut + 1:], float)


def test_identify_on_a_real_arm_asks_the_user_first(fake_dir: str, tmp_path: Path) -> None:
    """On a terminal the user is asked, with what will move and within which bounds; no moves nothing, yes goes on
    (here to the plan's check, which refuses a plan beyond the speed limit before the arm moves)."""
    args = ["identify", "--interface", "kinova-api", "--channel", "FAKE-S", "--sdk-dir", fake_dir, "--loop",
            str(default_path("loop_api_10ms.yaml")), "--poses", "6", "--reach", "0.3", "--joints", "5",
            "--realtime", "--quiet", "--out", str(tmp_path / "cal.yaml")]
    rc, shown, q0, q1 = _bcil_in_a_terminal(fake_dir, args, "n")
    assert rc == 1 and "Arm FAKE-S (kinova-api) will move: 6 static poses within 0.3 rad" in shown, shown
    assert "then joint(s) 5 one at a time for 20 s each, at most 80% of each joint's speed limit" in shown
    assert "power switch" in shown and "not confirmed: nothing moved, nothing written" in shown
    np.testing.assert_array_equal(q0, q1)  # the arm never moved
    assert not (tmp_path / "cal.yaml").exists()
    rc, shown, q0, q1 = _bcil_in_a_terminal(fake_dir, [*args, "--speed-fraction", "1.2"], "y")
    assert rc == 1 and "Move it?" in shown and "exceeds the speed limit" in shown, shown  # past the question
    assert "Traceback" not in shown and "(arm stopped, nothing written)" in shown
    np.testing.assert_allclose(q0, q1, atol=1e-3)  # the plan was refused before anything moved
    assert not (tmp_path / "cal.yaml").exists()


@pytest.mark.parametrize("path", list(PATHS))
def test_identify_without_a_terminal_or_yes_is_refused_in_one_line(fk: FakeKinova, path: str,
                                                                   tmp_path: Path) -> None:
    _, s = arms(fk, path, master=False)
    q0 = s.qpos.copy()
    out = tmp_path / "cal.yaml"
    r = CliRunner().invoke(cli, ["identify", "--interface", path, "--channel", "FAKE-S", *sdk(fk, path), *IDENTIFY,
                                 "--realtime", "--out", str(out)])  # CliRunner's stdin is no terminal
    assert r.exit_code == 1 and r.output.strip().splitlines() == [
        "Error: bcil identify moves a real arm and asks first: run it from a terminal, or pass --yes (scripts)"]
    np.testing.assert_array_equal(s.qpos, q0)
    assert not out.exists() and fk.transactions == 0  # the arm was not even opened


@pytest.mark.slow
@pytest.mark.parametrize("path", list(PATHS))
def test_identify_end_to_end_recovers_the_heavier_arm_within_its_bounds(fk: FakeKinova, chain: Chain,
                                                                        path: str) -> None:
    r, out, peak, s = chain.identify(fk, path)
    assert r.exit_code == 0, r.output
    assert f"gravity: 10 base parameters over {POSES} static poses (mop 0.5 m)" in r.output
    cal = load_yaml(out, CalibrationConfig)
    # the gravity model it identified against the simulator's own at the start pose (the arms' pose in every run)
    got = ArmGravity.from_calibration(cal, "mop", MOP)(np.array(START))
    nominal = ArmGravity("mop", MOP)(np.array(START))
    truth = SimArm(SimConfig(tool="mop", mop_length=MOP, link_mass_scale=LINKS, initial_pose=START)).gravity_torque()
    # within what `bcil hw check` accepts before a run (RestBounds), which the nominal model does not meet here
    b = RestBounds()
    print(f"\nidentify {path}: gravity error at the start pose (Nm) {np.round(np.abs(got - truth), 3).tolist()}, "
          f"nominal {np.round(np.abs(nominal - truth), 3).tolist()}")
    assert (np.abs(nominal - truth) > b.gravity_abs + b.gravity_rel * np.abs(nominal)).any()
    assert (np.abs(got - truth) <= b.gravity_abs + b.gravity_rel * np.abs(got)).all(), (got, truth)
    assert np.abs(got - truth).max() <= 0.05 * np.abs(truth).max(), (got, truth)  # within 5% of the gravity torque
    assert cal.inertia[5] == pytest.approx(0.246, rel=0.1)  # joint 5's inertia, the simulator's (Table I)
    # bounded for a real arm: the arm never went faster than its limits, nor further than the reach and the
    # excitation's swing, and came back to where it started
    vlim = np.array(ARM.velocity_limit)
    assert (peak.speed <= vlim).all(), (peak.speed, vlim)
    assert (peak.excursion[:5] <= 0.3 + 0.02).all() and peak.excursion[0] < 0.01, peak.excursion
    np.testing.assert_allclose(s.qpos, START, atol=0.01)


# ------------------------------------------------------------------------------------------ teleop


@pytest.mark.slow
@pytest.mark.parametrize("path", list(PATHS))
def test_teleop_end_to_end_couples_the_arms_and_holds_the_period(fk: FakeKinova, chain: Chain, path: str) -> None:
    cal = chain.calibration(fk, path)
    m, s = arms(fk, path)
    assert m is not None
    duration, T = 3.0, PATHS[path][0]
    with chain.cores():  # its loop timing is bounded
        r = CliRunner().invoke(cli, ["teleop", *slave(fk, path), "--calibration", str(cal), "--duration",
                                     f"{duration}", "--realtime", "--quiet"])
    assert r.exit_code == 0, r.output
    cycles = round(duration / T)
    assert f"run completed: duration reached; {cycles} cycles" in r.output and "faults: none" in r.output
    held("teleop", path, r.output, cycles)
    base_kept_up(fk, path, cycles)
    # the truth of the coupling: the 0.02 rad between the arms pulled in, and both still near the start (the
    # identified gravity holds them: a wrong model would drive them both away)
    err = np.abs(m.qpos - s.qpos).max()
    assert err < 0.6 * OFFSET, err
    assert np.abs(s.qpos - np.array(START)).max() < 2 * OFFSET


# ------------------------------------------------------------------------------------------ record


@pytest.mark.slow
@pytest.mark.parametrize("path", list(PATHS))
def test_record_end_to_end_takes_off_the_tools_identified_gravity(fk: FakeKinova, chain: Chain, path: str) -> None:
    r, out = chain.record(fk, path)
    assert r.exit_code == 0, r.output
    T = PATHS[path][0]
    n = round(1.5 / T)
    lines = [x for x in r.output.splitlines() if x.startswith("ep_")]
    assert len(lines) == 2 and all(f"{n} samples, duration reached; " in x and "faults: none" in x for x in lines)
    for x in lines:
        ov = int(x.split("; ")[1].split()[0])
        print(f"\nrecord {path}: {x}")
        assert ov <= 0.02 * n, x
    cal = load_yaml(chain.calibration(fk, path), CalibrationConfig)
    eps = read_episodes(out)
    assert [e.attrs["operator"] for e in eps] == ["tester"] * 2 and all(len(e.slave.theta) == n for e in eps)
    model = ArmGravity.from_calibration(cal, "mop", MOP)
    nominal = ArmGravity("mop", MOP)
    for e in eps:
        assert e.attrs["mop_length"] == MOP and e.attrs["control_period"] == T
        assert e.attrs["calibration"]["gravity"] == cal.model_dump(mode="json")["gravity"]
        for k in (0, n // 2, n - 1):  # tau_s is the raw torque less the identified model of the arm and its mop
            th = e.slave.theta[k]
            np.testing.assert_allclose(e.slave.tau[k], e.slave.tau_raw[k] - model(th), rtol=0, atol=1e-4)
        # and that model is not the nominal one: what recording with it would have left in tau_s
        assert np.abs(model(e.slave.theta[0]) - nominal(e.slave.theta[0])).max() > 0.5


# ------------------------------------------------------------------------------------------ train, play


@pytest.mark.slow
@pytest.mark.parametrize("path", list(PATHS))
def test_train_end_to_end_on_the_sdk_recordings(fk: FakeKinova, chain: Chain, path: str) -> None:
    r, model = chain.train(fk, path)
    assert r.exit_code == 0, r.output
    assert (model / "best.pt").is_file()
    from kinova_bcil.learning.policy import Policy

    p = Policy.load(model, backend="fast")
    # trained at the episodes' own period: the 20 ms network step is 2 control periods at 10 ms, 5 at 4 ms
    assert p.checkpoint.data_cfg.control_period == PATHS[path][0]


@pytest.mark.slow
@pytest.mark.parametrize("path", list(PATHS))
def test_play_end_to_end_of_the_trained_model(fk: FakeKinova, chain: Chain, path: str) -> None:
    r, model = chain.train(fk, path)
    assert r.exit_code == 0, r.output
    cal = chain.calibration(fk, path)
    _, s = arms(fk, path, master=False)
    played = chain.work / f"play-{path}.h5"
    duration, T = 1.5, PATHS[path][0]
    with chain.cores():  # its loop timing is bounded
        r = CliRunner().invoke(cli, ["play", str(model), *slave(fk, path), "--calibration", str(cal), "--duration",
                                     f"{duration}", "--realtime", "--record", str(played)])
    assert r.exit_code == 0, r.output
    cycles = round(duration / T)
    assert f"run completed: duration reached; {cycles} cycles" in r.output and "faults: none" in r.output
    assert "verdict: none" in r.output  # real arms carry no pad signals to judge by
    held("play", path, r.output, cycles)
    base_kept_up(fk, path, cycles)
    (e,) = read_episodes(played, include_incomplete=True)
    assert e.attrs["kind"] == "play" and len(e.slave.theta) == cycles
    np.testing.assert_allclose(e.slave.theta[-1], s.qpos, atol=2e-3)  # what was recorded is the arm's own motion
    assert np.abs(s.qpos - np.array(START)).max() < 0.2  # a tiny model, but bounded: the arm stayed near the start
