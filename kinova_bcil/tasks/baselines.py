"""The paper's conventional imitation learning baseline: what a position-only leader-follower dataset can teach.

Such a dataset holds the follower's (slave's) responses and nothing of the leader's forces, so the network learns
the slave's own next response from its present one: the same LSTM, trained the same way, on episodes whose target
arm is the slave itself. In play its prediction is the slave's reference in position form: the same slave
controller, with the force channel dropped (`play_run(..., force_channel=False)`).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

from kinova_bcil.learning.dataset import ArmTraceLike, EpisodeLike


@dataclass(frozen=True)
class SlaveOnly:
    """An episode seen as a position-only dataset: its slave response is both the input and the target."""

    episode: Any

    @property
    def name(self) -> str:
        return str(self.episode.name)

    @property
    def time(self) -> Any:
        return self.episode.time

    @property
    def master(self) -> ArmTraceLike:
        return self.episode.slave

    @property
    def slave(self) -> ArmTraceLike:
        return self.episode.slave

    @property
    def attrs(self) -> dict[str, Any]:
        return dict(getattr(self.episode, "attrs", None) or {})


def slave_only(episodes: Sequence[EpisodeLike]) -> list[EpisodeLike]:
    """The episodes as conventional imitation learning sees them (the slave's responses alone)."""
    return [SlaveOnly(ep) for ep in episodes]
