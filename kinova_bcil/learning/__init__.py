"""The training phase (Sec. III-B) and the network side of the autonomous phase (Sec. III-C).

Arrays in, arrays out: `dataset.load_episodes` is the only function here that reads a data file.
"""

from kinova_bcil.learning.dataset import (
    EpisodeLike,
    WindowSet,
    load_episodes,
    make_windows,
    phase_series,
    prepare,
    split_episodes,
)
from kinova_bcil.learning.model import BcilLSTM
from kinova_bcil.learning.normalize import MinMaxNormalizer
from kinova_bcil.learning.policy import Policy
from kinova_bcil.learning.trainer import SCHEMA, SCHEMA_VERSION, Checkpoint, load_checkpoint, train

__all__ = [
    "SCHEMA",
    "SCHEMA_VERSION",
    "BcilLSTM",
    "Checkpoint",
    "EpisodeLike",
    "MinMaxNormalizer",
    "Policy",
    "WindowSet",
    "load_checkpoint",
    "load_episodes",
    "make_windows",
    "phase_series",
    "prepare",
    "split_episodes",
    "train",
]
