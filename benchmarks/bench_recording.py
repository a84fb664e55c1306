"""What recording costs a 1 kHz control loop, and how fast the writer is.

    python benchmarks/bench_recording.py            # full: 3 rounds x 3 phases x 5 s, then 15 episodes x 20 s
    python benchmarks/bench_recording.py --quick    # a minute or so

1. Paced loop: a simulated 1 kHz loop (time.sleep to each deadline, a small numpy "control law", a fresh
   CycleSample each cycle) runs without a recorder, with a writer thread and with a writer process, interleaved in
   rounds in the same run so machine noise hits all three alike. Per cycle it measures the compute time (wake-up to
   end of the cycle's work, the listener included), the listener's own time and the wake-up lateness (how late the
   loop thread got the CPU and the GIL back after its deadline): a writer thread holding the GIL shows up there.
2. Throughput: a free-running producer feeds 60 000 samples; writer samples/s = samples / time spent writing.
3. Queue depth: many paced episodes with the default (process) writer; the largest queue depth seen.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from kinova_bcil.recording import RecordingFile
from kinova_bcil.recording.writer import EpisodeRecorder
from kinova_bcil.types import ArmSample, ArmState, CycleSample

DT = 1e-3


def _law(theta_m: np.ndarray, theta_s: np.ndarray, tau_m: np.ndarray, tau_s: np.ndarray) -> np.ndarray:
    """Stand-in for the bilateral law's arithmetic (a few dozen microseconds of numpy, like the real cycle)."""
    kp, kd, kf = 100.0, 20.0, 0.1
    e = theta_m - theta_s
    return np.asarray(kp * e + kd * np.gradient(np.stack([e, 0.5 * e, 0.25 * e]), axis=0)[0] - kf * (tau_m + tau_s))


def _sample(k: int, rng: np.random.Generator) -> CycleSample:
    def arm() -> ArmSample:
        v = rng.standard_normal((6, 6))
        return ArmSample(ArmState(v[0], v[1], v[2], v[3], k * DT), v[4], v[5])

    m, s = arm(), arm()
    m.tau_ref = _law(m.state.theta, s.state.theta, m.state.tau, s.state.tau)
    s.tau_ref = -m.tau_ref
    return CycleSample(k, k * DT, m, s, {"contact_force": float(k % 7)})


def paced_loop(seconds: float, rec: EpisodeRecorder | None, rng: np.random.Generator) -> dict[str, np.ndarray]:
    n = round(seconds / DT)
    compute = np.empty(n)
    listener = np.zeros(n)
    late = np.empty(n)
    t_start = time.perf_counter() + 0.01
    for k in range(n):
        deadline = t_start + k * DT
        wait = deadline - time.perf_counter()
        if wait > 0:
            time.sleep(wait)
        t0 = time.perf_counter()
        late[k] = t0 - deadline
        sample = _sample(k, rng)
        t1 = time.perf_counter()
        if rec is not None:
            rec(sample)
        t2 = time.perf_counter()
        compute[k] = t2 - t0
        listener[k] = t2 - t1
    return {"compute": compute, "listener": listener, "late": late}


