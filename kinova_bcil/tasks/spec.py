"""The task spec: what a play run of the mopping task must do, and how it is measured, in one validated YAML file.

data/task_mopping.yaml is the pass mark: runs of `play_duration`, strokes counted when their middle lies in
`stroke_window`, mean period, interval and length within `tolerance` of the demonstrations', the pad on the desk
for at least the `contact` bound (a percentile of the training demonstrations' own contact, or a fixed share), no
excess-force event. Its `strict` section is the pass mark of earlier reports (58 s, 16-56 s, 90%): every run is
judged both ways, so that old figures stay comparable. `bcil play`, `bcil demo` and `bcil evaluate` read it
(--task FILE), and every report embeds it with its version and fingerprint.
"""

from __future__ import annotations

import hashlib
import json
import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np
import numpy.typing as npt
from pydantic import Field, PrivateAttr, model_validator

from kinova_bcil.config import DATA_DIR, Model, default_path, load_yaml
from kinova_bcil.tasks.metrics import (
    PlayCondition,
    StrokeMetrics,
    mopping_metrics,
    recorded_strokes,
    reference_interval,
    reference_strokes,
    stroke_metrics,
)

Arr = npt.NDArray[np.float64]
DEFAULT_TASK = "task_mopping.yaml"
QUICK_TASK = "task_mopping_quick.yaml"  # the demo's and evaluate's --quick: 13 s demonstrations, one stroke
PROFILES = ("pass", "strict")
LONGEST = 3600.0  # s: the longest run a command takes (cli.common.LONGEST_RUN)


class Tolerance(Model):
    """How far a run's mean stroke figures may lie from the demonstrations', each relative to theirs."""

    period: float = Field(gt=0, le=1, description="mean stroke period (1)")
    interval: float | None = Field(
        gt=0, le=1, description="mean interval from one stroke's start to the next, rests at the turns included (1); "
        "null: not judged; judged only on runs of two strokes or more")
    length: float = Field(gt=0, le=1, description="mean stroke length (1)")


class ContactRule(Model):
    """The least share of stroke time with the pad on the desk: a percentile of the demonstrations', or fixed."""

    percentile: float | None = Field(
        None, ge=0, le=100, description="this percentile of the training demonstrations' stroke contact shares, "
        "one share a demonstration (%)")
    share: float | None = Field(None, ge=0, le=1, description="a fixed bound (1)")

    @model_validator(mode="after")
    def _one(self) -> ContactRule:
        if (self.percentile is None) == (self.share is None):
            raise ValueError("give one of percentile (of the demonstrations' contact) or share (a fixed bound)")
        return self

    def text(self) -> str:
        if self.share is not None:
            return f"fixed {100 * self.share:.1f}%"
        return f"{ordinal(self.percentile or 0.0)} percentile of the demonstrations'"


def ordinal(q: float) -> str:
    """10 -> "10th", 1 -> "1st", 2.5 -> "2.5th"."""
    n = f"{q:g}"
    if not float(q).is_integer() or 10 <= int(q) % 100 <= 20:
        return n + "th"
    return n + {1: "st", 2: "nd", 3: "rd"}.get(int(q) % 10, "th")


class Fallback(Model):
    """The demonstrations' figures to judge by when a run's own cannot be read (`bcil play` of a model whose
    training files are gone): a named set's, stated here and labelled so wherever they are used."""

    source: str = Field(min_length=1, description="which demonstrations the figures are of")
    period: float = Field(gt=0, description="their mean stroke period (s)")
    interval: float | None = Field(gt=0, description="their mean stroke interval (s); null: one stroke each, so "
                                   "the interval is not judged")
    length: float = Field(gt=0, description="their mean stroke length (m)")
    contact: float = Field(ge=0, le=1, description="the contact bound a percentile rule gives on them (1)")
    first_stroke: tuple[float, float] = Field(description="earliest and latest start of their first stroke (s)")


