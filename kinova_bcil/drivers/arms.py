"""The arm a transport setting names: KinovaGen2 over a python-can bus (kinova-sim, kinova-usb, any CAN
interface), or the high-level API face for interface "kinova-api". Above drivers/ only this choice is made, by name."""

from __future__ import annotations

from kinova_bcil.config import ArmConfig, LoopConfig, TransportConfig
from kinova_bcil.drivers.kinova_gen2 import KinovaGen2
from kinova_bcil.drivers.kinova_sdk.api_arm import INTERFACE as API_INTERFACE
from kinova_bcil.drivers.kinova_sdk.api_arm import KinovaApiArm

Arm = KinovaGen2 | KinovaApiArm


def make_arm(transport: TransportConfig, arm: ArmConfig | None = None, loop: LoopConfig | None = None) -> Arm:
    """A not yet connected arm for `transport`.

    :param transport: interface "kinova-api" (channel: the arm's serial) or any python-can interface
    :returns: KinovaApiArm or KinovaGen2, both with connect, enable, read, command, stop, close
    """
    if transport.interface == API_INTERFACE:
        return KinovaApiArm(transport, arm, loop)
    return KinovaGen2(transport, arm, loop)
