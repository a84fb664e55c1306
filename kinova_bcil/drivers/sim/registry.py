"""Process-wide registry of named simulated worlds, one `SimArm` per channel ("master", "slave", ...).

The python-can bus of the simulator opens its channel with `get_or_create`; tests and tasks `create` a world first
when they need a particular tool, mop length or desk.
"""

from __future__ import annotations

import threading

from kinova_bcil.drivers.sim.arm import SimArm
from kinova_bcil.drivers.sim.config import SimConfig

_lock = threading.Lock()
_worlds: dict[str, SimArm] = {}


def create(channel: str, cfg: SimConfig | None = None) -> SimArm:
    """A fresh world on `channel`, replacing any existing one."""
    arm = SimArm(cfg)
    with _lock:
        _worlds[channel] = arm
    return arm


def get(channel: str) -> SimArm | None:
    with _lock:
        return _worlds.get(channel)


def get_or_create(channel: str, cfg: SimConfig | None = None) -> SimArm:
    """The world on `channel`; a new one from `cfg` when there is none (cfg is ignored otherwise)."""
    with _lock:
        arm = _worlds.get(channel)
        if arm is None:
            arm = SimArm(cfg)
            _worlds[channel] = arm
        return arm


def release(channel: str) -> None:
    with _lock:
        _worlds.pop(channel, None)


def clear() -> None:
    with _lock:
        _worlds.clear()


def channels() -> list[str]:
    with _lock:
        return sorted(_worlds)