class Profile(Model):
    """One pass mark: the run's length, where strokes count, and the bounds on them."""

    play_duration: float = Field(gt=0, le=LONGEST, description="length of a play run (s)")
    stroke_window: tuple[float, float] = Field(
        description="a stroke counts when its middle lies in [start, end) (s)")
    min_strokes: int = Field(ge=1, description="complete strokes the window must hold (1)")
    tolerance: Tolerance
    contact: ContactRule

    @model_validator(mode="after")
    def _window(self) -> Profile:
        a, b = self.stroke_window
        if not 0 <= a < b <= self.play_duration:
            raise ValueError(f"stroke_window {a:g}-{b:g} s must lie within the {self.play_duration:g} s run, start "
                             "before end")
        return self


class TaskSpec(Profile):
    """The task's pass mark (this profile, "pass"), its `strict` profile and what both share: how a stroke is found
    and what counts as contact and as excess force."""

    version: str = Field(min_length=1, description="the spec's version, written beside every verdict")
    task: Literal["mopping"] = Field(description="the task the spec is of")
    demonstration_duration: float = Field(
        gt=0, le=LONGEST, description="the demonstrator's nominal script: reach, settle, strokes, hold (s); each "
        "demonstration's drawn stroke period makes its own a few seconds longer or shorter")
    stroke_hysteresis: float = Field(gt=0, le=0.2, description="smallest reversal of the pad's travel that is a "
                                     "turn (m)")
    stroke_smoothing: float = Field(ge=0, le=5, description="the travel is smoothed over this before its turns are "
                                    "found (s)")
    contact_force: float = Field(gt=0, le=50, description="above this normal force the pad touches the desk (N)")
    safe_force: float = Field(gt=0, description="a normal force above this is an excess-force event (N)")
    fallback: Fallback
    strict: Profile = Field(description="the earlier pass mark, judged beside this one")

    _source: str = PrivateAttr(default="")

    @model_validator(mode="after")
    def _forces(self) -> TaskSpec:
        from kinova_bcil.tasks.session import STOP_FORCE

        if not self.contact_force < self.safe_force <= STOP_FORCE:
            raise ValueError(f"safe_force must lie above contact_force and at most at the {STOP_FORCE:.0f} N at "
                             "which a run stops")
        return self

    @property
    def source(self) -> str:
        """The file the spec was read from ("" when built in code)."""
        return self._source

    @property
    def shown(self) -> str:
        """The file as reports name it: the package's own specs as data/NAME, so no report holds a machine's path;
        a user's file as they gave it."""
        p = Path(self._source)
        try:
            return p.resolve().relative_to(DATA_DIR.parent.resolve()).as_posix() if self._source else ""
        except ValueError:
            return self._source

    def profile(self, name: str) -> Profile:
        """"pass" (the spec itself) or "strict"."""
        if name not in PROFILES:
            raise ValueError(f"no profile {name!r}: {PROFILES}")
        return self if name == "pass" else self.strict

    def fingerprint(self) -> str:
        """sha256 of the spec's values (not of its file's layout or comments): what a verdict was judged by."""
        text = json.dumps(self.model_dump(mode="json"), sort_keys=True, separators=(",", ":"))
        return hashlib.sha256(text.encode()).hexdigest()

    def header(self) -> dict[str, Any]:
        """The spec as reports embed it: version, fingerprint, file and every value."""
        return {"version": self.version, "fingerprint": self.fingerprint(), "file": self.shown,
                "spec": self.model_dump(mode="json")}

    def title(self) -> str:
        """One line naming the spec: task, version, short fingerprint and file."""
        where = f", {self.shown}" if self.source else ""
        return f"task spec {self.task} version {self.version} ({self.fingerprint()[:12]}{where})"

    def strokes_of(self, name: str, time: Arr, pad_force: Arr, pad_xy: Arr) -> tuple[StrokeMetrics, int]:
        """The strokes and the excess-force events of a play run under a profile: its first play_duration seconds,
        the profile's window, the spec's stroke detection and force limits."""
        p = self.profile(name)
        t = np.asarray(time, dtype=np.float64)
        keep = t < p.play_duration
        f, xy = np.asarray(pad_force)[keep], np.asarray(pad_xy)[keep]
        k = stroke_metrics(t[keep], f, xy, p.stroke_window, hysteresis=self.stroke_hysteresis,
                           contact_force=self.contact_force, smooth=self.stroke_smoothing)
        m = mopping_metrics(t[keep], f, xy, p.stroke_window, contact_force=self.contact_force,
                            safe_force=self.safe_force)
        return k, m.excess_events

    def demonstration_strokes(self, name: str, episodes: Iterable[Any]) -> list[StrokeMetrics]:
        """The strokes of recorded demonstrations under a profile's window: each whole, however long it ran."""
        w = self.profile(name).stroke_window
        return [recorded_strokes(ep.time, ep.extras, w, hysteresis=self.stroke_hysteresis,
                                 contact_force=self.contact_force, smooth=self.stroke_smoothing) for ep in episodes]

    def check_demo(self, script: float, change_time: float) -> None:
        """Refuse a spec that does not fit the demo about to run (ConfigError, one line): its demonstrations are
        not the ones to be recorded, or the demo's length change would come at or after its play runs' end.

        :param script: the demonstrator's nominal script length (s), OperatorConfig.duration
        :param change_time: when the mop changes length in the demo's change runs (s), DemoConfig.change_time
        """
        from kinova_bcil.errors import ConfigError
        from kinova_bcil.tasks.mopping import check_change_time

        where = self.source or "task spec"
        if abs(script - self.demonstration_duration) > 1e-6:
            raise ConfigError(
                f"{where}: field 'demonstration_duration': {self.demonstration_duration:g} s, but the "
                f"demonstrator's script lasts {script:g} s: give a task spec for these demonstrations (--task; "
                f"--quick runs take data/{QUICK_TASK})")
        try:
            check_change_time(change_time, self.play_duration)
        except ValueError as e:
            raise ConfigError(f"{where}: field 'play_duration': the demo's {e}") from None


