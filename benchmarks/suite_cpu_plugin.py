"""A pytest plugin for bench_suite.py: each test's wall time and CPU time, its own process's and that of the
children it waited for (subprocesses, the pools a demo or an evaluation starts), one JSON line a test.

Loaded with `-p suite_cpu_plugin` (benchmarks/ on PYTHONPATH); writes to $BCIL_SUITE_CPU_LOG, appending, so the
xdist workers share one file (one short line a write).
"""

from __future__ import annotations

import json
import os
import resource
import time
from collections.abc import Generator
from typing import Any

import pytest


def _cpu() -> float:
    own, kids = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return own.ru_utime + own.ru_stime + kids.ru_utime + kids.ru_stime


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_makereport(item: pytest.Item, call: pytest.CallInfo[None]) -> Generator[None, Any, None]:
    outcome = yield
    if outcome.get_result().failed:
        item._bcil_failed = True  # type: ignore[attr-defined]


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_protocol(item: pytest.Item, nextitem: Any) -> Generator[None, None, None]:
    # setup, call and teardown together: a shared fixture's cost lands on the test that first needed it
    c0, t0 = _cpu(), time.perf_counter()
    yield
    row = {"nodeid": item.nodeid, "cpu": _cpu() - c0, "wall": time.perf_counter() - t0, "pid": os.getpid(),
           "failed": bool(getattr(item, "_bcil_failed", False))}
    path = os.environ.get("BCIL_SUITE_CPU_LOG")
    if path:
        with open(path, "a", encoding="utf-8") as f:
            f.write(json.dumps(row) + "\n")
