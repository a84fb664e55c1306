"""Stroke metrics on analytic signals: strokes of known count, periods, lengths and contact, with jitter added."""

from __future__ import annotations

import numpy as np
import pytest

from kinova_bcil.tasks.metrics import (
    PlayCondition,
    phase_resample,
    reference_strokes,
    stroke_metrics,
    stroke_segments,
    turning_points,
)

DT = 0.001


def strokes_signal(periods: list[float], lengths: list[float], rest: float = 5.0, hold: float = 3.0,
                   jitter: float = 0.0, seed: int = 0, gap: float = 0.0) -> tuple[np.ndarray, np.ndarray, list[float]]:
    """Pad travel at rest, then one raised-cosine stroke per (period, length) from the rest point and back, `gap`
    seconds at rest between strokes, then at rest again (as the simulated operator strokes); white jitter of
    +-`jitter` m on top. Returns time, (N, 2) xy and each stroke's start time."""
    t = np.arange(0.0, rest + sum(periods) + gap * len(periods) + hold, DT)
    x = np.zeros_like(t)
    starts, t0 = [], rest
    for T, L in zip(periods, lengths, strict=True):
        sel = (t >= t0) & (t < t0 + T)
        x[sel] = 0.5 * L * (1 - np.cos(2 * np.pi * (t[sel] - t0) / T))
        starts.append(t0)
        t0 += T + gap
    x += np.random.default_rng(seed).uniform(-jitter, jitter, t.size)
    return t, np.stack([0.3 + x, np.full_like(x, -0.1)], axis=1), starts


def test_four_strokes_with_jitter_give_their_count_periods_and_lengths() -> None:
    periods, lengths = [8.0, 10.0, 12.0, 9.0], [0.20, 0.24, 0.28, 0.22]
    t, xy, starts = strokes_signal(periods, lengths, jitter=0.004)
    window = (5.0, 5.0 + sum(periods))
    force = np.full_like(t, 15.0)
    m = stroke_metrics(t, force, xy, window)
    assert m.count == 4
    # a raised-cosine stroke's period and start exactly (to a few samples), however long the rest before it
    assert np.allclose([k.period for k in m.strokes], periods, atol=0.01)
    assert np.allclose([k.start for k in m.strokes], starts, atol=0.01)
    assert np.allclose([k.length for k in m.strokes], lengths, atol=0.002)  # jitter is smoothed out
    assert m.contact_share == pytest.approx(1.0) and m.first_contact == 0.0


def test_rests_between_strokes_count_in_the_interval_not_the_period() -> None:
    # a policy that waits 3 s at each turn: strokes of 10 s that start every 13 s
    t, xy, starts = strokes_signal([10.0] * 3, [0.2] * 3, gap=3.0)
    m = stroke_metrics(t, np.ones_like(t), xy, (0.0, t[-1]))
    assert m.count == 3 and m.period_mean == pytest.approx(10.0, abs=0.02)
    assert np.allclose([k.start for k in m.strokes], starts, atol=0.02)
    assert m.interval_mean == pytest.approx(13.0, abs=0.02) and m.as_dict()["stroke_interval_mean"] == m.interval_mean
    t1, xy1, _ = strokes_signal([10.0], [0.2])
    assert np.isnan(stroke_metrics(t1, np.ones_like(t1), xy1, (0.0, t1[-1])).interval_mean)


def test_jitter_alone_and_a_pad_at_rest_make_no_stroke() -> None:
    t = np.arange(0, 30, DT)
    rng = np.random.default_rng(1)
    xy = np.stack([0.3 + rng.uniform(-0.008, 0.008, t.size), np.zeros_like(t)], axis=1)  # 16 mm peak to peak
    assert stroke_metrics(t, np.zeros_like(t), xy, (0.0, 30.0)).count == 0
    # a fast tremor of 9 mm amplitude riding on the strokes adds no turn either
    t2, xy2, _ = strokes_signal([10.0] * 4, [0.24] * 4)
    xy2[:, 0] += 0.009 * np.sin(2 * np.pi * 8.0 * t2)
    m = stroke_metrics(t2, np.ones_like(t2), xy2, (5.0, 45.0))
    assert m.count == 4 and np.allclose([k.period for k in m.strokes], 10.0, atol=0.05)


def test_turning_points_of_a_clean_triangle_wave_are_exact() -> None:
    # 0 -> 1 -> 0 -> 1 -> 0 in unit steps: every turn at a known sample
    s = np.concatenate([np.linspace(0, 1, 101), np.linspace(1, 0, 101)[1:], np.linspace(0, 1, 101)[1:],
                        np.linspace(1, 0, 101)[1:], np.zeros(1000)])
    t = np.arange(s.size) * DT
    assert turning_points(s, 0.1, t) == [(0, -1), (100, 1), (200, -1), (300, 1), (400, -1)]
    # without time (or when the signal is still moving at its end) the last extreme is not a turn
    assert turning_points(s, 0.1) == [(0, -1), (100, 1), (200, -1), (300, 1)]
    with pytest.raises(ValueError):
        turning_points(s, 0.0)


