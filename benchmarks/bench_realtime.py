"""Real-time teleoperation with and without the real-time settings, idle and beside a CPU hog, in one run.

    python benchmarks/bench_realtime.py [--seconds S] [--loops 1,4,10] [--priority P] [--cpu N]

Each row is `bcil record --realtime` on the simulator for S seconds: two arms, the mopping world, the operator,
and the episode written by the recorder's process through its relay thread. The loops: 1 ms (the default,
data/loop.yaml), 4 ms (data/loop_rs485_4ms.yaml, a Gen2 over RS-485) and 10 ms (data/loop_api_10ms.yaml, the
base's API). "without": plain wall-clock pacing at normal priority (sleep, then spin the last 0.9 ms), as before
the settings existed; "with": what `--realtime` asks for (runtime/rt.py): SCHED_FIFO at P for the control thread
alone, pinned to core N, memory locked, the GC out of the loop, and sleeping to the deadline. "hog": one process
spinning (`while :; do :; done`) on every core of the machine for the row's length. "floor": the runner at 1 ms
over an arm that costs nothing, without world or recording: the stalls the machine itself imposes on any loop.

Every row runs in a fresh process (locked memory lasts a process's life), "without" and "with" interleaved. The
period error is each cycle's start lateness after its deadline; "missed" counts cycles starting more than one
period late; a cycle more than max_missed_cycles + 1 periods late stops the run (the arms stopped, the reason
shown), and the row then gives the cycles before the stop; "recorded" is what the closed file holds. "steal ms"
is the hypervisor's steal time during the run, all cores (/proc/stat): stalls no setting inside the VM can
prevent. The ratios divide "without" by "with" (above 1: the settings help). On a shared VM other work disturbs
both; `uptime` is printed before and after.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

HERE = Path(__file__).resolve().parent
DATA = HERE.parent / "data"
LOOPS = {1: None, 4: DATA / "loop_rs485_4ms.yaml", 10: DATA / "loop_api_10ms.yaml"}  # ms -> loop file
FLOOR = 0  # the "floor" row: the runner at 1 ms over an arm that costs nothing, no world, no recording


class _NoArm:
    """An arm that answers at once and costs nothing: the floor row measures the machine, not the work."""

    name = "none"

    def read(self) -> object:
        from kinova_bcil.types import ArmState

        return ArmState.zeros()

    def command(self, cmd: object) -> object:
        return cmd

    def stop(self) -> None:
        pass


class _Hold:
    def reset(self, states: object) -> None:
        pass

    def compute(self, tick: object, states: list[object]) -> list[object]:
        import numpy as np

        return [np.zeros(6) for _ in states]

    def sample(self, tick: object, states: object, sent: object) -> object:
        raise AssertionError("no listener")


def floor_run(seconds: float, settings: str, priority: int, cpu: int | None) -> dict[str, object]:
    """The runner's own timing at 1 ms with nothing to do: what the machine allows any loop."""
    from kinova_bcil.config import default_loop
    from kinova_bcil.errors import SafetyError
    from kinova_bcil.runtime import rt
    from kinova_bcil.runtime.loop import Runner

    loop = default_loop()
    want = rt.RtSettings.full(priority, cpu) if settings == "with" else rt.RtSettings()
    runner = Runner([_NoArm()], _Hold(), loop, realtime=True, rt=want)  # type: ignore[list-item, arg-type]
    stop = ""
    steal0 = steal_ms()
    try:
        stats = runner.run(seconds).stats
    except SafetyError as e:
        stats, stop = runner.stats.summary(loop.control_period), str(e)
    a = runner.rt_applied
    policy = f"FIFO {a.priority}" + (f" core {a.cpu}" if a.cpu is not None else "") if a and a.fifo else "normal"
    return {"stats": stats, "stop": stop, "policy": policy, "steal_ms": steal_ms() - steal0, "recorded": "-"}


