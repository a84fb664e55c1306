"""Where the test suite's time goes: the README's test command with each test's CPU time counted, children
included, against the floor the machine's cores set.

    python benchmarks/bench_suite.py [--workers 2] [--top 15] [-- PYTEST_ARGS...]

It runs `python -m pytest -q -n WORKERS -p no:cacheprovider` (plus PYTEST_ARGS, e.g. `-m "not slow"`) with
`suite_cpu_plugin`, which times each test's setup, call and teardown in wall time and in CPU time: its worker's and
that of every child process it waited for (a CLI subprocess, the pool of a demo or an evaluation). It prints the
suite's wall time beside its CPU floor (all the CPU the run used, over the cores the run may use: no schedule
finishes sooner), then the CPU by test file and the costliest tests. The wall / floor ratio says how much
scheduling could still gain; the CPU table says where less work would.
"""

from __future__ import annotations

import argparse
import collections
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def _children_cpu() -> float:
    r = resource.getrusage(resource.RUSAGE_CHILDREN)
    return r.ru_utime + r.ru_stime


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--workers", type=int, default=2, help="pytest-xdist workers (the README's command: 2)")
    ap.add_argument("--top", type=int, default=15, help="costliest tests listed")
    ap.add_argument("pytest_args", nargs="*", help="more pytest arguments, after --")
    a = ap.parse_args()
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    with tempfile.TemporaryDirectory() as d:
        log = Path(d) / "tests.jsonl"
        env = dict(os.environ, BCIL_SUITE_CPU_LOG=str(log),
                   PYTHONPATH=os.pathsep.join(filter(None, [str(ROOT / "benchmarks"), os.environ.get("PYTHONPATH")])))
        cmd = [sys.executable, "-m", "pytest", "-q", "-n", str(a.workers), "-p", "no:cacheprovider",
               "-p", "suite_cpu_plugin", *a.pytest_args]
        c0, t0 = _children_cpu(), time.perf_counter()
        done = subprocess.run(cmd, cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        rc = done.returncode
        wall, cpu = time.perf_counter() - t0, _children_cpu() - c0
        rows = [json.loads(line) for line in log.read_text(encoding="utf-8").splitlines()] if log.exists() else []
    if not rows:
        print(f"pytest exited {rc} and timed no test", file=sys.stderr)
        return 1
    failed = [r["nodeid"] for r in rows if r.get("failed")]
    if rc:  # the figures still stand; what failed is said first
        print("\n".join(ln for ln in done.stdout.splitlines() if ln.startswith(("FAILED", "ERROR")))
              or done.stdout[-2000:])
    counted = sum(r["cpu"] for r in rows)
    floor = cpu / min(cores, a.workers)
    print(f"{len(rows)} tests ({len(failed)} failed), pytest exit {rc}, {a.workers} workers on {cores} cores")
    print("| wall s | CPU s (all processes) | CPU floor s (CPU / cores used) | wall / floor | CPU in tests s | "
          "CPU outside tests s |")
    print("| --- | --- | --- | --- | --- | --- |")
    print(f"| {wall:.1f} | {cpu:.1f} | {floor:.1f} | {wall / floor:.2f} | {counted:.1f} | {cpu - counted:.1f} |")
    by_file: dict[str, list[float]] = collections.defaultdict(lambda: [0, 0.0, 0.0])
    for r in rows:
        f = by_file[r["nodeid"].split("::", 1)[0]]
        f[0] += 1
        f[1] += r["cpu"]
        f[2] += r["wall"]
    print("\n| test file | tests | CPU s | share of the suite's CPU | wall s (summed over tests) |")
    print("| --- | --- | --- | --- | --- |")
    for name, (n, c, w) in sorted(by_file.items(), key=lambda kv: -kv[1][1]):
        if c < 0.01 * cpu:
            continue
        print(f"| {name} | {n} | {c:.1f} | {100 * c / cpu:.1f}% | {w:.1f} |")
    rest = [v for v in by_file.values() if v[1] < 0.01 * cpu]
    if rest:
        print(f"| {len(rest)} files under 1% each | {sum(v[0] for v in rest):.0f} | {sum(v[1] for v in rest):.1f} | "
              f"{100 * sum(v[1] for v in rest) / cpu:.1f}% | {sum(v[2] for v in rest):.1f} |")
    print("\n| costliest tests (setup, call and teardown) | CPU s | wall s |\n| --- | --- | --- |")
    for r in sorted(rows, key=lambda r: -r["cpu"])[:a.top]:
        print(f"| {r['nodeid']} | {r['cpu']:.1f} | {r['wall']:.1f} |")
    return rc


if __name__ == "__main__":
    raise SystemExit(main())
