"""The demo's recipes: how many epochs each training of the paper's network runs, and what selection chooses from.

The network, its inputs, its 20 ms step and its augmentation are the paper's in every recipe; what a recipe sets is
how the demo spends training epochs, the lever on a CPU without bf16 (docs/demo.md, recipes). `paper` trains every
network anew for the full 24 epochs; `standard` halves the first training and runs two DAgger rounds, each warm-started
from the policy that led it; `lean` is the smallest that keeps the three methods.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from kinova_bcil.errors import ConfigError
from kinova_bcil.tasks.demo.config import DemoConfig


@dataclass(frozen=True)
class Recipe:
    """One way to spend the demo's training: epochs of each training and the epochs selection chooses from."""

    name: str
    epochs: int  # the first training's epochs (the cosine schedule spans them)
    select_epochs: tuple[int, ...]
    il_epochs: int
    dagger_warm_epochs: int | None  # None: the DAgger round trains anew for `epochs`
    dagger_select_epochs: tuple[int, ...] | None  # None: select_epochs
    summary: str
    dagger_rounds: int = 1

    def apply(self, cfg: DemoConfig) -> DemoConfig:
        """cfg with this recipe's epochs (validated again: model_copy would take any value unchecked)."""
        data: dict[str, Any] = cfg.model_dump()
        data["train"]["max_epochs"] = self.epochs
        data.update(select_epochs=list(self.select_epochs), il_epochs=self.il_epochs,
                    dagger_warm_epochs=self.dagger_warm_epochs, recipe=self.name, dagger_rounds=self.dagger_rounds,
                    dagger_select_epochs=None if self.dagger_select_epochs is None
                    else list(self.dagger_select_epochs))
        return DemoConfig.model_validate(data)


RECIPES: dict[str, Recipe] = {r.name: r for r in (
    Recipe("lean", 8, (6, 7, 8), 8, 3, (2, 3), "8 epochs, DAgger warm-started for 3, conventional IL 8"),
    # two rounds: the second lifted selection from 2 to 4 of 6 runs meeting and the 480 mm strokes from 0.145 to
    # 0.169 m (docs/findings.md, a second warm-started round)
    Recipe("standard", 12, (10, 11, 12), 12, 4, (3, 4),
           "12 epochs, two DAgger rounds each warm-started for 4, conventional IL 12", dagger_rounds=2),
    Recipe("paper", 24, (20, 21, 22, 23, 24), 24, None, None,
           "24 epochs for each network, DAgger trained anew on all recordings"),
)}
ORDER = ("lean", "standard", "paper")  # smallest first: --budget takes the last that fits
DEFAULT = "standard"  # what `bcil demo` and `bcil evaluate` run without --recipe


def default_demo() -> DemoConfig:
    """The demo's sizes without --recipe: the paper's experiment at the default recipe's epochs."""
    return RECIPES[DEFAULT].apply(DemoConfig())


def recipe(name: str) -> Recipe:
    """The recipe called `name`.

    :raises ConfigError: no such recipe"""
    try:
        return RECIPES[name]
    except KeyError:
        raise ConfigError(f"no demo recipe {name!r}: choose one of {', '.join(ORDER)}") from None