def one_run(loop_ms: int, seconds: float, settings: str, priority: int, cpu: int | None) -> dict[str, object]:
    """One real-time teleoperation run in this process, recorded to an HDF5 episode as `bcil record` does: its
    statistics, why it ended, what the settings got, and what the closed file holds."""
    if loop_ms == FLOOR:
        return floor_run(seconds, settings, priority, cpu)
    from kinova_bcil.config import (
        LoopConfig,
        TransportConfig,
        default_arm,
        default_loop,
        load_yaml,
        paper_calibration,
        paper_gains,
    )
    from kinova_bcil.errors import SafetyError
    from kinova_bcil.recording.reader import list_episodes
    from kinova_bcil.recording.writer import RecordingFile
    from kinova_bcil.runtime import rt
    from kinova_bcil.runtime.loop import Runner
    from kinova_bcil.tasks.mopping import build_world
    from kinova_bcil.tasks.operator import OperatorConfig
    from kinova_bcil.tasks.session import ControlSetup, host_gravity, run_teleop

    path = LOOPS[loop_ms]
    loop = load_yaml(path, LoopConfig) if path else default_loop()
    setup = ControlSetup(paper_gains(), paper_calibration(), loop, default_arm(),
                         host_gravity("slave", 0.50, "master"))
    w = build_world(0.50, OperatorConfig(), control_period=loop.control_period)
    runners: list[Runner] = []
    stop = ""
    want = rt.RtSettings.full(priority, cpu) if settings == "with" else rt.RtSettings()
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "bench.h5"
        with RecordingFile(out) as rf:  # its writer process and relay thread start before the run, as in record
            ep = rf.begin_episode({"control_period": loop.control_period}, extras=["pad_force", "stale"])
            steal0 = steal_ms()
            try:
                with rt.using(want):
                    r = run_teleop(TransportConfig(channel="master"), TransportConfig(channel="slave"), setup,
                                   seconds, realtime=True, listeners=[ep], extras=w.pad_force,
                                   on_runner=runners.append)
                stats = r.stats
            except SafetyError as e:
                if not runners:
                    raise
                stats = runners[0].stats.summary(loop.control_period)  # closed by the runner before it raised
                stop = str(e)
            finally:
                stolen = steal_ms() - steal0
                ep.end(completed=not stop, attrs={"end_reason": stop or "duration reached"})
                w.release()
        info = list_episodes(out)[0]  # the file as a reader finds it once closed
    applied = runners[0].rt_applied if runners else None
    policy = "normal"
    if applied is not None and applied.fifo:
        policy = f"FIFO {applied.priority}" + (f" core {applied.cpu}" if applied.cpu is not None else "")
    recorded = f"{info.n_samples} samples, {'complete' if info.completed else 'incomplete'}"
    if info.n_samples != stats.get("cycles", 0):
        raise SystemExit(f"the recording holds {info.n_samples} samples of {stats.get('cycles')} cycles")
    return {"stats": stats, "stop": stop, "policy": policy, "steal_ms": stolen, "recorded": recorded}


def steal_ms() -> float:
    """The hypervisor's steal time so far, all cores (ms): time the VM's cores were runnable but not run, which
    no priority inside the VM can win back."""
    try:
        fields = Path("/proc/stat").read_text().splitlines()[0].split()
        return float(fields[8]) * 1000 / os.sysconf("SC_CLK_TCK")
    except (OSError, IndexError, ValueError):
        return float("nan")


def hog(n: int) -> list[subprocess.Popen[bytes]]:
    """n processes spinning in user space, one per core: a browser, a compile, another helper's training."""
    shell = shutil.which("sh")
    cmd = [shell, "-c", "while :; do :; done"] if shell else [sys.executable, "-c", "while True: pass"]
    return [subprocess.Popen(cmd) for _ in range(n)]


def child(loop_ms: int, seconds: float, settings: str, priority: int, cpu: int | None) -> dict[str, object]:
    args = [sys.executable, __file__, "--one", f"{loop_ms}:{settings}", "--seconds", str(seconds),
            "--priority", str(priority), "--cpu", str(-1 if cpu is None else cpu)]
    env = {**os.environ, "PYTHONPATH": str(HERE.parent) + os.pathsep + os.environ.get("PYTHONPATH", "")}
    out = subprocess.run(args, capture_output=True, text=True, env=env, check=False)
    if out.returncode != 0:
        raise SystemExit(f"run {loop_ms} ms {settings} failed:\n{out.stderr}")
    result: dict[str, object] = json.loads(out.stdout.strip().splitlines()[-1])
    return result


def label(ms: int) -> str:
    return "floor " if ms == FLOOR else f"{ms:>3} ms"


