"""Identification (`bcil identify`): the gravity base parameters over static poses, then each joint's inertia and
friction from an excitation run."""

from kinova_bcil.calibration.excitation import ExcitationPlan, ExcitationSpec, check_plan, plan_all, plan_joint
from kinova_bcil.calibration.gravity_base import GravityFitError, StaticGravityFit, fit_static
from kinova_bcil.calibration.identify import IdentificationError, JointFit, identify_joint
from kinova_bcil.calibration.poses import PosePlan, PoseSpec, plan_poses
from kinova_bcil.calibration.session import (
    ExcitationCycle,
    Recording,
    SessionResult,
    StaticReadings,
    identify_gravity,
    identify_run,
    run_excitation,
    to_calibration,
)

__all__ = [
    "ExcitationCycle",
    "ExcitationPlan",
    "ExcitationSpec",
    "GravityFitError",
    "IdentificationError",
    "JointFit",
    "PosePlan",
    "PoseSpec",
    "Recording",
    "SessionResult",
    "StaticGravityFit",
    "StaticReadings",
    "check_plan",
    "fit_static",
    "identify_gravity",
    "identify_joint",
    "identify_run",
    "plan_all",
    "plan_joint",
    "plan_poses",
    "run_excitation",
    "to_calibration",
]
