"""Training beside a busy core: one training step of the demo's network under OpenMP's wait policies and thread
counts, on an idle machine and beside a CPU hog (one process spinning on every core).

    python benchmarks/bench_threads.py [--steps 3] [--timeout 150]

Each configuration runs in a fresh process (OpenMP reads OMP_WAIT_POLICY once, when torch loads it): one warm-up
step, then `--steps` timed steps (forward, backward and Adam over a batch of 100 series of 200 network steps,
float32, oneDNN on, as the trainer runs them). The table gives the median step and its ratio to the first row (the
idle machine at torch's default policy and thread count) measured in the same run. A configuration that does not
finish its steps within --timeout prints its lower bound.
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import os
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent

STEP = r"""
import sys, time, torch
from kinova_bcil.config import ModelConfig
from kinova_bcil.learning.model import BcilLSTM
from kinova_bcil.learning.precision import mkldnn
threads, steps = int(sys.argv[1]), int(sys.argv[2])
if threads:
    torch.set_num_threads(threads)
torch.manual_seed(0)
m = BcilLSTM(ModelConfig())
opt = torch.optim.Adam(m.parameters())
x, y = torch.rand(100, 200, 18), torch.rand(100, 200, 18)
with mkldnn(True):
    for i in range(steps + 1):
        t0 = time.perf_counter()
        opt.zero_grad(set_to_none=True)
        p, _ = m(x, None)
        torch.nn.functional.mse_loss(p, y).backward()
        opt.step()
        if i:
            print(time.perf_counter() - t0, flush=True)
"""


def _spin() -> None:
    while True:
        pass


def run(policy: str | None, threads: int, steps: int, timeout: float) -> tuple[list[float], bool]:
    """The timed steps of one configuration (s each), and whether it finished within timeout."""
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    env.pop("OMP_WAIT_POLICY", None)
    if policy is not None:
        env["OMP_WAIT_POLICY"] = policy
    proc = subprocess.Popen([sys.executable, "-c", STEP, str(threads), str(steps)], env=env, stdout=subprocess.PIPE)
    t_end = time.monotonic() + timeout
    chunks: list[bytes] = []

    def drain(fd: int) -> None:
        # the raw descriptor: a non-blocking text stream fails inside its decoder when no data are there
        while True:
            try:
                b = os.read(fd, 65536)
            except BlockingIOError:
                return
            if not b:
                return
            chunks.append(b)

    try:
        assert proc.stdout is not None
        fd = proc.stdout.fileno()
        os.set_blocking(fd, False)
        while proc.poll() is None and time.monotonic() < t_end:
            time.sleep(0.05)
            drain(fd)
        drain(fd)
        times = [float(s) for s in b"".join(chunks).decode().split()]
        return times, len(times) >= steps
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=3)
    ap.add_argument("--timeout", type=float, default=150.0, help="s a configuration may take")
    a = ap.parse_args()
    cores = os.cpu_count() or 1
    configs = [(None, 0), ("PASSIVE", 0), (None, 1), ("PASSIVE", 1)]
    rows = []
    base = None
    for load in ("idle", f"beside {cores} spinning processes"):
        hogs = [mp.Process(target=_spin, daemon=True) for _ in range(cores if load != "idle" else 0)]
        for h in hogs:
            h.start()
        try:
            for policy, threads in configs:
                times, done = run(policy, threads, a.steps, a.timeout)
                if times:
                    times.sort()
                    med = times[len(times) // 2]
                else:
                    med = a.timeout
                base = base or med
                rows.append((load, policy or "torch's default (active spin)", threads or "default",
                             ("" if done else ">") + f"{med:.2f}", f"{med / base:.2f}", len(times)))
        finally:
            for h in hogs:
                h.kill()
    w = [max(len(str(r[i])) for r in rows) for i in range(6)]
    head = ("machine", "OMP_WAIT_POLICY", "threads", "step s (median)", "x first row", "steps timed")
    w = [max(wi, len(hi)) for wi, hi in zip(w, head, strict=True)]
    print(f"one training step, batch 100 x 200 steps, 4 x 200 LSTM, float32, {cores} cores")
    print(" | ".join(h.ljust(wi) for h, wi in zip(head, w, strict=True)))
    for r in rows:
        print(" | ".join(str(c).ljust(wi) for c, wi in zip(r, w, strict=True)))


if __name__ == "__main__":
    main()
