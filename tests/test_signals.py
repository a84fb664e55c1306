"""SIGTERM, SIGHUP and Ctrl-C sent to a running command, as a service manager, a closed terminal or a user sends
them: the command stops as for Ctrl-C, says so in one line, exits with 128 + the signal's number, and leaves no
process it started behind (its workers, their recorders, multiprocessing's resource tracker); and its workers end
when it is killed outright. Each command runs in a subprocess as a user runs it, in a session of its own."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import h5py
import pytest
from test_learning import synthetic_episodes, write_h5

ROOT = Path(__file__).resolve().parent.parent
BCIL = [sys.executable, "-m", "kinova_bcil.cli.main"]
STOP_BOUND = 5.0  # s from the signal to the command's exit: its workers are ended, not waited for (measured 0.5-1.1 s)


def _env(inject: bool = False, extra: dict[str, str] | None = None) -> dict[str, str]:
    e = dict(os.environ)
    path = [str(ROOT / "tests" / "faultinject")] if inject else []
    e["PYTHONPATH"] = os.pathsep.join([*path, str(ROOT), str(ROOT / "tests"), e.get("PYTHONPATH", "")])
    e.update(extra or {})
    return e


# ---- processes, through psutil when installed, else /proc --------------------------------------------------------

def _children(pid: int) -> list[int]:
    try:
        import psutil
    except ImportError:
        pass
    else:
        try:
            return [c.pid for c in psutil.Process(pid).children()]
        except psutil.NoSuchProcess:
            return []
    kids: list[int] = []
    tasks = Path(f"/proc/{pid}/task")
    listed = list(tasks.glob("*/children")) if tasks.is_dir() else []
    if listed:
        for f in listed:
            try:
                kids += [int(x) for x in f.read_text().split()]
            except OSError:
                pass
        return kids
    for stat in Path("/proc").glob("[0-9]*/stat"):  # kernels without the children file: every process's ppid
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except (OSError, IndexError):
            continue
        if int(fields[1]) == pid:
            kids.append(int(stat.parent.name))
    return kids


def descendants(pid: int) -> set[int]:
    out: set[int] = set()
    todo = [pid]
    while todo:
        for c in _children(todo.pop()):
            if c not in out:
                out.add(c)
                todo.append(c)
    return out


def cmdline(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
    except OSError:
        return ""


def alive(pid: int) -> bool:
    """Running, a zombie not counted (one whose parent is gone may wait for a reaper that never comes)."""
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] not in ("Z", "X")
    except (OSError, IndexError):
        return False


def in_session(sid: int) -> set[int]:
    """Every live process of session `sid`: whatever a command started, wherever it was reparented to."""
    out = set()
    for d in Path("/proc").glob("[0-9]*"):
        try:
            if os.getsid(int(d.name)) == sid and alive(int(d.name)):
                out.add(int(d.name))
        except OSError:
            pass
    return out


def wait_until(what: str, cond: Callable[[], bool], timeout: float = 60.0) -> None:
    deadline = time.monotonic() + timeout
    while not cond():
        assert time.monotonic() < deadline, f"never saw {what}"
        time.sleep(0.05)


class Command:
    """A bcil command in its own session (its own process group, as a terminal's job), stderr read as it comes.

    Started with SIGINT at its default: a shell without job control starts background jobs with SIGINT ignored,
    and Python then never raises KeyboardInterrupt.
    """

    def __init__(self, args: list[str], cwd: Path, env: dict[str, str] | None = None,
                 preexec: Callable[[], None] | None = None) -> None:
        def setup() -> None:
            signal.signal(signal.SIGINT, signal.SIG_DFL)
            if preexec is not None:
                preexec()

        self.p = subprocess.Popen([*BCIL, *args], cwd=cwd, env=env or _env(), stdout=subprocess.DEVNULL,
                                  stderr=subprocess.PIPE, text=True, start_new_session=True, preexec_fn=setup)
        self.lines: list[str] = []
        self.seen: set[int] = set()  # every process below it, ever seen
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        assert self.p.stderr is not None
        for line in self.p.stderr:
            self.lines.append(line.rstrip("\n"))

    def tree(self) -> set[int]:
        now = descendants(self.p.pid)
        self.seen |= now
        return now

    def workers(self) -> list[int]:
        """Its spawned worker processes (multiprocessing's spawn_main), children first."""
        return [c for c in _children(self.p.pid) if "spawn_main" in cmdline(c)]

    def signal(self, sig: int, group: bool = False) -> float:
        """Send sig to the command (group: to its whole process group, as a terminal does); the time sent."""
        self.tree()
        if group:
            os.killpg(self.p.pid, sig)
        else:
            self.p.send_signal(sig)
        return time.monotonic()

    def wait(self, timeout: float = 60.0) -> int:
        try:
            return self.p.wait(timeout)
        except subprocess.TimeoutExpired:
            pytest.fail(f"still running {timeout:.0f} s after the signal; stderr: {self.lines}")

    def survivors(self, within: float = 3.0) -> list[str]:
        """The processes it started still alive `within` s after it ended (the resource tracker may take a
        moment to read its EOF): those seen below it, and any left in its session."""
        deadline = time.monotonic() + within
        while (left := self.left()) and time.monotonic() < deadline:
            time.sleep(0.05)
        return [f"{p}: {cmdline(p)[:120]}" for p in left]

    def left(self) -> set[int]:
        return {p for p in self.seen if alive(p)} | in_session(self.p.pid)

    def close(self) -> None:
        """Whatever a failed check left running is killed: the test never leaves a 600 s run behind."""
        for pid in [self.p.pid, *self.left()]:
            if alive(pid):
                try:
                    os.kill(pid, signal.SIGKILL)
                except ProcessLookupError:
                    pass
        self.p.wait(10)
        self._reader.join(10)


@pytest.fixture
def command() -> Iterator[Callable[..., Command]]:
    started: list[Command] = []

    def start(*a: object, **k: object) -> Command:
        c = Command(*a, **k)  # type: ignore[arg-type]
        started.append(c)
        return c

    yield start
    for c in started:
        c.close()


def assert_stopped(c: Command, rc: int, line: str, sent: float) -> None:
    """Exit code rc within STOP_BOUND, `line` the one line after the run's own output, no process left."""
    code = c.wait()
    took = time.monotonic() - sent
    c._reader.join(10)
    text = "\n".join(c.lines)
    assert code == rc, text
    assert c.lines and c.lines[-1] == line, text
    assert sum(ln == line for ln in c.lines) == 1, text
    assert not [w for w in ("Traceback", "Error", "resource_tracker", "Process ") if w in text], text
    assert took < STOP_BOUND, f"{took:.1f} s to stop"
    assert not c.survivors(), c.survivors()


def samples(path: Path) -> list[int]:
    """The samples each episode of a file being written holds so far ([] while the file is being created, or when
    the read meets a write half done: h5py then raises RuntimeError, "addr overflow")."""
    try:
        with h5py.File(path, "r", locking=False) as f:
            return [int(g.attrs["n_samples"]) for g in f["episodes"].values()]
    except (OSError, KeyError, RuntimeError):
        return []


def recording(*paths: Path) -> Callable[[], bool]:
    return lambda: all(any(samples(p)) for p in paths)


def ended_by(path: Path) -> list[str]:
    with h5py.File(path, "r") as f:
        return [f"{bool(g.attrs['completed'])} {g.attrs['end_reason']}" for g in f["episodes"].values()]


# ---- the commands -------------------------------------------------------------------------------------------------

@pytest.mark.slow
def test_demo_stops_its_recording_workers_at_once(tmp_path: Path, command: Callable[..., Command]) -> None:
    """SIGTERM in the record stage, both workers recording: their jobs unwind (episodes ended, files closed)."""
    c = command(["demo", "--quick", "--out", "rep"], tmp_path)
    files = [tmp_path / "rep" / f"demos_{w}.h5" for w in range(2)]
    wait_until("both workers recording", recording(*files))
    assert len(c.workers()) == 2 and all(descendants(w) for w in c.workers())  # each with its recorder
    assert_stopped(c, 143, "SIGTERM: arms stopped, files closed", c.signal(signal.SIGTERM))
    for f in files:  # ended by the worker, not cut off by its death
        assert [e.split(":")[0] for e in ended_by(f)] == ["False Terminated"], ended_by(f)


def starting(c: Command, n: int) -> Callable[[], bool]:
    """n workers started, each already running a process of its own (glfw's probe at `import mujoco`, or its
    recorder): the moment where a signal that killed them would leave that process to print a traceback."""
    return lambda: len(w := c.workers()) == n and all(descendants(x) for x in w)


@pytest.mark.slow
def test_a_hangup_stops_the_demo_and_its_starting_workers(tmp_path: Path, command: Callable[..., Command]) -> None:
    """The terminal closes: SIGHUP to the whole group, workers included, while they start up."""
    c = command(["demo", "--quick", "--out", "rep"], tmp_path)
    wait_until("two workers starting", starting(c, 2))
    assert_stopped(c, 129, "SIGHUP: arms stopped, files closed", c.signal(signal.SIGHUP, group=True))


@pytest.mark.slow
def test_ctrl_c_at_a_terminal_stops_the_demo_and_its_workers(tmp_path: Path,
                                                               command: Callable[..., Command]) -> None:
    c = command(["demo", "--quick", "--out", "rep"], tmp_path)
    wait_until("two workers starting", starting(c, 2))
    assert_stopped(c, 130, "interrupted: arms stopped", c.signal(signal.SIGINT, group=True))


@pytest.mark.slow
def test_evaluate_ends_its_recording_worker(tmp_path: Path, command: Callable[..., Command]) -> None:
    """The tester's case: `bcil evaluate --quick --out ev --workers 1`, then SIGTERM while the worker records."""
    c = command(["evaluate", "--quick", "--out", "ev", "--workers", "1"], tmp_path)
    wait_until("the worker recording", recording(tmp_path / "ev" / "demos_0.h5"))
    assert len(c.workers()) == 1
    assert_stopped(c, 143, "SIGTERM: stopped, files closed", c.signal(signal.SIGTERM))
    assert [e.split(":")[0] for e in ended_by(tmp_path / "ev" / "demos_0.h5")] == ["False Terminated"]


@pytest.mark.slow
def test_evaluate_ends_its_starting_worker_on_sighup(tmp_path: Path, command: Callable[..., Command]) -> None:
    c = command(["evaluate", "--quick", "--out", "ev", "--workers", "1"], tmp_path)
    wait_until("the worker starting", starting(c, 1))
    assert_stopped(c, 129, "SIGHUP: stopped, files closed", c.signal(signal.SIGHUP))


@pytest.mark.slow
def test_workers_end_when_their_parent_is_killed(tmp_path: Path, command: Callable[..., Command]) -> None:
    """SIGKILL leaves the parent no say: the workers see it gone (PR_SET_PDEATHSIG, or their watch) and end."""
    c = command(["evaluate", "--quick", "--out", "ev", "--workers", "1"], tmp_path)
    wait_until("the worker recording", recording(tmp_path / "ev" / "demos_0.h5"))
    c.signal(signal.SIGKILL)
    assert c.wait() == -signal.SIGKILL
    assert c.seen and not c.survivors(within=5.0), c.survivors()
    # the worker's job unwound on its parent's death: the recording was ended by the worker, not cut off
    assert [e.split(":")[0] for e in ended_by(tmp_path / "ev" / "demos_0.h5")] == ["False Terminated"]


@pytest.fixture(scope="module")
def data(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_h5(tmp_path_factory.mktemp("data") / "d.h5", synthetic_episodes(3, 2.0))


@pytest.mark.slow
@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGHUP])
def test_train_stops_between_batches_and_keeps_its_checkpoint(tmp_path: Path, data: Path,
                                                               command: Callable[..., Command],
                                                               sig: signal.Signals) -> None:
    from kinova_bcil.learning.trainer import load_checkpoint

    c = command(["train", str(data), "--out", "m", "--window", "20", "--hidden", "8", "--layers", "1",
                 "--val-episodes", "1", "--epochs", "100000", "--patience", "100000"], tmp_path)
    wait_until("epoch 1", lambda: any(ln.startswith("epoch 1/") for ln in c.lines))
    assert_stopped(c, 128 + sig, f"{sig.name}: stopped, files closed", c.signal(sig))
    assert load_checkpoint(tmp_path / "m" / "last.pt").epoch >= 1  # whole: written aside, then renamed
    assert not [p.name for p in (tmp_path / "m").iterdir() if p.name.endswith(".tmp")]


@pytest.mark.slow
@pytest.mark.parametrize(("sig", "group"), [(signal.SIGTERM, False), (signal.SIGTERM, True),
                                            (signal.SIGHUP, False), (signal.SIGHUP, True)])
def test_record_closes_its_file_and_ends_its_writer(tmp_path: Path, command: Callable[..., Command],
                                                     sig: signal.Signals, group: bool) -> None:
    """Also to the whole group: the recorder's writer process gets the signal too, and must leave the closing of
    the file to the recording process instead of dying under it."""
    c = command(["record", "--out", "r.h5", "--duration", "600", "--quiet"], tmp_path)
    wait_until("samples on disk", recording(tmp_path / "r.h5"))
    assert c.tree()  # the writer process
    assert_stopped(c, 128 + sig, f"{sig.name}: arms stopped, files closed", c.signal(sig, group))
    assert ended_by(tmp_path / "r.h5") == [f"False Terminated: {int(sig)}"]


@pytest.mark.slow
def test_a_sighup_ignored_by_nohup_stays_ignored(tmp_path: Path, command: Callable[..., Command]) -> None:
    """`nohup bcil record ...` is meant to outlive its terminal: its SIGHUP is ignored, SIGTERM still stops it."""
    c = command(["record", "--out", "r.h5", "--duration", "600", "--quiet"], tmp_path,
                preexec=lambda: signal.signal(signal.SIGHUP, signal.SIG_IGN))
    wait_until("samples on disk", recording(tmp_path / "r.h5"))
    c.signal(signal.SIGHUP, group=True)
    n = samples(tmp_path / "r.h5")[0]
    wait_until("more samples after the hangup", lambda: samples(tmp_path / "r.h5")[0] > n + 1000, timeout=20)
    assert c.p.poll() is None, c.lines
    assert_stopped(c, 143, "SIGTERM: arms stopped, files closed", c.signal(signal.SIGTERM))


@pytest.mark.slow
@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGHUP])
def test_export_dataset_leaves_no_partial_dataset(tmp_path: Path, data: Path, command: Callable[..., Command],
                                                  sig: signal.Signals) -> None:
    """Stopped mid-export (tests/faultinject holds it at its first episode, as a long dataset would)."""
    pytest.importorskip("pyarrow")
    marker = tmp_path / "stalled"
    stall = {"BCIL_FAULT_STALL": f"kinova_bcil.export.lerobot:episode_frames:{marker}"}
    c = command(["export-dataset", str(data), "--out", "ds"], tmp_path, env=_env(inject=True, extra=stall))
    wait_until("the export under way", marker.exists)
    assert [p.name for p in tmp_path.glob(".ds.*.tmp")]  # its staging folder
    assert_stopped(c, 128 + sig, f"{sig.name}: stopped, files closed", c.signal(sig))
    assert sorted(p.name for p in tmp_path.iterdir()) == ["stalled"]  # no dataset, whole or half