def uptime() -> str:
    try:
        return "load average " + " ".join(Path("/proc/loadavg").read_text().split()[:3])
    except OSError:
        return "load average unknown"


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seconds", type=float, default=60.0, help="length of each run (s)")
    ap.add_argument("--loops", default="floor,1,4,10",
                    help="control periods to run (ms), of 1, 4, 10, and 'floor' (1 ms, no work)")
    ap.add_argument("--priority", type=int, default=50, help="SCHED_FIFO priority of the control thread")
    ap.add_argument("--cpu", type=int, default=None,
                    help="core the control thread is pinned to (default: the last core; -1: none)")
    ap.add_argument("--one", help=argparse.SUPPRESS)  # LOOP_MS:with|without, one run, JSON on stdout
    a = ap.parse_args()
    cores = sorted(os.sched_getaffinity(0))
    cpu = cores[-1] if a.cpu is None else (None if a.cpu < 0 else a.cpu)
    if a.one:
        loop_ms, settings = a.one.split(":")
        print(json.dumps(one_run(int(loop_ms), a.seconds, settings, a.priority, cpu)))
        return
    try:
        loops = [FLOOR if x.strip() == "floor" else int(x) for x in a.loops.split(",")]
    except ValueError:
        loops = [-1]
    if any(ms not in LOOPS and ms != FLOOR for ms in loops):
        raise SystemExit(f"--loops: give some of floor, {', '.join(map(str, sorted(LOOPS)))}")
    u = os.uname()
    print(f"{len(cores)} cores, kernel {u.release} {u.version}; {a.seconds:g} s per run; before: {uptime()}",
          flush=True)
    rows: list[tuple[int, str, str, dict[str, object]]] = []
    for ms in loops:
        for load in ("idle", "hog"):
            for settings in ("without", "with"):
                hogs = hog(len(cores)) if load == "hog" else []
                try:
                    r = child(ms, a.seconds, settings, a.priority, cpu)
                finally:
                    for p in hogs:
                        p.kill()
                        p.wait()
                rows.append((ms, load, settings, r))
                print(f"  {label(ms)} {load:<4} {settings:<7} done", file=sys.stderr, flush=True)
    print(f"after: {uptime()}", flush=True)
    head = (f"{'loop':>5} {'load':<5} {'settings':<8} {'control thread':<17} {'ran s':>6} {'err p50 us':>10} "
            f"{'p99 us':>8} {'max us':>8} {'missed':>6} {'work p99 us':>11} {'steal ms':>8}  {'recorded':<28} stop")
    print(head)
    print("-" * len(head))
    for ms, load, settings, r in rows:
        s: dict[str, float] = r["stats"]  # type: ignore[assignment]
        nan = float("nan")
        print(f"{label(ms)} {load:<5} {settings:<8} {r['policy']!s:<17} {s.get('wall_s', 0.0):6.1f} "
              f"{s.get('period_error_median_us', nan):10.1f} {s.get('period_error_p99_us', nan):8.1f} "
              f"{s.get('period_error_max_us', nan):8.0f} {s.get('overruns', 0):6.0f} "
              f"{s.get('work_p99_us', nan):11.0f} {r['steal_ms']:8.0f}  {r['recorded']!s:<28} {r['stop'] or '-'}")
    print()
    print(f"{'without / with':<15} {'err p99 ratio':>13} {'err max ratio':>13} {'missed per min':>16} {'ran s':>13}")
    by = {(ms, load, st): r["stats"] for ms, load, st, r in rows}
    for ms in loops:
        for load in ("idle", "hog"):
            wo: dict[str, float] = by[(ms, load, "without")]  # type: ignore[assignment]
            wi: dict[str, float] = by[(ms, load, "with")]  # type: ignore[assignment]
            if wo.get("cycles", 0.0) < 100:  # a percentile of a few cycles before an early stop means nothing
                p99 = mx = "n/a"
            else:
                p99, mx = (f"{wo.get(k, 0.0) / wi[k]:.1f}" if wi.get(k) else "inf"
                           for k in ("period_error_p99_us", "period_error_max_us"))
            ran = f"{wo.get('wall_s', 0.0):.1f} / {wi.get('wall_s', 0.0):.1f}"
            missed = f"{wo.get('overruns_per_min', 0.0):.0f} / {wi.get('overruns_per_min', 0.0):.0f}"
            print(f"{label(ms)} {load:<8} {p99:>13} {mx:>13} {missed:>16} {ran:>13}")
    print("target: with the settings, the 4 ms and 10 ms loops run the whole time beside the hog, none missed")


if __name__ == "__main__":
    main()
