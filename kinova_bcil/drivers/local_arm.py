"""The arm a transport setting names, in this process: KinovaGen2 over a python-can bus (kinova-sim, kinova-usb, any
CAN interface), or the high-level API face for interface "kinova-api".

Both the run's arms (`drivers.arms.make_arms`) and an SDK arm's own process (`kinova_sdk.pair`) build their arms
here, so the two sit above this module and neither needs the other's.
"""

from __future__ import annotations

from kinova_bcil.config import ArmConfig, LoopConfig, TransportConfig
from kinova_bcil.drivers.kinova_gen2 import GravityModel, KinovaGen2
from kinova_bcil.drivers.kinova_sdk.api_arm import INTERFACE as API_INTERFACE
from kinova_bcil.drivers.kinova_sdk.api_arm import KinovaApiArm

LocalArm = KinovaGen2 | KinovaApiArm
# Transport kwargs that say where an arm runs (drivers.arms' doc), not how to open it: no driver is given them.
PROCESS_KEYS = ("own_process", "process_init")


def without_process_keys(transport: TransportConfig) -> TransportConfig:
    """`transport` without the kwargs of PROCESS_KEYS (the same object when it has none)."""
    kw = {k: v for k, v in transport.kwargs.items() if k not in PROCESS_KEYS}
    return transport if kw == transport.kwargs else transport.model_copy(update={"kwargs": kw})


def make_arm(transport: TransportConfig, arm: ArmConfig | None = None, loop: LoopConfig | None = None,
             gravity: GravityModel | None = None) -> LocalArm:
    """A not yet connected arm for `transport`, in this process.

    :param transport: interface "kinova-api" (channel: the arm's serial) or any python-can interface
    :param gravity: the host's gravity model (theta rad -> Nm); None: KinovaGen2 takes the bare arm's, the API face
        the base's gravity-free torque
    :returns: KinovaApiArm or KinovaGen2, both with connect, enable, read, command, stop, close
    """
    transport = without_process_keys(transport)
    if transport.interface == API_INTERFACE:
        return KinovaApiArm(transport, arm, loop, gravity=gravity)
    return KinovaGen2(transport, arm, loop, gravity=gravity)
