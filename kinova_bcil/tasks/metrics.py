"""Task metrics of mopping, from recorded signals (arrays in, numbers out).

contact_share: the share of the stroke window in which the desk pushes on the pad by more than `contact_force`;
normal force mean / RMS / peak over the window; excess-force events: separate stretches above `safe_force`;
stroke length: the peak-to-peak travel of the pad along the stroke axis; stroke frequency: from the strongest
component of the pad's travel (a zero-padded FFT, so the estimate is not locked to 1/window).

Strokes one by one (`stroke_metrics`): the pad's travel along the stroke axis is cut at its turning points, found
with hysteresis (a reversal counts only once the pad has come back `hysteresis` metres from its extreme, so jitter
is not a stroke). A stroke is one back-and-forth, from a low turning point over a high one to the next low one (the
demonstrations start each stroke at rest, the low end); it belongs to the window when its middle does. Each stroke
has a length (its peak-to-peak travel), a period and a share of its time with the pad on the desk. `PlayCondition`
judges those figures against the demonstrations'; its values are the task spec's (tasks.spec, data/task_*.yaml).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass, field

import numpy as np
import numpy.typing as npt

Arr = npt.NDArray[np.float64]
# the defaults of the functions below and of the listeners that run without a task spec (the force guard, the live
# status line); they are the default task spec's values (data/task_mopping.yaml), which a test holds them to
CONTACT_FORCE = 0.5  # N: above this the pad is said to touch the desk
SAFE_FORCE = 60.0  # N: a normal force above this is an excess-force event
HYSTERESIS = 0.02  # m: a reversal of the pad's travel shorter than this is jitter, not a turn (strokes are 0.1-0.3 m)
SMOOTH = 0.2  # s: the travel is smoothed over this before its turns are found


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


def turning_points(s: Arr, hysteresis: float, time: Arr | None = None, end_hold: float = 0.5) -> list[tuple[int, int]]:
    """Turning points of `s` with hysteresis: (index, +1 for a high / -1 for a low), in time order.

    A turn is confirmed once `s` has come back `hysteresis` from its extreme. The first extreme before the first
    confirmed move, and the last one if the motion ended there rather than being cut off (it lies `end_hold`
    seconds of `time` before the end, or `s` moved less than half the hysteresis over the last `end_hold`), count
    too. Without `time` the last extreme never counts.

    :param s: (N,) the signal (m)
    :param hysteresis: the smallest reversal that counts (m), > 0
    :param time: (N,) sample times (s), for the end rule
    :param end_hold: how long the signal must rest at its last extreme for it to count (s)
    :returns: the turning points
    :raises ValueError: when hysteresis is not positive
    """
    if not hysteresis > 0:
        raise ValueError(f"hysteresis must be > 0, got {hysteresis}")
    x = np.asarray(s, dtype=np.float64)
    n = x.size
    turns: list[tuple[int, int]] = []
    if n == 0:
        return turns
    hi = lo = 0
    d = 0  # direction of the current leg: +1 rising, -1 falling, 0 not yet known
    ext = 0
    xs = x.tolist()  # a Python loop over floats is several times faster than over numpy scalars
    for i in range(1, n):
        v = xs[i]
        if d == 0:
            if v > xs[hi]:
                hi = i
            if v < xs[lo]:
                lo = i
            if xs[hi] - xs[lo] >= hysteresis:
                if hi > lo:
                    turns.append((lo, -1))
                    d, ext = 1, hi
                else:
                    turns.append((hi, 1))
                    d, ext = -1, lo
        elif d > 0:
            if v > xs[ext]:
                ext = i
            elif xs[ext] - v >= hysteresis:
                turns.append((ext, 1))
                d, ext = -1, i
        else:
            if v < xs[ext]:
                ext = i
            elif v - xs[ext] >= hysteresis:
                turns.append((ext, -1))
                d, ext = 1, i
    if d != 0 and time is not None:
        tail = x[np.asarray(time) >= time[-1] - end_hold]
        if float(time[-1] - time[ext]) >= end_hold or float(np.ptp(tail)) < 0.5 * hysteresis:
            turns.append((ext, d))
    return turns


@dataclass(slots=True)
class Stroke:
    """One back-and-forth of the pad: low turn -> high turn -> low turn."""

    start: float  # s
    end: float  # s
    length: float  # peak-to-peak travel along the stroke axis (m)
    contact_share: float  # share of the stroke's time with the pad on the desk (1)

    @property
    def period(self) -> float:
        return self.end - self.start


@dataclass(slots=True)
class StrokeMetrics:
    """The strokes whose middle lies in the window, and their figures (NaN where there is no stroke)."""

    strokes: list[Stroke] = field(default_factory=list)
    first_contact: float = float("nan")  # s: when the pad first touched the desk in the run

    @property
    def count(self) -> int:
        return len(self.strokes)

    @property
    def period_mean(self) -> float:
        return float(np.mean([k.period for k in self.strokes])) if self.strokes else float("nan")

    @property
    def length_mean(self) -> float:
        return float(np.mean([k.length for k in self.strokes])) if self.strokes else float("nan")

    @property
    def interval_mean(self) -> float:
        """Mean time from one stroke's start to the next's (s): unlike period_mean, it counts rests at the turns;
        NaN with fewer than two strokes."""
        starts = [k.start for k in self.strokes]
        return float(np.mean(np.diff(starts))) if len(starts) > 1 else float("nan")

    @property
    def contact_share(self) -> float:
        """Share of the strokes' time (all of them together) with the pad on the desk; NaN without a stroke."""
        if not self.strokes:
            return float("nan")
        total = sum(k.period for k in self.strokes)
        return float(sum(k.contact_share * k.period for k in self.strokes) / total) if total > 0 else float("nan")

    def as_dict(self) -> dict[str, object]:
        return {
            "strokes": self.count,
            "stroke_period_mean": self.period_mean,
            "stroke_interval_mean": self.interval_mean,
            "stroke_length_mean": self.length_mean,
            "stroke_contact_share": self.contact_share,
            "first_contact": self.first_contact,
            "stroke_periods": [k.period for k in self.strokes],
            "stroke_lengths": [k.length for k in self.strokes],
            "stroke_contact_shares": [k.contact_share for k in self.strokes],
            "stroke_starts": [k.start for k in self.strokes],
        }