def _pct(x: np.ndarray, q: float) -> float:
    return float(np.percentile(x, q)) * 1e6


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="short phases and episodes")
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--phase-seconds", type=float, default=5.0)
    ap.add_argument("--episodes", type=int, default=15)
    ap.add_argument("--episode-seconds", type=float, default=20.0)
    args = ap.parse_args()
    if args.quick:
        args.rounds, args.phase_seconds, args.episodes, args.episode_seconds = 2, 3.0, 15, 2.0
    rng = np.random.default_rng(0)
    tmp = Path(tempfile.mkdtemp(prefix="bench_rec_"))

    # 1. paced loop, three phases interleaved
    results: dict[str, list[dict[str, np.ndarray]]] = {"none": [], "thread": [], "process": []}
    files = {w: RecordingFile(tmp / f"paced_{w}.h5", writer=w) for w in ("thread", "process")}  # type: ignore[arg-type]
    for _ in range(args.rounds):
        for phase in ("none", "thread", "process"):
            if phase == "none":
                results[phase].append(paced_loop(args.phase_seconds, None, rng))
                continue
            rec = files[phase].begin_episode({"control_period": DT})
            results[phase].append(paced_loop(args.phase_seconds, rec, rng))
            rec.end()
    for f in files.values():
        f.close()
    merged = {p: {key: np.concatenate([r[key] for r in rs]) for key in rs[0]} for p, rs in results.items()}
    base = merged["none"]
    print(f"\n1. paced 1 kHz loop, {args.rounds} rounds x {args.phase_seconds:g} s per phase (times in us)")
    print(
        f"{'recorder':<9} {'compute p50':>11} {'p99':>7} {'max':>8} {'added p50':>9} {'added p99':>9} "
        f"{'listener p50':>12} {'p99':>6} {'late p50':>8} {'p99':>7} {'max':>8} {'late>0.5ms':>10}"
    )
    for phase, r in merged.items():
        print(
            f"{phase:<9} {_pct(r['compute'], 50):>11.1f} {_pct(r['compute'], 99):>7.1f} "
            f"{r['compute'].max() * 1e6:>8.0f} {_pct(r['compute'], 50) - _pct(base['compute'], 50):>9.1f} "
            f"{_pct(r['compute'], 99) - _pct(base['compute'], 99):>9.1f} {_pct(r['listener'], 50):>12.1f} "
            f"{_pct(r['listener'], 99):>6.1f} {_pct(r['late'], 50):>8.1f} {_pct(r['late'], 99):>7.1f} "
            f"{r['late'].max() * 1e6:>8.0f} {int(np.sum(r['late'] > 5e-4)):>10d}"
        )

    # 2. throughput, free-running producer
    print("\n2. writer throughput, free-running producer, 60 000 samples")
    print(f"{'writer':<8} {'samples/s (writer)':>18} {'samples/s (end to end)':>22} {'ms/block':>9} {'q-full':>7}")
    samples = [_sample(k, rng) for k in range(1000)]
    for w in ("thread", "process"):
        with RecordingFile(tmp / f"fast_{w}.h5", writer=w, put_timeout=10.0) as rf:  # type: ignore[arg-type]
            rec = rf.begin_episode({"control_period": DT})
            t0 = time.perf_counter()
            for k in range(60_000):
                s = samples[k % 1000]
                s.k, s.t = k, k * DT
                rec(s)
            st = rec.end()
            wall = time.perf_counter() - t0
        print(
            f"{w:<8} {st.samples_written / st.write_time_total:>18.0f} {st.samples_written / wall:>22.0f} "
            f"{st.write_time_total / st.blocks_written * 1e3:>9.2f} {st.queue_full_events:>7d}"
        )

    # 3. queue depth over many paced episodes, default writer
    print(f"\n3. {args.episodes} paced episodes x {args.episode_seconds:g} s, process writer")
    depth = full = dropped = written = 0
    late_p99 = []
    with RecordingFile(tmp / "episodes.h5") as rf:
        for _ in range(args.episodes):
            rec = rf.begin_episode({"control_period": DT, "mop_length": 0.48})
            r = paced_loop(args.episode_seconds, rec, rng)
            st = rec.end()
            late_p99.append(_pct(r["late"], 99))
            depth = max(depth, st.max_queue_depth)
            full += st.queue_full_events
            dropped += st.dropped_samples
            written += st.samples_written
    print(f"{'samples':>9} {'max queue depth (blocks)':>24} {'queue-full':>10} {'dropped':>8} {'late p99 us':>12}")
    print(f"{written:>9d} {depth:>24d} {full:>10d} {dropped:>8d} {max(late_p99):>12.1f}")
    print(f"\nfiles in {tmp}")


if __name__ == "__main__":
    main()