def load_task(path: Path | str | None = None, quick: bool = False) -> TaskSpec:
    """The task spec of a YAML file; without one the default (data/task_mopping.yaml, or the quick runs' spec).

    :raises ConfigError: one line naming the file, the field and what is wrong
    """
    p = Path(path) if path is not None else default_path(QUICK_TASK if quick else DEFAULT_TASK)
    spec = load_yaml(p, TaskSpec)
    spec._source = str(p)
    return spec


@dataclass(frozen=True)
class Reference:
    """The demonstrations' figures a run is judged against, under one profile's window."""

    period: float  # s: mean stroke period, over every stroke
    interval: float  # s: mean start-to-start interval, over every pair of consecutive strokes
    length: float  # m: mean stroke length
    contacts: tuple[float, ...]  # each demonstration's share of stroke time with the pad down (those with strokes)
    first_strokes: tuple[float, ...]  # s: each demonstration's first stroke start
    source: str  # where the figures come from, in words
    fallback_contact: float | None = None  # the spec's fallback bound: set when the demonstrations were not read

    @classmethod
    def of(cls, runs: Sequence[StrokeMetrics], source: str) -> Reference:
        period, length = reference_strokes(runs)
        return cls(period, reference_interval(runs), length,
                   tuple(r.contact_share for r in runs if math.isfinite(r.contact_share)),
                   tuple(r.strokes[0].start for r in runs if r.strokes), source)

    @classmethod
    def fallback(cls, spec: TaskSpec, why: str) -> Reference:
        """The spec's fallback figures, labelled with why the demonstrations were not read."""
        f = spec.fallback
        interval = f.interval if f.interval is not None else float("nan")
        return cls(f.period, interval, f.length, (), tuple(f.first_stroke),
                   f"{why}; the task spec's fallback figures ({f.source})", fallback_contact=f.contact)

    @property
    def is_fallback(self) -> bool:
        return self.fallback_contact is not None

    @property
    def first_stroke_range(self) -> tuple[float, float]:
        """Earliest and latest first-stroke start of the demonstrations (s); NaN without one."""
        s = self.first_strokes
        return (min(s), max(s)) if s else (float("nan"), float("nan"))

    def contact_bound(self, rule: ContactRule) -> tuple[float, str]:
        """The bound on a run's contact share under `rule`, and how it came about in words."""
        if rule.share is not None:
            return rule.share, rule.text()
        q = float(rule.percentile or 0.0)
        if self.fallback_contact is not None:
            return self.fallback_contact, f"the task spec's fallback for the {ordinal(q)} percentile"
        if not self.contacts:
            return float("nan"), "no demonstration stroke to take a percentile of"
        return (float(np.percentile(np.asarray(self.contacts, dtype=np.float64), q)),
                f"{ordinal(q)} percentile of {len(self.contacts)} demonstrations")


