"""kinova-bcil as a Python library: the few names a script needs, each the same object the `bcil` commands use.

    import kinova_bcil as kb

    with kb.Rig.simulated(mop_length=0.48) as rig:        # the mopping world; Rig.real(...) for real arms
        rig.record("demos.h5", duration=30.0)             # one teleoperated demonstration, appended
    episodes = kb.load_episodes(["demos.h5"])             # the HDF5 episodes `bcil record` wrote, checked
    kb.train(episodes, "model/", train_cfg=kb.TrainConfig(max_epochs=50))
    policy = kb.Policy.load("model/")                      # best.pt of a training folder
    theta_m, dtheta_m, tau_m = policy.step(theta_s, dtheta_s, tau_s)  # one network period, SI units
    with kb.Rig.simulated(mop_length=0.48, with_master=False) as rig:
        report = rig.play(policy, duration=74.0)           # the slave alone; report.metrics, report.trace

Every name is imported on first use (module `__getattr__`), so `import kinova_bcil` -- which every submodule's
import runs first, the episode writer's process included -- loads neither torch nor MuJoCo.
"""

from __future__ import annotations

import importlib
import os
from typing import TYPE_CHECKING, Any

# OpenMP threads that spin at barriers slow training 5-30x while any other process holds a core (measured:
# docs/performance.md, training beside a busy core); set before torch loads OpenMP. A user's own setting wins.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

if TYPE_CHECKING:  # what the lazy names are, for type checkers and editors; nothing is imported at run time
    from kinova_bcil.config import (
        CalibrationConfig,
        DataConfig,
        ModelConfig,
        TrainConfig,
        load_yaml,
        paper_calibration,
        save_yaml,
    )
    from kinova_bcil.learning.dataset import load_episodes
    from kinova_bcil.learning.policy import Policy
    from kinova_bcil.learning.trainer import train
    from kinova_bcil.recording.reader import list_episodes, read_episode, read_episodes
    from kinova_bcil.tasks.operator import OperatorConfig
    from kinova_bcil.tasks.rig import Rig
    from kinova_bcil.tasks.session import ControlSetup

# name -> the module it lives in
_LAZY: dict[str, str] = {
    # recording: the episodes of an HDF5 file, as written (list_episodes: their attributes only)
    "list_episodes": "kinova_bcil.recording.reader",
    "read_episode": "kinova_bcil.recording.reader",
    "read_episodes": "kinova_bcil.recording.reader",
    # learning: episodes of many files checked for training, the trainer, the trained network as a controller
    "load_episodes": "kinova_bcil.learning.dataset",
    "train": "kinova_bcil.learning.trainer",
    "Policy": "kinova_bcil.learning.policy",
    # runs: the arms with their world and gravity models (teleop, record, play); gains, calibration, loop and arm
    # limits of a run (ControlSetup.demo: the paper's)
    "Rig": "kinova_bcil.tasks.rig",
    "OperatorConfig": "kinova_bcil.tasks.operator",  # the simulated operator of Rig.simulated
    "ControlSetup": "kinova_bcil.tasks.session",
    # configs: YAML files in and out, the trainer's three parts and the calibration
    "load_yaml": "kinova_bcil.config",
    "save_yaml": "kinova_bcil.config",
    "ModelConfig": "kinova_bcil.config",
    "DataConfig": "kinova_bcil.config",
    "TrainConfig": "kinova_bcil.config",
    "CalibrationConfig": "kinova_bcil.config",
    "paper_calibration": "kinova_bcil.config",
}

__all__ = [  # noqa: RUF022 -- grouped as in _LAZY, not sorted
    "__version__",
    "list_episodes",
    "read_episode",
    "read_episodes",
    "load_episodes",
    "train",
    "Policy",
    "Rig",
    "OperatorConfig",
    "ControlSetup",
    "load_yaml",
    "save_yaml",
    "ModelConfig",
    "DataConfig",
    "TrainConfig",
    "CalibrationConfig",
    "paper_calibration",
]

__version__: str


def _version() -> str:
    from importlib import metadata

    try:
        return metadata.version("kinova-bcil")
    except metadata.PackageNotFoundError:  # a source tree on sys.path, not installed: still a PEP 440 version
        return "0+unknown"


def __getattr__(name: str) -> Any:
    if name == "__version__":
        value: Any = _version()
    elif name in _LAZY:
        value = getattr(importlib.import_module(_LAZY[name]), name)
    else:
        raise AttributeError(f"module 'kinova_bcil' has no attribute {name!r}")
    globals()[name] = value  # once: the next access is a plain module attribute
    return value


def __dir__() -> list[str]:
    return sorted({*globals(), *__all__})