def _smoothed(x: Arr, n: int) -> Arr:
    """Centred moving average over n samples (fewer at the ends)."""
    if n <= 1:
        return x
    k = np.ones(n)
    return np.convolve(x, k, mode="same") / np.convolve(np.ones_like(x), k, mode="same")


def travel(time: Arr, pad_xy: Arr, axis: tuple[float, float] = (1.0, 0.0), smooth: float = SMOOTH) -> Arr:
    """(N,) the pad's travel along the stroke axis (m), smoothed over `smooth` seconds."""
    a = np.asarray(axis, dtype=np.float64)
    raw = np.asarray(pad_xy, dtype=np.float64) @ (a / np.linalg.norm(a))
    dt = float(np.median(np.diff(time))) if len(time) > 1 else 1.0
    return _smoothed(raw, max(1, round(smooth / dt)))


def stroke_segments(time: Arr, pad_xy: Arr, window: tuple[float, float], axis: tuple[float, float] = (1.0, 0.0),
                    hysteresis: float = HYSTERESIS, smooth: float = SMOOTH) -> list[tuple[int, int, int]]:
    """(start, high turn, end) sample indices of each stroke whose middle lies in [window[0], window[1]).

    Turning points are taken over the whole run, on the travel smoothed over `smooth` seconds, so a stroke that
    begins just before the window counts whole. A stroke's span is centred on the time the pad spends beyond the
    middle of its travel (between the crossings of the half-way level out and back), and lasts twice that: for a
    sinusoidal stroke exactly its period, and a rest at the low end (before the first stroke, between strokes,
    after the last) is not part of a stroke.
    """
    t = np.asarray(time, dtype=np.float64)
    s = travel(t, pad_xy, axis, smooth)
    turns = turning_points(s, hysteresis, t)
    out = []
    for k in range(len(turns) - 2):
        (i0, k0), (i1, _), (i2, _) = turns[k], turns[k + 1], turns[k + 2]
        if k0 != -1:
            continue  # a stroke starts at a low turn; kinds alternate, so the next two are high, then low
        # twice the time beyond the middle of the stroke, centred on that stretch: a sinusoidal stroke's
        # period and span exactly, blind to jitter (the crossings are steep) and to rests at the low end
        rise = i0 + int(np.flatnonzero(s[i0:i1 + 1] < 0.5 * (s[i0] + s[i1]))[-1])
        fall = i1 + int(np.flatnonzero(s[i1:i2 + 1] < 0.5 * (s[i1] + s[i2]))[0])
        quarter = 0.5 * (fall - rise)
        start, end = max(0, round(rise - quarter)), min(len(s) - 1, round(fall + quarter))
        if window[0] <= 0.5 * (t[start] + t[end]) < window[1]:
            out.append((start, i1, end))
    return out


def stroke_metrics(time: Arr, pad_force: Arr, pad_xy: Arr, window: tuple[float, float],
                   axis: tuple[float, float] = (1.0, 0.0), hysteresis: float = HYSTERESIS,
                   contact_force: float = CONTACT_FORCE, smooth: float = SMOOTH) -> StrokeMetrics:
    """The strokes of a run (whole-run signals: time s, the desk's normal force on the pad N, pad x, y m)."""
    t = np.asarray(time, dtype=np.float64)
    f = np.asarray(pad_force, dtype=np.float64)
    s = travel(t, pad_xy, axis, smooth)
    touching = f > contact_force
    strokes = []
    for i0, _, i2 in stroke_segments(t, pad_xy, window, axis, hysteresis, smooth):
        seg = slice(i0, i2)
        strokes.append(Stroke(float(t[i0]), float(t[i2]), float(np.ptp(s[i0:i2 + 1])),
                              float(np.mean(touching[seg]))))
    first = float(t[np.argmax(touching)]) if touching.any() else float("nan")
    return StrokeMetrics(strokes, first)


