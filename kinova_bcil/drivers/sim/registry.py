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
_claims: dict[str, object] = {}  # channel -> the bus connected to it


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


def claim(channel: str, owner: object) -> None:
    """Mark `channel` as connected by `owner`; ValueError when another connection holds it (one arm, one host)."""
    with _lock:
        held = _claims.get(channel)
        if held is not None and held is not owner:
            raise ValueError(f"simulated arm '{channel}' is already connected; one connection per arm")
        _claims[channel] = owner


def unclaim(channel: str, owner: object) -> None:
    """End `owner`'s connection to `channel` (no-op if it does not hold it)."""
    with _lock:
        if _claims.get(channel) is owner:
            del _claims[channel]


def release(channel: str) -> None:
    with _lock:
        _worlds.pop(channel, None)


def clear() -> None:
    with _lock:
        _worlds.clear()
        _claims.clear()


def channels() -> list[str]:
    with _lock:
        return sorted(_worlds)