def references(spec: TaskSpec, episodes: Sequence[Any], source: str) -> dict[str, Reference]:
    """Each profile's Reference from recorded demonstrations (each with time and the pad's extras)."""
    return {name: Reference.of(spec.demonstration_strokes(name, episodes), source) for name in PROFILES}


def fallback_references(spec: TaskSpec, why: str) -> dict[str, Reference]:
    """Each profile's Reference from the spec's fallback figures, labelled with why they stand in."""
    return {name: Reference.fallback(spec, why) for name in PROFILES}


PAD_SIGNALS = ("pad_force", "pad_x", "pad_y")


def file_references(spec: TaskSpec, paths: Sequence[Path], what: str) -> dict[str, Reference]:
    """Each profile's Reference from the demonstrations in recorded files: teleoperated episodes with the pad's
    signals, neither play runs nor recordings a policy led (DAgger's); the fallback, saying why, without one."""
    from kinova_bcil.errors import RecordingError
    from kinova_bcil.recording.reader import read_episodes

    strokes: dict[str, list[StrokeMetrics]] = {name: [] for name in PROFILES}
    n = 0
    for p in paths:
        try:
            eps = read_episodes(p)
        except RecordingError as e:
            return fallback_references(spec, f"the demonstrations cannot be read ({e})")
        for ep in eps:  # one file at a time: a file's episodes are let go before the next is read
            attrs = ep.attrs or {}
            if attrs.get("kind") == "play" or attrs.get("policy") or not all(k in ep.extras for k in PAD_SIGNALS):
                continue
            n += 1
            for name in PROFILES:
                strokes[name] += spec.demonstration_strokes(name, [ep])
    if n == 0:
        return fallback_references(spec, f"{what} hold no demonstration with the pad's signals")
    return {name: Reference.of(strokes[name], f"the {n} demonstrations of {what}") for name in PROFILES}


def training_references(spec: TaskSpec, files: Sequence[str], digest: str, checkpoint: Path) -> dict[str, Reference]:
    """Each profile's Reference from the demonstrations a model was trained on: its checkpoint's training files
    (as recorded, else by name beside the checkpoint's folder), only when their bytes are those it was trained on
    (its data fingerprint); the spec's fallback, saying why, when they cannot be had."""
    from kinova_bcil.learning.dataset import fingerprint

    if not files:
        return fallback_references(spec, f"{checkpoint} records no training files")
    found: list[Path] = []
    for f in files:
        near = [Path(f), checkpoint.parent / Path(f).name, checkpoint.parent.parent / Path(f).name]
        hit = next((c for c in near if c.is_file()), None)
        if hit is None:
            return fallback_references(spec, f"the model's training file {f} is not reachable")
        found.append(hit)
    from kinova_bcil.errors import LearningError

    try:
        same = not digest or fingerprint(found) == digest
    except LearningError as e:
        return fallback_references(spec, f"the model's training files cannot be read ({e})")
    if not same:
        return fallback_references(spec, f"the model's training files ({', '.join(map(str, found))}) are not the "
                                         "bytes it was trained on (another data fingerprint)")
    return file_references(spec, found, "the model's training files (" + ", ".join(map(str, found)) + ")")


