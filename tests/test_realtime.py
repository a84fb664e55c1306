"""The real-time settings (runtime/rt.py): applied to the control thread alone, reported in one line when refused."""

from __future__ import annotations

import gc
import multiprocessing
import os
import shutil
import subprocess
import sys
import threading
import time
import weakref
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from kinova_bcil.cli.main import cli
from kinova_bcil.config import LoopConfig
from kinova_bcil.recording.writer import RecordingFile
from kinova_bcil.runtime import rt
from kinova_bcil.runtime.clock import Tick
from kinova_bcil.runtime.loop import Runner
from kinova_bcil.types import ArmSample, ArmState, CycleSample, Vec6

REPO = Path(__file__).resolve().parent.parent
LINUX = sys.platform.startswith("linux")


def _fifo_permitted() -> bool:
    """Whether this process may give a thread SCHED_FIFO (root, CAP_SYS_NICE or an RLIMIT_RTPRIO)."""
    if not LINUX:
        return False
    out: list[bool] = []

    def probe() -> None:  # in a thread of its own: the policy is the thread's, and it ends with it
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(1))
            out.append(True)
        except OSError:
            out.append(False)

    t = threading.Thread(target=probe)
    t.start()
    t.join()
    return out[0]


class StillArm:
    """An arm at rest that answers at once: the test is of the threads around the loop, not of an arm."""

    name = "still"

    def read(self) -> ArmState:
        return ArmState.zeros()

    def command(self, cmd: Vec6) -> Vec6:
        return cmd

    def stop(self) -> None:
        pass


class Hold:
    def reset(self, states: Sequence[ArmState]) -> None:
        pass

    def compute(self, tick: Tick, states: Sequence[ArmState]) -> list[Vec6]:
        return [np.zeros(6) for _ in states]

    def sample(self, tick: Tick, states: Sequence[ArmState], sent: Sequence[Vec6]) -> CycleSample:
        a = ArmSample(states[0], sent[0], np.zeros(6))
        return CycleSample(tick.k, tick.t, a, a, {})


class Cyclic:
    """Garbage only the cycle collector can free (it refers to itself), watched through a weak reference."""

    def __init__(self) -> None:
        self.me = self


def _policy(tid: int) -> int:
    return os.sched_getscheduler(tid) & ~rt._RESET_ON_FORK


@pytest.mark.skipif(not _fifo_permitted(), reason="SCHED_FIFO is not permitted here (needs CAP_SYS_NICE)")
def test_the_settings_apply_to_the_control_thread_only(tmp_path: Path) -> None:
    cpu = sorted(os.sched_getaffinity(0))[-1]
    all_cores = os.sched_getaffinity(0)
    inherited = threading.Event()
    done = threading.Event()

    def chrt_like() -> None:  # a thread that inherited a real-time policy, as under `chrt -f`
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(10))
        inherited.set()
        done.wait(10)

    other = threading.Thread(target=chrt_like, name="inherited", daemon=True)
    other.start()
    assert inherited.wait(5)
    seen: dict[str, object] = {}
    garbage: list[weakref.ref[Cyclic]] = []

    with RecordingFile(tmp_path / "rt.h5") as rf:  # the writer process and its relay thread start here
        relay = next(t for t in threading.enumerate() if t.name == "bcil-recorder-relay")
        writer_pid = next(p for p in multiprocessing.active_children() if p.name == "bcil-recorder").pid
        assert writer_pid is not None
        rec = rf.begin_episode({"control_period": 0.005})

        def look(s: CycleSample) -> None:  # runs in the control thread, every cycle
            rec(s)
            garbage.extend(weakref.ref(Cyclic()) for _ in range(20))
            if s.k == 199:  # the last cycle: what the in-loop collections freed, before the GC is back on
                seen["freed"] = sum(r() is None for r in garbage)
            if s.k == 20:
                child: list[int] = []
                t = threading.Thread(target=lambda: child.append(_policy(0)))
                t.start()  # started from inside the loop: SCHED_RESET_ON_FORK keeps it at normal priority
                t.join()
                seen.update(loop=_policy(0), prio=os.sched_getparam(0).sched_priority,
                            cores=os.sched_getaffinity(0), gc=gc.isenabled(), child=child[0],
                            relay=_policy(relay.native_id), relay_cores=os.sched_getaffinity(relay.native_id),
                            writer=_policy(writer_pid), main=_policy(main_tid), inherited=_policy(other.native_id))

        main_tid = threading.get_native_id()
        # 5 ms, and 55 ms of lateness before the deadline stop: a shared VM's stall must not end the run
        loop = LoopConfig(control_period=0.005, network_period=0.02, reply_timeout=0.001, max_missed_cycles=10)
        runner = Runner([StillArm()], Hold(), loop, realtime=True, listeners=[look],
                        rt=rt.RtSettings(priority=31, cpu=cpu, lock_memory=False, gc_out_of_loop=True))
        box: list[object] = []

        def control_thread() -> None:
            box.append(runner.run(max_cycles=200))
            box.append((_policy(0), os.sched_getaffinity(0)))  # the same thread, after the run

        control = threading.Thread(target=control_thread, name="control")
        t0 = time.perf_counter()
        control.start()
        control.join(10)
        wall = time.perf_counter() - t0
        rec.end()
    done.set()
    result = box[0]
    assert result.completed, result  # type: ignore[attr-defined]
    assert seen["loop"] == os.SCHED_FIFO and seen["prio"] == 31 and seen["cores"] == {cpu}
    assert seen["gc"] is False
    for name in ("child", "relay", "writer", "main"):
        assert seen[name] == os.SCHED_OTHER, name
    assert seen["relay_cores"] == all_cores  # the pin is the control thread's alone
    assert seen["inherited"] == os.SCHED_OTHER  # an inherited real-time thread was set to normal
    assert "SCHED_FIFO 31, core" in result.realtime  # type: ignore[attr-defined]
    # paced by sleeping to the deadline: 200 periods of 5 ms in about 1 s (not faster, not stalled)
    assert 0.99 < wall < 3.0
    # the young generation was collected inside the loop's slack although the automatic collector was off
    assert result.stats["gc_collections"] >= 1  # type: ignore[attr-defined]
    assert seen["freed"] >= 4000 - gc.get_threshold()[0] - 10  # at most one young generation's worth waiting
    assert gc.isenabled()  # as before the run
    assert box[1] == (os.SCHED_OTHER, all_cores)  # the control thread back to normal, on every core


