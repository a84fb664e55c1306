"""A lock-step run's own CPU time per cycle beside its wall time: for a machine whose core other jobs share.

    PYTHONPATH=TREE python benchmarks/bench_lockstep_cpu.py bench [SECONDS]   # TREE's bench_teleop lock-step run
    PYTHONPATH=TREE python benchmarks/bench_lockstep_cpu.py teleop ARGS...    # `bcil teleop ARGS` as a user runs it

On a core shared with another job, wall time is partly that job's; the thread's CPU time (`time.thread_time`
around `Runner.run`) is the run's own, so runs of two trees interleaved on such a core compare by it. Prints one
line: CPU_US, WALL_US (both per cycle, the runner's run only) and the cycles.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path
from typing import Any

from kinova_bcil.runtime import loop

_timed: dict[str, float] = {}
_run = loop.Runner.run


def _timed_run(self: loop.Runner, *args: Any, **kwargs: Any) -> loop.RunResult:
    c0, w0 = time.thread_time(), time.perf_counter()
    try:
        return _run(self, *args, **kwargs)
    finally:
        _timed.update(cpu=time.thread_time() - c0, wall=time.perf_counter() - w0, n=max(1, self.stats.n))


def _report() -> None:
    if _timed:
        n = _timed["n"]
        print(f"CPU_US {_timed['cpu'] / n * 1e6:.1f} WALL_US {_timed['wall'] / n * 1e6:.1f} CYCLES {n:.0f}",
              file=sys.__stderr__, flush=True)


def main() -> None:
    if len(sys.argv) < 2 or sys.argv[1] not in ("bench", "teleop"):
        raise SystemExit("usage: bench_lockstep_cpu.py bench [SECONDS] | teleop ARGS...")
    loop.Runner.run = _timed_run  # type: ignore[method-assign]
    if sys.argv[1] == "bench":
        import kinova_bcil

        # the bench of the tree on the path (PYTHONPATH=TREE), so one copy of this file times any checkout
        sys.path.insert(0, str(Path(kinova_bcil.__file__).resolve().parent.parent / "benchmarks"))
        import bench_teleop

        seconds = float(sys.argv[2]) if len(sys.argv) > 2 else 20.0
        _, stop = bench_teleop.teleop(seconds, realtime=False)
        if stop is not None:
            raise SystemExit(f"lock-step teleoperation {stop}")
        _report()
        return
    from kinova_bcil.cli.main import cli

    try:
        cli(args=sys.argv[1:], prog_name="bcil")  # "teleop --lockstep --duration 20 --quiet", say
    finally:
        _report()


if __name__ == "__main__":
    main()