def test_strokes_count_in_the_window_by_their_middle_and_contact_is_per_stroke() -> None:
    periods = [10.0] * 6
    t, xy, starts = strokes_signal(periods, [0.24] * 6)
    # the pad lifts for the first 2 s of every stroke: 80% contact
    phase = np.full_like(t, -1.0)
    for s0 in starts:
        sel = (t >= s0) & (t < s0 + 10.0)
        phase[sel] = t[sel] - s0
    force = np.where((phase >= 0) & (phase < 2.0), 0.0, 12.0)
    # window 16-56 s: stroke middles at 10, 20, ..., 60 s -> those at 20, 30, 40, 50 s
    m = stroke_metrics(t, force, xy, (16.0, 56.0))
    assert m.count == 4 and np.allclose([k.start for k in m.strokes], [15, 25, 35, 45], atol=0.01)
    assert m.contact_share == pytest.approx(0.8, abs=0.01)
    segs = stroke_segments(t, xy, (16.0, 56.0))
    assert [round(t[i1]) for _, i1, _ in segs] == [20, 30, 40, 50]  # the far turns


def test_play_condition_names_what_a_run_misses() -> None:
    cond = PlayCondition(min_strokes=4, period=0.25, length=0.25, contact=0.9)  # the pass mark before spec 2
    demo_t, demo_xy, _ = strokes_signal([10.0] * 4, [0.24] * 4)
    demo = stroke_metrics(demo_t, np.full_like(demo_t, 10.0), demo_xy, (5.0, 45.0))
    ref = reference_strokes([demo])
    assert ref[0] == pytest.approx(10.0, abs=0.01) and ref[1] == pytest.approx(0.24, abs=1e-3)
    assert cond.failures(demo, 0, ref) == []
    # a policy pressing at a third of the tempo: one slow stroke of 30 s in the window
    t, xy, _ = strokes_signal([30.0], [0.24])
    slow = stroke_metrics(t, np.full_like(t, 10.0), xy, (5.0, 45.0))
    why = cond.failures(slow, 0, ref)
    assert why[0] == "1 of 4 strokes" and any("stroke period" in w for w in why)
    assert not any("length" in w for w in why)
    # right tempo, short strokes, pad mostly off, one excess event
    t, xy, _ = strokes_signal([10.0] * 4, [0.1] * 4)
    short = stroke_metrics(t, np.where(t < 25, 0.0, 10.0), xy, (5.0, 45.0))
    why = cond.failures(short, 1, ref)
    assert [w.split()[0] for w in why] == ["stroke", "pad", "1"] and "length" in why[0]
    none = stroke_metrics(t, t * 0, xy, (50.0, 60.0))
    assert cond.failures(none, 2, ref) == ["0 of 4 strokes", "2 excess-force event(s)"]


def test_phase_resampling_aligns_strokes_of_different_periods() -> None:
    t, xy, _ = strokes_signal([8.0, 12.0], [0.24, 0.24])
    segs = stroke_segments(t, xy, (0.0, 30.0))
    shapes = phase_resample(xy[:, 0] - 0.3, segs, n=50)
    assert shapes.shape == (2, 50)
    np.testing.assert_allclose(shapes[0], shapes[1], atol=2e-3)  # the same stroke, whatever its period
    for (i0, i1, i2), shape, t0, T in zip(segs, shapes, [5.0, 13.0], [8.0, 12.0], strict=True):
        # the analytic stroke at the times the phases stand for: start -> far turn -> end, each half linear
        when = np.interp(np.arange(50) / 50, [0.0, 0.5, 1.0], [t[i0], t[i1], t[i2]])
        np.testing.assert_allclose(shape, 0.12 * (1 - np.cos(2 * np.pi * (when - t0) / T)), atol=2e-4)
    two = phase_resample(np.stack([xy[:, 0], -xy[:, 0]], axis=1), segs, n=10)
    assert two.shape == (2, 10, 2) and np.allclose(two[..., 0], -two[..., 1])


def test_a_candidate_is_judged_alike_from_its_runs_in_memory_and_read_back_from_json() -> None:
    import json

    from kinova_bcil.tasks.demo.analysis import Candidate, finite

    cond = PlayCondition(min_strokes=4, period=0.25, length=0.25, contact=0.9)  # the pass mark before spec 2
    t, xy, _ = strokes_signal([10.0] * 4, [0.24] * 4)
    strokes = stroke_metrics(t, np.full_like(t, 10.0), xy, (5.0, 45.0))
    ref = reference_strokes([strokes])
    still = stroke_metrics(t, np.full_like(t, 10.0), xy * 0, (5.0, 45.0))  # presses without moving: no stroke

    def entry(k: object, excess: int = 0) -> dict[str, object]:
        assert hasattr(k, "count")
        return {"stroke_contact_share": k.contact_share, "meets_condition": not cond.failures(k, excess, ref),
                "excess_events": excess, "completed": True, "strokes": k.count}

    runs = [entry(strokes), entry(still)]
    a = Candidate.of(3, runs)
    # the run without a stroke has no contact share (NaN in memory, null in metrics.json) and counts as 0
    assert a.met == 1 and a.runs == 2 and a.contact_mean == pytest.approx(0.5) and a.strokes_mean == 2.0
    assert Candidate.of(3, json.loads(json.dumps(finite(runs)))) == a
    pressing = Candidate.of(4, [entry(still), entry(still)])  # later epoch, never strokes
    unsafe = Candidate.of(5, [entry(strokes, excess=1), entry(strokes, excess=1)])
    assert max([pressing, unsafe, a], key=Candidate.rank) is a
    with pytest.raises(ValueError, match="epoch 6"):
        Candidate.of(6, [])
