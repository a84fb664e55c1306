"""Whether the demo's simulator stages gain by overlapping its trainings: a recording stage and a training, one after
the other and at once, on this machine's cores.

    python benchmarks/bench_overlap.py [--steps 8] [--episodes 2] [--repeat 1]

The recording is the demo's own stage (`chain.recording` on `schedule.Pool`, `cfg.workers` processes, the standard
recipe's first `--episodes` demonstrations). The training is `--steps` steps of the demo's network (forward,
backward and Adam over 100 series of 200 steps, float32, torch's thread count) in a fresh process, as the demo's
training runs them. Each is timed alone, then both are started together. The table gives each one's wall time,
the two run one after the other (the sum of the alone times) against the two at once, and their ratio: above 1
the overlap saves time on this machine, at or below 1 it does not.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from bench_threads import STEP  # noqa: E402 - the demo's training step, as bench_threads times it


def train(steps: int) -> float:
    """Wall time (s) of one training process: its start, imports and `steps` steps."""
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    t0 = time.perf_counter()
    # STEP's arguments: torch's own thread count (0), then the steps after its warm-up one: `steps` in all
    subprocess.run([sys.executable, "-c", STEP, "0", str(steps - 1)], env=env, check=True, stdout=subprocess.DEVNULL)
    return time.perf_counter() - t0


def record(episodes: int, out: Path) -> float:
    """Wall time (s) of one recording stage of `episodes` demonstrations on a fresh pool of the demo's workers."""
    from kinova_bcil.config import paper_calibration
    from kinova_bcil.tasks.demo.chain import recording
    from kinova_bcil.tasks.demo.config import DemoConfig
    from kinova_bcil.tasks.demo.workers import record_job
    from kinova_bcil.tasks.schedule import Pool
    from kinova_bcil.tasks.session import ControlSetup

    cfg = DemoConfig()
    lengths, operators = cfg.demonstrations(n=episodes)
    files = [out / f"demos_{i}.h5" for i in range(min(cfg.workers, episodes))]
    for f in files:
        f.unlink(missing_ok=True)
    rec = recording(files, lengths, operators, ControlSetup.demo(paper_calibration()), cfg, cfg.slave_push, None)
    t0 = time.perf_counter()
    with Pool(cfg.workers) as pool:
        pool.map(record_job, [(j,) for j in rec.jobs], lambda line: None, "record", "record")
    return time.perf_counter() - t0


def both(steps: int, episodes: int, out: Path) -> tuple[float, float, float]:
    """Training and recording started together: (training's wall, recording's wall, both done) in s."""
    got: dict[str, float] = {}
    t0 = time.perf_counter()
    th = threading.Thread(target=lambda: got.__setitem__("train", train(steps)))
    th.start()
    got["record"] = record(episodes, out)
    th.join()
    return got["train"], got["record"], time.perf_counter() - t0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--steps", type=int, default=8, help="training steps (about 2 s each on 2 AVX2 cores)")
    ap.add_argument("--episodes", type=int, default=2, help="demonstrations recorded (60 simulated s each)")
    ap.add_argument("--repeat", type=int, default=1, help="rounds of the three measurements, interleaved")
    a = ap.parse_args()
    print(f"cores {os.cpu_count()}, torch threads default, {a.steps} training steps, {a.episodes} episodes")
    print("| round | training alone s | recording alone s | one after the other s | at once s | "
          "(training, recording) at once s | after / at once |")
    print("| --- | --- | --- | --- | --- | --- | --- |")
    with tempfile.TemporaryDirectory() as d:
        out = Path(d)
        for r in range(a.repeat):
            t = train(a.steps)
            s = record(a.episodes, out)
            tb, sb, wall = both(a.steps, a.episodes, out)
            print(f"| {r + 1} | {t:.1f} | {s:.1f} | {t + s:.1f} | {wall:.1f} | ({tb:.1f}, {sb:.1f}) | "
                  f"{(t + s) / wall:.2f} |", flush=True)


if __name__ == "__main__":
    main()