# ---- the pool itself ----------------------------------------------------------------------------------------------

def _sleep_then_mark(started: str, marker: str) -> None:
    Path(started).touch()
    try:
        time.sleep(60)
    finally:
        Path(marker).write_text("unwound")


def test_a_pool_left_on_an_error_ends_its_busy_worker_at_once(tmp_path: Path) -> None:
    """The job is not waited for (60 s): SIGTERM unwinds it (its `finally` runs) and the worker is gone."""
    from kinova_bcil.interrupt import STOP_GRACE, WorkerPool

    started, marker = tmp_path / "started", tmp_path / "unwound"
    with pytest.raises(RuntimeError, match="a job failed elsewhere"), WorkerPool(1) as pool:
        pool.submit(_sleep_then_mark, str(started), str(marker))
        wait_until("the job running", started.exists)
        procs = list(pool._processes.values())
        t0 = time.monotonic()
        raise RuntimeError("a job failed elsewhere")
    assert time.monotonic() - t0 < STOP_GRACE
    assert marker.read_text() == "unwound"
    assert procs and not any(p.is_alive() for p in procs)


def test_a_model_swap_holds_sigterm_back_until_it_is_whole() -> None:
    """`train --force` swaps the new model in by renames; a SIGTERM between two would leave half of each model."""
    from kinova_bcil.interrupt import Terminated, signals_as_interrupts
    from kinova_bcil.learning.folder import _interrupts_deferred

    done: list[str] = []
    with pytest.raises(Terminated), signals_as_interrupts():
        with _interrupts_deferred():
            os.kill(os.getpid(), signal.SIGTERM)
            time.sleep(0.05)  # the signal has arrived by now: held back, the block goes on
            done.append("swapped")
        done.append("after")  # never reached: the held-back signal acts as soon as the block ends
    assert done == ["swapped"]
