"""The arms of a run, each as its transport setting names it (`make_arm`: KinovaGen2 over a python-can bus, or the
high-level API face for interface "kinova-api"). Above drivers/ only this choice is made, by name.

Kinova's SDK holds one active device per process, so when a run has more than one arm reached through the SDK,
each of those runs in a process of its own (`kinova_sdk.pair.RemoteArm`). A transport's kwargs may say
`own_process: false` (keep it in this process: the arms then take turns as the SDK's active device, which the fake
SDK allows and the real one is not known to) and `process_init: (function, args)` (run first in the child).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

from kinova_bcil.config import ArmConfig, LoopConfig, TransportConfig
from kinova_bcil.drivers.kinova_gen2 import GravityModel
from kinova_bcil.drivers.kinova_sdk.api_arm import INTERFACE as API_INTERFACE
from kinova_bcil.drivers.kinova_sdk.pair import RemoteArm
from kinova_bcil.drivers.local_arm import LocalArm, make_arm, without_process_keys
from kinova_bcil.errors import ConfigError

__all__ = ["SDK_INTERFACES", "Arm", "make_arm", "make_arms"]

Arm = LocalArm | RemoteArm
SDK_INTERFACES = frozenset({"kinova-usb", API_INTERFACE})


def make_arms(transports: Sequence[TransportConfig], arm: ArmConfig | None, loop: LoopConfig | None,
              mode: str = "velocity", gravity: Mapping[str, GravityModel] | None = None) -> list[Arm]:
    """One arm per transport; with two or more SDK arms, each of those in its own process (connected and enabled
    there, in `mode`), the others as make_arm's, not yet connected.

    :param gravity: the host's gravity model of each arm by channel (make_arm's `gravity`); None: each arm's the
        bare arm's. A mapping must name every transport's channel: an arm held with the wrong model would read its
        tool's weight as a force.

    :raises ConfigError: `gravity` names no model for a transport's channel (nothing is opened)
    :raises TransportError: an arm process could not open its arm (the ones already started are closed)
    """
    sdk = [t for t in transports if t.interface in SDK_INTERFACES and t.kwargs.get("own_process", True)]
    g = _models(transports, gravity)
    out: list[Arm] = []
    try:
        for t in transports:
            if len(sdk) > 1 and any(t is s for s in sdk):
                init = t.kwargs.get("process_init")
                out.append(RemoteArm(without_process_keys(t), arm, loop, mode, init=init, gravity=g[t.channel]))
            else:
                out.append(make_arm(t, arm, loop, g[t.channel]))
    except BaseException:
        for a in out:
            a.close()
        raise
    return out


def _models(transports: Sequence[TransportConfig],
            gravity: Mapping[str, GravityModel] | None) -> dict[str, GravityModel | None]:
    """Each transport's gravity model by channel (None: the bare arm's, when no mapping is given at all)."""
    if gravity is None:
        return {t.channel: None for t in transports}
    missing = [t.channel for t in transports if t.channel not in gravity]
    if missing:
        have = ", ".join(f"'{c}'" for c in sorted(gravity)) or "none"
        raise ConfigError(f"no gravity model for the arm on channel(s) {', '.join(repr(c) for c in missing)} "
                          f"(models for: {have}); build the run from one Rig, whose models follow its transports")
    return {t.channel: gravity[t.channel] for t in transports}
