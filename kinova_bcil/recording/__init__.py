"""HDF5 episode recording: the schema, the off-thread writer, the reader and the episode plot.

`plot_episode` is imported lazily so that recording (and the writer process) never pays for matplotlib.
"""

from __future__ import annotations

from typing import Any

from kinova_bcil.recording.reader import (
    ArmTrace,
    EpisodeData,
    EpisodeInfo,
    file_attrs,
    list_episodes,
    read_episode,
    read_episodes,
)
from kinova_bcil.recording.schema import FORMAT_NAME, FORMAT_VERSION
from kinova_bcil.recording.writer import EpisodeRecorder, RecordingFile, RecordingStats

__all__ = [
    "FORMAT_NAME",
    "FORMAT_VERSION",
    "ArmTrace",
    "EpisodeData",
    "EpisodeInfo",
    "EpisodeRecorder",
    "RecordingFile",
    "RecordingStats",
    "file_attrs",
    "list_episodes",
    "plot_episode",
    "read_episode",
    "read_episodes",
]


def __getattr__(name: str) -> Any:
    if name == "plot_episode":
        from kinova_bcil.recording.plot import plot_episode

        return plot_episode
    raise AttributeError(name)
