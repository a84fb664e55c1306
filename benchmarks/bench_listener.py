"""The recorder's listener alone: microseconds per CycleSample, free-running, into a process writer.

    PYTHONPATH=/work/main python benchmarks/bench_listener.py main    # the label names the checkout measured
    PYTHONPATH=. python benchmarks/bench_listener.py branch

Five episodes of 20 000 calls each (a queue large enough that no block waits); prints the median and the fastest
episode. Run two checkouts interleaved, several times, in one session: a loaded machine swings single runs.
"""

from __future__ import annotations

import statistics
import sys
import tempfile
import time

import numpy as np

from kinova_bcil.recording import RecordingFile
from kinova_bcil.types import ArmSample, ArmState, CycleSample


def _arm(rng: np.random.Generator) -> ArmSample:
    v = rng.standard_normal((6, 6))
    return ArmSample(ArmState(v[0], v[1], v[2], v[3], 0.0), v[4], v[5])


def main() -> None:
    rng = np.random.default_rng(0)
    samples = [CycleSample(k, k * 1e-3, _arm(rng), _arm(rng), {"contact_force": 1.0}) for k in range(2000)]
    per_sample = []
    with RecordingFile(f"{tempfile.mkdtemp()}/x.h5", writer="process", min_free_bytes=0, queue_blocks=10000) as f:
        for _ in range(5):
            ep = f.begin_episode({"control_period": 1e-3})
            t0 = time.perf_counter()
            for i in range(20000):
                ep(samples[i % 2000])
            per_sample.append((time.perf_counter() - t0) / 20000 * 1e6)
            ep.end()
    label = sys.argv[1] if len(sys.argv) > 1 else ""
    print(f"{label} listener us/sample median {statistics.median(per_sample):.3f} min {min(per_sample):.3f}")


if __name__ == "__main__":
    main()
