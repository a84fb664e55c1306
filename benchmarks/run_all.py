"""Every benchmark, one after another: `python benchmarks/run_all.py [--quick]`. Each prints its own table."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
QUICK = {
    "bench_transport.py": ["--cycles", "5000"],
    "bench_teleop.py": ["--seconds", "5", "--realtime-seconds", "5"],
    "bench_recording.py": ["--quick"],
    "bench_learning.py": ["--quick"],
    "bench_identify.py": [],
    "bench_sdk.py": ["--cycles", "1000", "--repeat", "1"],
    "bench_view.py": ["--seconds", "3", "--realtime-seconds", "3", "--repeat", "1"],
    "bench_realtime.py": ["--seconds", "3"],
    "bench_threads.py": ["--steps", "1"],
    "bench_overlap.py": ["--steps", "3", "--episodes", "2"],
    "bench_suite.py": ["--", "-m", "not slow"],
}


def main() -> int:
    quick = "--quick" in sys.argv[1:]
    failed = 0
    for name, quick_args in QUICK.items():
        script = HERE / name
        if not script.exists():
            continue
        print(f"\n=== {name} ===", flush=True)
        rc = subprocess.call([sys.executable, str(script), *(quick_args if quick else [])])
        failed += rc != 0
    return 1 if failed else 0


if __name__ == "__main__":
    raise SystemExit(main())
