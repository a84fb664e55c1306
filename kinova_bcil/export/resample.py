"""Picking an episode's samples at a lower frame rate: pure functions, arrays in, indices out.

The network's own data set takes every n-th sample of the control period (learning/dataset.py), so an export at its
step does the same: frame j is the sample nearest to t0 + j / fps. Nothing is interpolated, so every
exported value is one the arms really reported, and an export at the control rate is the episode itself.
"""

from __future__ import annotations

import math

import numpy as np
import numpy.typing as npt


def frame_indices(time: npt.NDArray[np.float64], fps: int, control_period: float) -> npt.NDArray[np.int64]:
    """Sample indices of the frames of an episode exported at `fps`.

    :param time: (N,) loop time of each sample (s), increasing.
    :param fps: frames per second of the export (1/s), at most 1 / control_period.
    :param control_period: the episode's control period (s); a frame falls on a sample within half of it.
    :returns: (M,) indices into the episode's samples, increasing; M = 0 for an empty episode.
    :raises ValueError: for fps < 1 or an fps above the episode's own rate (that would invent samples).
    """
    if fps < 1:
        raise ValueError(f"fps must be >= 1, got {fps}")
    rate = 1.0 / control_period
    if fps > rate * (1 + 1e-9):
        raise ValueError(f"fps {fps} is above the episode's rate of {rate:g} samples/s")
    n = int(time.shape[0])
    if n == 0:
        return np.zeros(0, dtype=np.int64)
    span = float(time[-1] - time[0])
    m = math.floor(span * fps + 1e-6) + 1
    targets = time[0] + np.arange(m) / fps
    # half a period of slack: loop times are k * T in floating point, never exactly a frame's instant
    idx = np.searchsorted(time, targets + 0.5 * control_period, side="right") - 1
    return np.clip(idx, 0, n - 1).astype(np.int64)