def _cli(args: list[str], prefix: Sequence[str] = ()) -> subprocess.CompletedProcess[str]:
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    return subprocess.run([*prefix, sys.executable, "-m", "kinova_bcil.cli.main", *args], capture_output=True,
                          text=True, timeout=120, env=env, cwd=REPO)


RUN = ["teleop", "--realtime", "--duration", "0.05", "--quiet", "--loop", str(REPO / "data" / "loop_api_10ms.yaml")]


def _no_rt_prefix() -> list[str] | None:
    """A command prefix under which SCHED_FIFO and memory locking are refused, or None when there is none here."""
    if not LINUX:
        return None
    if os.geteuid() == 0:
        setpriv = shutil.which("setpriv")
        return [setpriv, "--bounding-set=-sys_nice,-ipc_lock"] if setpriv else None
    return [] if not _fifo_permitted() else None


def test_refused_settings_are_one_line_then_a_normal_run_or_with_require_rt_no_run() -> None:
    prefix = _no_rt_prefix()
    if prefix is None:
        pytest.skip("no way here to run without the permission for SCHED_FIFO")
    p = _cli(RUN, prefix)
    lines = [ln for ln in p.stderr.splitlines() if ln.startswith("real-time:")]
    assert p.returncode == 0 and "Traceback" not in p.stderr, p.stderr
    assert len(lines) == 1 and "SCHED_FIFO 50 refused" in lines[0] and "the run goes on without" in lines[0]
    assert "run completed" in p.stdout and "real-time: control thread normal scheduling" in p.stdout
    p = _cli([*RUN, "--require-rt"], prefix)
    assert p.returncode == 1 and "Traceback" not in p.stderr, p.stderr
    err = p.stderr.strip()
    assert err.startswith("Error: real-time:") and "--require-rt: the run does not start" in err and "\n" not in err
    assert "run completed" not in p.stdout


@pytest.mark.slow
@pytest.mark.skipif(not _fifo_permitted(), reason="SCHED_FIFO is not permitted here (needs CAP_SYS_NICE)")
def test_realtime_teleop_reports_its_settings_and_locks_memory() -> None:
    cpu = sorted(os.sched_getaffinity(0))[0]
    code = ("import sys\nfrom kinova_bcil.cli.main import cli\n"
            f"try:\n    cli({[*RUN, '--cpu', str(cpu)]!r}, standalone_mode=False)\n"
            "finally:\n    print(next(l for l in open('/proc/self/status') if l.startswith('VmLck')), "
            "file=sys.stderr)\n")
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, env=env, cwd=REPO)
    assert p.returncode == 0, p.stderr
    assert f"real-time: control thread SCHED_FIFO 50, core {cpu}, memory locked, gc out of the loop" in p.stdout
    locked_kb = int(p.stderr.split("VmLck:")[1].split()[0])
    assert locked_kb > 50_000  # the kernel's count: the interpreter, numpy and MuJoCo are in RAM for good


