"""Training throughput against the machine's limit, and single-step policy latency, paper-size network (4 x 200
LSTM + FC, 18 in / 18 out).

    python benchmarks/bench_learning.py [--quick]

Training, in one run and side by side, batches of 100 windows of 200 network steps on the default thread count:
a large float32 GEMM (GFLOP/s, the machine's ceiling); a bare nn.LSTM forward and backward of the same shapes;
the trainer itself (trainer.train on synthetic episodes, its own series/s of a whole epoch after a warm-up
epoch); the stock module with oneDNN off; and bf16 autocast where the CPU runs it (skipped, saying why, where not).
Each row's achieved GFLOP/s counts the LSTM's matrix products (forward 2 x 4H(I+H) per step, layer and series;
backward twice that) and is printed as a fraction of the GEMM's; trainer / bare LSTM says what the trainer adds.
Policy: one step, batch 1, one thread; median and p99 of wall time per step() call, for the plain module with oneDNN
on (stock), the torch backend (oneDNN off), the numpy fast backend (whole step, and the deferred split where the
recurrent half is precomputed off the critical path), and onnxruntime.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import numpy.typing as npt
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from kinova_bcil.config import DataConfig, ModelConfig, TrainConfig
from kinova_bcil.learning.model import BcilLSTM
from kinova_bcil.learning.normalize import MinMaxNormalizer
from kinova_bcil.learning.policy import Backend, Policy
from kinova_bcil.learning.trainer import Checkpoint, bf16_unavailable, mkldnn, train
from kinova_bcil.tasks.demo import DemoConfig
from kinova_bcil.tasks.demo.plan import trainings
from kinova_bcil.tasks.demo.recipes import ORDER, RECIPES

H, LAYERS, IN, B, T = 200, 4, 18, 100, 200


def lstm_flops(batch: int = B, steps: int = T, hidden: int = H, layers: int = LAYERS, inputs: int = IN) -> float:
    """FLOPs of one forward and backward of the LSTM (matrix products only; the gates' elementwise work is a few
    percent): forward 2 x 4H (I + H) a step, layer and series; backward about twice the forward."""
    per_step = sum(2 * 4 * hidden * ((inputs if k == 0 else hidden) + hidden) for k in range(layers))
    return 3.0 * per_step * batch * steps


def bench_gemm(n: int = 2048, reps: int = 5) -> float:
    """GFLOP/s of an n x n float32 matrix product (2 n^3 FLOPs), best of `reps`."""
    a, b = torch.randn(n, n), torch.randn(n, n)
    torch.mm(a, b)
    best = min(_timed(lambda: torch.mm(a, b)) for _ in range(reps))
    return 2 * n**3 / best / 1e9


def _timed(f: Callable[[], object]) -> float:
    t0 = time.perf_counter()
    f()
    return time.perf_counter() - t0


def bench_bare_lstm(batches: int) -> float:
    """Series/s of a bare nn.LSTM forward and backward (a sum as the loss, no FC, no optimiser), oneDNN on."""
    torch.manual_seed(0)
    lstm = torch.nn.LSTM(IN, H, num_layers=LAYERS, batch_first=True)
    x = torch.randn(B, T, IN)

    def step() -> None:
        lstm.zero_grad(set_to_none=True)
        out, _ = lstm(x)
        out.sum().backward()

    with mkldnn(True):
        step()  # the first pass sets oneDNN's kernels up
        return B / float(np.median([_timed(step) for _ in range(batches)]))


def bench_stock(onednn: bool, batches: int, bf16: bool = False) -> float:
    """Series/s of the module's forward, MSE, backward and Adam step, written out (the trainer's arithmetic)."""
    torch.manual_seed(0)
    model = BcilLSTM(ModelConfig())
    opt = torch.optim.Adam(model.parameters(), lr=1e-3)
    x, y = torch.randn(B, T, IN), torch.randn(B, T, IN)

    def step() -> None:
        opt.zero_grad(set_to_none=True)
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
            pred, _ = model(x)
        torch.nn.functional.mse_loss(pred.float(), y).backward()
        opt.step()

    with mkldnn(onednn):
        step()
        return B / float(np.median([_timed(step) for _ in range(batches)]))


class _Arm:
    def __init__(self, a: np.ndarray) -> None:
        self.theta, self.dtheta, self.tau = a[:, :6], a[:, 6:12], a[:, 12:]


class _Episode:
    def __init__(self, i: int, n: int) -> None:
        rng = np.random.default_rng(i)
        self.name = f"ep_{i}"
        self.time: npt.NDArray[np.float64] = np.arange(n, dtype=np.float64) * 1e-3
        self.master, self.slave = _Arm(rng.standard_normal((n, 18))), _Arm(rng.standard_normal((n, 18)))


def bench_trainer(batches: int, precision: str = "float32") -> float:
    """Series/s of trainer.train's second epoch (the first warms up) of `batches` batches of 100 x 200 steps."""
    # one episode of n samples gives 20 phase series of n/20 steps, each (n/20 - 200)/stride + 1 windows
    stride = 10
    n = 20 * (T + stride * (B * batches // 20 - 1)) + 40
    with tempfile.TemporaryDirectory() as d:
        res = train([_Episode(0, n)], Path(d) / "m", ModelConfig(), DataConfig(window=T, stride=stride,
                    val_episodes=0, val_fraction=0.0), TrainConfig(max_epochs=2, patience=5, precision=precision))
    assert res.history[-1]["series_per_s"] > 0
    return float(res.history[-1]["series_per_s"])


def training_rows(batches: int, quick: bool, repeat: int) -> list[tuple[str, float | None, str]]:
    """(label, series/s or None when skipped, note) of every training row; the GEMM row's value is GFLOP/s.
    quick leaves out the oneDNN-off and precision-auto rows."""
    why_not = bf16_unavailable("cpu")
    # bare LSTM and trainer interleaved, best of each: other tenants of a shared machine only ever slow a run
    bare, trainer, gemm = [], [], []
    for _ in range(repeat):
        gemm.append(bench_gemm())
        bare.append(bench_bare_lstm(batches))
        trainer.append(bench_trainer(batches))
    rows: list[tuple[str, float | None, str]] = [
        ("float32 GEMM 2048^3 (GFLOP/s)", max(gemm), ""),
        ("bare nn.LSTM fwd+bwd, oneDNN on", max(bare), f"best of {repeat}: {' '.join(f'{v:.1f}' for v in bare)}"),
        ("trainer float32 (trainer.train)", max(trainer), f"best of {repeat}: {' '.join(f'{v:.1f}' for v in trainer)}"),
        ("bf16 autocast, oneDNN on", None if why_not else bench_stock(True, batches, bf16=True),
         f"skipped: {why_not.split('. ')[0]}" if why_not else ""),
    ]
    if not quick:
        rows += [("stock float32, oneDNN off", bench_stock(False, batches), ""),
                 ("trainer precision auto", bench_trainer(batches, "auto"), "bf16" if why_not is None else "float32")]
    return rows


def _checkpoint() -> Checkpoint:
    torch.manual_seed(0)
    norm = MinMaxNormalizer(lo=-np.ones(18), hi=np.ones(18))
    return Checkpoint.untrained(BcilLSTM(ModelConfig()).eval(), norm)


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
    ap.add_argument("--repeat", type=int, default=3, help="interleaved runs of the GEMM, bare LSTM and trainer")
    args = ap.parse_args()
    batches = 2 if args.quick else 8
    n = 2000 if args.quick else 10000

    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads for training")
    print(f"\ntraining, paper-size model, batch {B} x {T} steps; {lstm_flops() / 1e9:.1f} GFLOP a batch "
          "(LSTM matrix products, forward + backward)")
    print(f"{'variant':34s} {'series/s':>10s} {'GFLOP/s':>9s} {'of GEMM':>8s}  note")
    rows = training_rows(batches, args.quick, args.repeat)
    gemm = rows[0][1] or 0.0
    print(f"{rows[0][0]:34s} {'':>10s} {gemm:9.1f} {1:8.2f}")
    for label, sps, note in rows[1:]:
        if sps is None:
            print(f"{label:34s} {'-':>10s} {'-':>9s} {'-':>8s}  {note}")
            continue
        gf = sps / B * lstm_flops() / 1e9
        print(f"{label:34s} {sps:10.1f} {gf:9.1f} {gf / gemm:8.2f}  {note}", flush=True)
    bare, trainer = rows[1][1], rows[2][1]
    assert bare is not None and trainer is not None
    print(f"\ntrainer / bare LSTM {trainer / bare:.2f} (target >= 0.9); trainer GFLOP/s / GEMM "
          f"{trainer / B * lstm_flops() / 1e9 / gemm:.2f}")

    print("\nthe demo's training work per recipe (LSTM matrix products of its trainings, forward + backward), and the "
          "least time it can take")
    print(f"{'recipe':10s} {'TFLOP':>8s} {'at the trainer s':>17s} {'at the GEMM s':>14s}  trainings (epochs)")
    trainer_gf = trainer / B * lstm_flops() / 1e9
    for name in ORDER:
        cfg = RECIPES[name].apply(DemoConfig())
        runs = trainings(cfg)
        tflop = sum(e * w for _, e, w in runs) * lstm_flops(batch=1, steps=cfg.data.window) / 1e12
        print(f"{name:10s} {tflop:8.1f} {tflop * 1e3 / trainer_gf:17.0f} {tflop * 1e3 / gemm:14.0f}  "
              + ", ".join(f"{n} ({e})" for n, e, _ in runs))

    print("\npolicy single step, batch 1, one thread (targets: median < 150 us, p99 < 300 us)")
    print(f"{'variant':34s} {'median us':>10s} {'p99 us':>10s}")
    for label, med, p99 in bench_latency(n):
        print(f"{label:34s} {med:10.1f} {p99:10.1f}")


if __name__ == "__main__":
    main()