@dataclass(frozen=True)
class Verdict:
    """A run (or a demonstration) judged under one profile of a spec."""

    profile: str
    strokes: StrokeMetrics
    excess_events: int
    misses: tuple[str, ...]
    contact_bound: float
    contact_rule: str  # how the bound came about
    reference: Reference

    @property
    def meets(self) -> bool:
        return not self.misses

    @property
    def first_stroke(self) -> float:
        """When the first stroke in the window starts (s); NaN without one."""
        return self.strokes.strokes[0].start if self.strokes.strokes else float("nan")

    def text(self) -> str:
        return "meets the condition" if self.meets else "misses: " + "; ".join(self.misses)

    def as_dict(self) -> dict[str, Any]:
        k = self.strokes
        return {"meets_condition": self.meets, "misses": list(self.misses), "strokes": k.count,
                "stroke_period_mean": k.period_mean, "stroke_interval_mean": k.interval_mean,
                "stroke_length_mean": k.length_mean, "stroke_contact_share": k.contact_share,
                "stroke_starts": [s.start for s in k.strokes], "first_stroke_start": self.first_stroke,
                "excess_events": self.excess_events, "contact_bound": self.contact_bound}


def judge(spec: TaskSpec, name: str, strokes: StrokeMetrics, excess_events: int, ref: Reference,
          ran: float | None = None, completed: bool = True) -> Verdict:
    """A run's strokes under a profile against the demonstrations' reference.

    :param ran: how long the run lasted (s); a run shorter than the profile's misses that too. None: not a play run
    :param completed: False when the run was stopped before the profile's end (it then misses the condition)
    """
    p = spec.profile(name)
    bound, how = ref.contact_bound(p.contact)
    cond = PlayCondition(p.min_strokes, p.tolerance.period, p.tolerance.length, bound, p.tolerance.interval)
    why = cond.failures(strokes, excess_events, (ref.period, ref.length), ref.interval)
    if not completed:
        why.append("stopped")
    elif ran is not None and ran < p.play_duration - 1e-6:
        why.append(f"a {ran:.1f} s run, not {p.play_duration:g} s")
    return Verdict(name, strokes, excess_events, tuple(why), bound, how, ref)


def judge_run(spec: TaskSpec, name: str, time: Arr, pad_force: Arr, pad_xy: Arr, completed: bool,
              ref: Reference) -> Verdict:
    """A play run's trace (whole-run signals: time s, the desk's normal force on the pad N, pad x, y m) under a
    profile: its first play_duration seconds are the run that profile judges, so a 74 s run's strict verdict is
    that of the 58 s run it began with."""
    t = np.asarray(time, dtype=np.float64)
    k, excess = spec.strokes_of(name, t, pad_force, pad_xy)
    dt = float(np.median(np.diff(t))) if t.size > 1 else 0.0
    end = float(t[-1]) + dt if t.size else 0.0  # s: how long the run lasted
    full = spec.profile(name).play_duration
    # a stop after the profile's own end is none of the run it judges
    stopped = not completed and end <= full + 0.5 * dt
    return judge(spec, name, k, excess, ref, ran=min(end, full), completed=not stopped)


def describe(spec: TaskSpec, name: str, ref: Reference) -> str:
    """A profile's pass mark in words, with the demonstrations' figures and the contact bound it gives."""
    p = spec.profile(name)
    tol = p.tolerance
    bound, how = ref.contact_bound(p.contact)
    what = [f"mean stroke period within {100 * tol.period:.0f}% of the demonstrations' ({ref.period:.2f} s)"]
    if tol.interval is not None and math.isfinite(ref.interval):
        what.append(f"the mean interval from one stroke's start to the next within {100 * tol.interval:.0f}% of "
                    f"theirs ({ref.interval:.2f} s)")
    elif tol.interval is not None:
        what.append("the interval not judged (the demonstrations make one stroke each)")
    what.append(f"the mean length within {100 * tol.length:.0f}% ({ref.length:.3f} m)")
    return (f"in a {p.play_duration:g} s run, at least {p.min_strokes} complete stroke(s) whose middle lies in "
            f"{p.stroke_window[0]:g}-{p.stroke_window[1]:g} s, " + ", ".join(what)
            + f", the pad on the desk for at least {100 * bound:.1f}% of stroke time ({how}), no excess-force event "
            f"(above {spec.safe_force:g} N)")
