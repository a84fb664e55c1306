"""Task metrics of mopping, from recorded signals (arrays in, numbers out).

contact_share: the share of the stroke window in which the desk pushes on the pad by more than `contact_force`;
normal force mean / RMS / peak over the window; excess-force events: separate stretches above `safe_force`;
stroke length: the peak-to-peak travel of the pad along the stroke axis; stroke frequency: from the strongest
component of the pad's travel (a zero-padded FFT, so the estimate is not locked to 1/window).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np
import numpy.typing as npt

Arr = npt.NDArray[np.float64]
CONTACT_FORCE = 0.5  # N: above this the pad is said to touch the desk
SAFE_FORCE = 60.0  # N: a normal force above this is an excess-force event


@dataclass(slots=True)
class MoppingMetrics:
    window_s: float
    contact_share: float
    force_mean: float
    force_rms: float
    force_peak: float
    excess_events: int
    stroke_length: float
    stroke_frequency: float

    def as_dict(self) -> dict[str, float]:
        return {k: float(v) for k, v in asdict(self).items()}


def _events(mask: npt.NDArray[np.bool_]) -> int:
    if mask.size == 0:
        return 0
    m = mask.astype(np.int8)
    return int(np.count_nonzero(np.diff(m) == 1) + (1 if m[0] else 0))


def mopping_metrics(
    time: Arr,
    pad_force: Arr,
    pad_xy: Arr,
    window: tuple[float, float],
    axis: tuple[float, float] = (1.0, 0.0),
    contact_force: float = CONTACT_FORCE,
    safe_force: float = SAFE_FORCE,
) -> MoppingMetrics:
    """Metrics over time in [window[0], window[1]); pad_force is the desk's normal force on the pad (N)."""
    sel = (time >= window[0]) & (time < window[1])
    f = np.asarray(pad_force)[sel]
    xy = np.asarray(pad_xy)[sel]
    if f.size < 2:
        return MoppingMetrics(0.0, float("nan"), *(float("nan"),) * 3, 0, float("nan"), float("nan"))
    dt = float(np.median(np.diff(time[sel])))
    a = np.asarray(axis, dtype=np.float64)
    a = a / np.linalg.norm(a)
    s = xy @ a
    s0 = s - s.mean()
    n = 1 << int(np.ceil(np.log2(max(len(s0), 2) * 8)))
    spec = np.abs(np.fft.rfft(s0 * np.hanning(len(s0)), n))
    freqs = np.fft.rfftfreq(n, dt)
    spec[0] = 0.0
    freq = float(freqs[int(np.argmax(spec))]) if spec.max() > 0 else float("nan")
    return MoppingMetrics(
        window_s=float(f.size * dt),
        contact_share=float(np.mean(f > contact_force)),
        force_mean=float(f.mean()),
        force_rms=float(np.sqrt(np.mean(f * f))),
        force_peak=float(f.max()),
        excess_events=_events(f > safe_force),
        stroke_length=float(s.max() - s.min()),
        stroke_frequency=freq,
    )


def position_error_rms(time: Arr, theta_m: Arr, theta_s: Arr, window: tuple[float, float]) -> Arr:
    """(6,) RMS of theta_m - theta_s (rad) over time in [window[0], window[1]); NaN where the window is empty.

    In play theta_m is the network's predicted master angle. In teleoperation the coupling holds the two arms within
    about a milliradian and moves them by force; a prediction that strays far from the slave drives it through the
    position channel instead, and that is the first thing to look at when a policy loses the desk.
    """
    sel = (np.asarray(time) >= window[0]) & (np.asarray(time) < window[1])
    if not sel.any():
        return np.full(6, np.nan)
    e = np.asarray(theta_m, dtype=np.float64)[sel] - np.asarray(theta_s, dtype=np.float64)[sel]
    return np.sqrt(np.mean(e * e, axis=0))


class TrackingMonitor:
    """A cheap listener accumulating, per joint, the RMS of theta_m - theta_s and of tau_m + tau_s.

    Each call only copies the four (6,) vectors into a block; the block is reduced every `_BLOCK` cycles (and when a
    result is asked for): eight numpy calls on six numbers each cycle cost more than the law itself."""

    _BLOCK = 1024

    def __init__(self) -> None:
        self.n = 0
        self.err2 = np.zeros(6)
        self.fsum2 = np.zeros(6)
        self._err_max = np.zeros(6)
        self.contact = 0
        self._buf = np.empty((self._BLOCK, 4, 6))
        self._i = 0

    def __call__(self, s: object) -> None:
        m = s.master.state  # type: ignore[attr-defined]
        sl = s.slave.state  # type: ignore[attr-defined]
        row = self._buf[self._i]
        row[0] = m.theta
        row[1] = sl.theta
        row[2] = m.tau
        row[3] = sl.tau
        self._i += 1
        if self._i == self._BLOCK:
            self._flush()
        if s.extras.get("pad_force", 0.0) > CONTACT_FORCE:  # type: ignore[attr-defined]
            self.contact += 1
        self.n += 1

    def _flush(self) -> None:
        b = self._buf[: self._i]
        e = b[:, 0] - b[:, 1]
        f = b[:, 2] + b[:, 3]
        self.err2 += (e * e).sum(axis=0)
        self.fsum2 += (f * f).sum(axis=0)
        if self._i:
            np.maximum(self._err_max, np.abs(e).max(axis=0), out=self._err_max)
        self._i = 0

    @property
    def err_max(self) -> Arr:
        """Largest |theta_m - theta_s| per joint so far (rad)."""
        self._flush()
        return self._err_max

    def rms_error(self) -> Arr:
        self._flush()
        return np.sqrt(self.err2 / max(self.n, 1))

    def rms_force_sum(self) -> Arr:
        self._flush()
        return np.sqrt(self.fsum2 / max(self.n, 1))
