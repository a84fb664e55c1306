"""Identification of each joint's inertia, friction and gravity from an excitation run (`bcil identify`)."""

from kinova_bcil.calibration.excitation import ExcitationPlan, ExcitationSpec, check_plan, plan_all, plan_joint
from kinova_bcil.calibration.identify import IdentificationError, JointFit, identify_joint
from kinova_bcil.calibration.session import (
    ExcitationCycle,
    Recording,
    SessionResult,
    identify_run,
    run_excitation,
    to_calibration,
)

__all__ = [
    "ExcitationCycle",
    "ExcitationPlan",
    "ExcitationSpec",
    "IdentificationError",
    "JointFit",
    "Recording",
    "SessionResult",
    "check_plan",
    "identify_joint",
    "identify_run",
    "plan_all",
    "plan_joint",
    "run_excitation",
    "to_calibration",
]
