"""Pure control maths, vectorised over the joints: no I/O, no drivers. See docs/control.md."""

from kinova_bcil.control.admittance import Admittance
from kinova_bcil.control.bilateral import (
    BilateralController,
    BilateralOutput,
    Responses,
    SlaveOutput,
    VelocitySource,
    four_channel,
)
from kinova_bcil.control.dob import DisturbanceObserver
from kinova_bcil.control.filters import LowPass, PseudoDerivative, pole
from kinova_bcil.control.modes import (
    Mode,
    OutputStage,
    PositionOutput,
    TorqueOutput,
    VelocityOutput,
    make_output,
)

__all__ = [
    "Admittance",
    "BilateralController",
    "BilateralOutput",
    "DisturbanceObserver",
    "LowPass",
    "Mode",
    "OutputStage",
    "PositionOutput",
    "PseudoDerivative",
    "Responses",
    "SlaveOutput",
    "TorqueOutput",
    "VelocityOutput",
    "VelocitySource",
    "four_channel",
    "make_output",
    "pole",
]