def test_a_core_the_process_cannot_use_is_refused_in_one_line() -> None:
    bad = max(os.sched_getaffinity(0)) + 1
    r = CliRunner().invoke(cli, ["teleop", "--realtime", "--duration", "0.05", "--cpu", str(bad)])
    assert r.exit_code == 2
    assert "may run on cores" in r.output and "Traceback" not in r.output
    r = CliRunner().invoke(cli, ["teleop", "--realtime", "--duration", "0.05", "--rt-priority", "100"])
    assert r.exit_code == 2 and "--rt-priority" in r.output


def test_a_terminal_that_stops_reading_does_not_hold_up_the_loop() -> None:
    from kinova_bcil.tasks.session import StatusLine

    release = threading.Event()
    printed: list[str] = []

    def emit(text: str) -> None:  # a terminal under Ctrl-S: the write blocks until it reads again
        release.wait(10)
        printed.append(text)

    status = StatusLine(emit, every=0.5, period=0.5)  # a line every cycle
    a = ArmSample(ArmState.zeros(), np.zeros(6), np.zeros(6))
    try:
        t0 = time.perf_counter()
        for k in range(1, 4):
            status(CycleSample(k, k * 0.5, a, a, {"pad_force": 1.0}))
        assert time.perf_counter() - t0 < 0.1  # the loop went on while the terminal was stopped
        assert printed == []
    finally:
        release.set()
    deadline = time.monotonic() + 5
    while len(printed) < 3 and time.monotonic() < deadline:
        time.sleep(0.01)
    assert [line[:11] for line in printed] == ["t=   0.50 s", "t=   1.00 s", "t=   1.50 s"], printed  # all, in order


@pytest.mark.skipif(not _fifo_permitted(), reason="SCHED_FIFO is not permitted here (needs CAP_SYS_NICE)")
def test_a_writer_process_started_under_chrt_runs_at_normal_priority(tmp_path: Path) -> None:
    seen: list[int] = []

    def under_chrt() -> None:  # this thread as `chrt -f 20` leaves a program: children inherit the policy
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(20))
        with RecordingFile(tmp_path / "chrt.h5"):  # returns once the writer process has opened the file
            pid = next(p for p in multiprocessing.active_children() if p.name == "bcil-recorder").pid
            assert pid is not None
            seen.extend([_policy(0), _policy(pid)])

    t = threading.Thread(target=under_chrt)
    t.start()
    t.join(30)
    assert seen == [os.SCHED_FIFO, os.SCHED_OTHER]


@pytest.mark.slow
def test_a_missed_deadline_stops_the_recording_run_saying_why_with_the_file_closed(tmp_path: Path) -> None:
    from kinova_bcil.config import TransportConfig, default_arm, paper_calibration, paper_gains
    from kinova_bcil.errors import SafetyError
    from kinova_bcil.recording.reader import list_episodes
    from kinova_bcil.tasks.record import RecordPlan, record_simulated
    from kinova_bcil.tasks.session import ControlSetup

    def stall(s: CycleSample) -> None:  # one cycle held up 150 ms, past the 11 periods (44 ms) allowed
        if s.k == 10:
            time.sleep(0.15)

    # 44 ms of lateness allowed, so that only the stall, not a loaded machine's own, stops the run
    loop = LoopConfig(control_period=0.004, network_period=0.02, reply_timeout=0.001, max_missed_cycles=10)
    setup = ControlSetup(paper_gains(), paper_calibration(), loop, default_arm())
    out = tmp_path / "stall.h5"
    plan = RecordPlan(out, 1, [0.48], duration=5.0, realtime=True)
    t0 = time.perf_counter()
    with rt.using(rt.RtSettings()), pytest.raises(SafetyError, match="missed the control deadline by") as e:
        record_simulated(plan, setup, TransportConfig(channel="master"), TransportConfig(channel="slave"),
                         listeners=[stall])
    assert 146.0 <= float(str(e.value).split(" by ")[1].split()[0]) < 300.0  # ms: the stall, said in the message
    assert time.perf_counter() - t0 < 4.5  # stopped there, not at the end of the 5 s run
    (ep,) = list_episodes(out)  # the file is closed and readable
    assert not ep.completed and ep.n_samples == 11 and "missed the control deadline" in ep.attrs["end_reason"]
