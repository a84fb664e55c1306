"""Training throughput and single-step policy latency, paper-size network (4 x 200 LSTM + FC, 18 in / 18 out).

    python benchmarks/bench_learning.py [--quick]

Training: series/s for mini-batches of 100 windows of 200 network steps (forward, MSE, backward, Adam step), on the
default torch thread count: oneDNN off, oneDNN on (what trainer.py uses), and bf16 autocast (--precision bf16).
Policy: one step, batch 1, one thread; median and p99 of wall time per step() call, for the plain module with oneDNN
on (stock), the torch backend (oneDNN off), the numpy fast backend (whole step, and the deferred split where the
recurrent half is precomputed off the critical path), and onnxruntime.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from kinova_bcil.config import DataConfig, ModelConfig, TrainConfig
from kinova_bcil.learning.model import BcilLSTM
from kinova_bcil.learning.normalize import MinMaxNormalizer
from kinova_bcil.learning.policy import Backend, Policy
from kinova_bcil.learning.trainer import Checkpoint, mkldnn


def bench_training(onednn: bool, batches: int, bf16: bool = False) -> float:
    torch.manual_seed(0)
    model = BcilLSTM(ModelConfig())
    opt = torch.optim.Adam(model.parameters(), lr=1e-3)
    x = torch.randn(100, 200, 18)
    y = torch.randn(100, 200, 18)
    times = []
    with mkldnn(onednn):
        for i in range(batches + 2):
            t0 = time.perf_counter()
            opt.zero_grad(set_to_none=True)
            with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
                pred, _ = model(x)
            loss = torch.nn.functional.mse_loss(pred.float(), y)
            loss.backward()
            opt.step()
            if i >= 2:  # the first batches include one-off kernel setup
                times.append(time.perf_counter() - t0)
    return 100 / float(np.median(times))


def _checkpoint() -> Checkpoint:
    torch.manual_seed(0)
    norm = MinMaxNormalizer(lo=-np.ones(18), hi=np.ones(18))
    return Checkpoint(
        model=BcilLSTM(ModelConfig()).eval(),
        x_norm=norm,
        y_norm=norm,
        model_cfg=ModelConfig(),
        data_cfg=DataConfig(),
        train_cfg=TrainConfig(),
        epoch=0,
        best_val=0.0,
        bad_epochs=0,
        history=[],
        fingerprint="",
        files=[],
    )


def _stats(ts: list[float]) -> tuple[float, float]:
    a = np.asarray(ts) * 1e6
    return float(np.median(a)), float(np.percentile(a, 99))


def bench_latency(n: int) -> list[tuple[str, float, float]]:
    ck = _checkpoint()
    xs = np.random.default_rng(0).uniform(-1, 1, (n, 18))
    rows = []
    torch.set_num_threads(1)

    # stock: the plain module, oneDNN on (torch's default), one step per call
    model = ck.model
    state = model.zero_state(1)
    ts = []
    with mkldnn(True), torch.inference_mode():
        for x in xs:
            t0 = time.perf_counter()
            y, state = model(torch.from_numpy(x).float().view(1, 1, 18), state)
            y.numpy()
            ts.append(time.perf_counter() - t0)
    rows.append(("stock nn.LSTM, oneDNN on", *_stats(ts[n // 10 :])))

    backends: tuple[tuple[str, Backend], ...] = (
        ("Policy torch (oneDNN off)", "torch"),
        ("Policy fast (numpy f32)", "fast"),
        ("Policy onnx (onnxruntime)", "onnx"),
    )
    for label, backend in backends:
        pol = Policy(ck, backend, threads=1)
        ts = []
        for x in xs:
            t0 = time.perf_counter()
            pol.step(x[:6], x[6:12], x[12:])
            ts.append(time.perf_counter() - t0)
        rows.append((label, *_stats(ts[n // 10 :])))

    pol = Policy(ck, "fast", deferred=True)
    crit, full = [], []
    for x in xs:
        t0 = time.perf_counter()
        pol.step(x[:6], x[6:12], x[12:])
        t1 = time.perf_counter()
        pol.prepare_next()
        t2 = time.perf_counter()
        crit.append(t1 - t0)
        full.append(t2 - t0)
    rows.append(("Policy fast deferred: step()", *_stats(crit[n // 10 :])))
    rows.append(("  ... step() + prepare_next()", *_stats(full[n // 10 :])))
    return rows


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true", help="fewer repetitions")
    args = ap.parse_args()
    batches = 3 if args.quick else 8
    n = 2000 if args.quick else 10000

    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads for training")
    print("\ntraining, paper-size model, batch 100 x 200 steps (target >= 100 series/s)")
    print(f"{'variant':34s} {'series/s':>10s}")
    for label, on, bf16 in (
        ("stock float32, oneDNN off", False, False),
        ("float32, oneDNN on (trainer)", True, False),
        ("bf16 autocast, oneDNN on", True, True),
    ):
        print(f"{label:34s} {bench_training(on, batches, bf16):10.1f}")

    print("\npolicy single step, batch 1, one thread (targets: median < 150 us, p99 < 300 us)")
    print(f"{'variant':34s} {'median us':>10s} {'p99 us':>10s}")
    for label, med, p99 in bench_latency(n):
        print(f"{label:34s} {med:10.1f} {p99:10.1f}")


if __name__ == "__main__":
    main()
