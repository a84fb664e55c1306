"""click parameter types of the CLI: a value that cannot be used is refused while the command line is parsed, with
click's one-line usage error naming the option (exit status 2), before anything is loaded or moves."""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import click

# the interfaces the project itself provides: known without asking python-can (whose import is slow)
OWN_INTERFACES = ("kinova-sim", "kinova-usb", "kinova-api")


class Interface(click.ParamType):
    """An arm's transport: kinova-sim, kinova-usb, kinova-api, or a python-can interface installed here."""

    name = "interface"

    def convert(self, value: Any, param: click.Parameter | None, ctx: click.Context | None) -> str:
        text = str(value)
        if text in OWN_INTERFACES:
            return text
        from kinova_bcil.drivers.transport import available_interfaces

        known = available_interfaces()
        if text not in known:
            # the words drivers.transport.Transport says it in, which a run reached it with before this type
            self.fail(f"unknown CAN interface {text!r}; available: {', '.join(known)}, and kinova-api (a Gen2's "
                      "base)", param, ctx)
        return text


class Span(click.ParamType):
    """A number A (the span A..A, unless `single` is off) or LO:HI, as a (lo, hi) pair of floats, each finite and
    within its bounds; with `off`, a single 0 means none at all (None).

    :param what: what to give, said after the value refused (e.g. "a gap in metres (0-0.1), or LO:HI")
    :param bounds: (lo, hi) inclusive for both numbers, or one pair per number
    :param ordered: LO <= HI required
    """

    name = "range"

    def __init__(self, what: str, bounds: Sequence[tuple[float, float]], ordered: bool = True, single: bool = True,
                 off: bool = False, metavar: str = "LO:HI") -> None:
        self.what = what
        self.bounds = list(bounds) * (2 if len(bounds) == 1 else 1)
        self.ordered, self.single, self.off, self.metavar = ordered, single, off, metavar

    def get_metavar(self, param: click.Parameter, ctx: click.Context | None = None) -> str:
        return self.metavar

    def convert(self, value: Any, param: click.Parameter | None, ctx: click.Context | None
                ) -> tuple[float, float] | None:
        if value is None or isinstance(value, tuple):  # already converted (a default given as the pair)
            return value
        text = str(value).strip()
        try:
            parts = [float(x) for x in text.split(":")]
        except ValueError:
            parts = []
        if self.off and len(parts) == 1 and parts[0] == 0.0:
            return None
        if self.single and len(parts) == 1:
            parts *= 2
        ok = (len(parts) == 2 and all(math.isfinite(x) and lo <= x <= hi
                                      for x, (lo, hi) in zip(parts, self.bounds, strict=True))
              and (not self.ordered or parts[0] <= parts[1]))
        if not ok:
            self.fail(f"{text!r}: give {self.what}", param, ctx)
        return parts[0], parts[1]


class Sweep(click.ParamType):
    """LO:HI:STEP (m): the lengths from LO to HI in STEP steps, both ends included, at most 1000."""

    name = "sweep"

    def get_metavar(self, param: click.Parameter, ctx: click.Context | None = None) -> str:
        return "LO:HI:STEP"

    def convert(self, value: Any, param: click.Parameter | None, ctx: click.Context | None) -> list[float]:
        if isinstance(value, list):
            return value
        text = str(value)
        try:
            lo, hi, step = (float(x) for x in text.split(":"))
        except ValueError:
            self.fail(f"{text!r}: give LO:HI:STEP in metres, e.g. 0.44:0.58:0.01", param, ctx)
        if not (0 < lo <= hi and step > 0) or (hi - lo) / step > 1000:
            self.fail(f"{text!r}: need 0 < LO <= HI and 0 < STEP, at most 1000 lengths", param, ctx)
        n = round((hi - lo) / step)
        return [round(lo + i * step, 6) for i in range(n + 1)]

    @staticmethod
    def text(lengths: Sequence[float]) -> str:
        """Evenly spaced `lengths` as the LO:HI:STEP that gives them (for a help text)."""
        step = round(lengths[1] - lengths[0], 6) if len(lengths) > 1 else 0.0
        return f"{lengths[0]:g}:{lengths[-1]:g}:{step:g}"