def recorded_strokes(time: Arr, extras: Mapping[str, Arr], window: tuple[float, float],
                     hysteresis: float = HYSTERESIS, contact_force: float = CONTACT_FORCE,
                     smooth: float = SMOOTH) -> StrokeMetrics:
    """stroke_metrics of a recorded episode, from its extras signals pad_force (N), pad_x and pad_y (m)."""
    xy = np.stack([extras["pad_x"], extras["pad_y"]], axis=1)
    return stroke_metrics(time, extras["pad_force"], xy, window, hysteresis=hysteresis, contact_force=contact_force,
                          smooth=smooth)


@dataclass(frozen=True, slots=True)
class PlayCondition:
    """A pass mark on a run's strokes against the demonstrations': enough complete strokes at their tempo and
    length, pad down, no excess. The values come from the task spec (tasks.spec.TaskSpec), never from here."""

    min_strokes: int
    period: float  # relative: mean stroke period within this of the demonstrations'
    length: float  # relative: mean stroke length within this of the demonstrations'
    contact: float  # share of stroke time with the pad on the desk, at least
    interval: float | None = None  # relative: mean start-to-start interval within this; None: not judged

    def failures(self, strokes: StrokeMetrics, excess_events: int, reference: tuple[float, float],
                 interval: float = float("nan")) -> list[str]:
        """What a run misses, in words; [] when it meets the condition.

        :param reference: the demonstrations' mean stroke period (s) and length (m)
        :param interval: the demonstrations' mean stroke interval (s); it is judged (with self.interval) only when
            it is known and the run has the two strokes an interval needs
        """
        period, length = reference
        out = []
        if strokes.count < self.min_strokes:
            out.append(f"{strokes.count} of {self.min_strokes} strokes")
        if strokes.count == 0:  # nothing to time, measure or weigh
            return out + ([f"{excess_events} excess-force event(s)"] if excess_events else [])
        if not abs(strokes.period_mean - period) <= self.period * period:  # NaN fails
            out.append(f"stroke period {strokes.period_mean:.2f} s against {period:.2f} s")
        if (self.interval is not None and strokes.count > 1 and np.isfinite(interval)
                and not abs(strokes.interval_mean - interval) <= self.interval * interval):
            out.append(f"stroke interval {strokes.interval_mean:.2f} s against {interval:.2f} s")
        if not abs(strokes.length_mean - length) <= self.length * length:
            out.append(f"stroke length {strokes.length_mean:.3f} m against {length:.3f} m")
        if not strokes.contact_share >= self.contact:
            out.append(f"pad on desk {100 * strokes.contact_share:.1f}% of stroke time")
        if excess_events:
            out.append(f"{excess_events} excess-force event(s)")
        return out


def reference_strokes(runs: Sequence[StrokeMetrics]) -> tuple[float, float]:
    """The demonstrations' mean stroke period (s) and length (m), over every stroke of every run."""
    periods = [k.period for r in runs for k in r.strokes]
    lengths = [k.length for r in runs for k in r.strokes]
    if not periods:
        return float("nan"), float("nan")
    return float(np.mean(periods)), float(np.mean(lengths))


def reference_interval(runs: Sequence[StrokeMetrics]) -> float:
    """The demonstrations' mean stroke interval (s): over every pair of consecutive strokes of every run."""
    gaps = [b.start - a.start for r in runs for a, b in zip(r.strokes, r.strokes[1:], strict=False)]
    return float(np.mean(gaps)) if gaps else float("nan")


def phase_resample(signal: Arr, segments: Sequence[tuple[int, int, int]], n: int = 100) -> Arr:
    """Each stroke of `signal` resampled onto a common phase axis: (strokes, n, ...) at phases k / n, k = 0..n-1.

    Phase 0 is the stroke's low start, 0.5 its high turn, 1 its end: each half is stretched on its own, so the
    far turn lines up even when the out and back legs took different times.
    """
    x = np.asarray(signal, dtype=np.float64)
    phase = np.arange(n) / n
    out = np.zeros((len(segments), n, *x.shape[1:]))
    for k, (i0, i1, i2) in enumerate(segments):
        idx = np.arange(i0, i2 + 1, dtype=np.float64)
        # sample index -> phase: 0 at i0, 0.5 at i1, 1 at i2, linear in between
        ph = np.interp(idx, [i0, i1, i2], [0.0, 0.5, 1.0])
        flat = x[i0:i2 + 1].reshape(i2 + 1 - i0, -1)
        out[k] = np.stack([np.interp(phase, ph, flat[:, c]) for c in range(flat.shape[1])], axis=1).reshape(
            n, *x.shape[1:])
    return out
