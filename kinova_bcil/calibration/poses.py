"""The static poses of gravity identification, the bounded motion through them, and its check before the arm moves.

Poses are drawn at random within `reach` of the start pose on joints 1..5 (joint 0 turns about the vertical axis,
so gravity does not depend on it and it stays still), inside the joint limits less the margin, and kept only if the
hand and the tool's tip stay no lower than they start less `drop`: on a real arm the start pose is the one the
user checked is clear, and going up from it cannot meet a desk. The poses are visited in nearest-neighbour order
along straight joint-space lines with quintic timing (speed and acceleration zero at each pose), each move slow
enough that no joint passes `speed_fraction` of its limit, then held `settle` s and read for `hold` s; the plan
ends back at the start.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt
from pydantic import Field

from kinova_bcil.config import ArmConfig, Model
from kinova_bcil.drivers.model import link_frames, link_placement
from kinova_bcil.errors import SafetyError
from kinova_bcil.types import N_JOINTS

Array = npt.NDArray[np.float64]
QUINTIC_PEAK = 1.875  # peak speed of a quintic move over its mean speed (1)


class PoseSpec(Model):
    """How the static poses are chosen and visited; recorded in the calibration file."""

    poses: int = Field(16, ge=4, le=400, description="static poses read (1)")
    reach: float = Field(0.8, gt=0, le=1.5, description="largest turn of any joint from the start pose (rad)")
    drop: float = Field(0.0, ge=0, le=0.2, description="how far the hand may go below its start height (m)")
    tool_length: float = Field(0.0, ge=0, le=1.0, description="tool tip's distance along the approach axis (m)")
    speed_fraction: float = Field(0.5, gt=0, le=0.9, description="peak move speed as a fraction of the limit (1)")
    min_move: float = Field(0.8, gt=0, le=30, description="shortest move between two poses (s)")
    settle: float = Field(0.6, ge=0, le=30, description="wait at each pose before reading (s)")
    hold: float = Field(0.5, gt=0, le=30, description="time each pose's torque is averaged over (s)")
    feedback_gain: float = Field(2.0, ge=0, le=20, description="pull toward the planned angle (1/s)")
    feedback_fraction: float = Field(0.05, ge=0, le=0.5, description="largest pull, fraction of the limit (1)")
    seed: int = Field(0, description="seed of the random poses (1)")


@dataclass(slots=True)
class PosePlan:
    """The planned joint-space path, sampled at the control period, and where each pose is read."""

    targets: Array  # (n, 6) rad, the poses in the order visited
    theta: Array  # (N, 6) planned angles (rad)
    dtheta: Array  # (N, 6) planned velocity, the command (rad/s)
    windows: list[tuple[int, int]]  # per pose, the samples [start, end) whose readings are averaged
    spec: PoseSpec

    @property
    def n(self) -> int:
        return len(self.dtheta)


def hand_points(theta: npt.ArrayLike, tool_length: float) -> Array:
    """The grasp point and the tool's tip (n, 2, 3) (m, base frame) at each pose of `theta` (n, 6)."""
    p, R = link_frames(theta)
    c = link_placement(5)
    grasp = p[:, 5] + R[:, 5] @ c[:3, 3]
    tip = grasp + tool_length * (R[:, 5] @ c[:3, 2])
    return np.stack([grasp, tip], axis=1)


def _quintic(n: int) -> tuple[Array, Array]:
    """s and ds/du of the quintic 0 -> 1 at n samples u in (0, 1] (speed and acceleration zero at both ends)."""
    u = np.arange(1, n + 1) / n
    return 10 * u**3 - 15 * u**4 + 6 * u**5, 30 * u**2 - 60 * u**3 + 30 * u**4


def plan_poses(theta0: npt.ArrayLike, arm: ArmConfig, spec: PoseSpec, period: float) -> PosePlan:
    """The poses and the path through them from `theta0` (rad), sampled every `period` s.

    :raises SafetyError: the start lies outside the limits, or too few poses keep the hand above its start
    """
    th0 = np.asarray(theta0, dtype=np.float64).copy()
    lower = arm.arr("joint_lower") + arm.joint_margin
    upper = arm.arr("joint_upper") - arm.joint_margin
    for j in range(N_JOINTS):
        if not lower[j] <= th0[j] <= upper[j]:
            raise SafetyError(f"gravity poses refused before moving: joint {j}'s start angle {th0[j]:.3f} rad lies "
                              f"outside [{lower[j]:.3f}, {upper[j]:.3f}] rad (limits less the margin)")
    lo = np.maximum(th0 - spec.reach, lower)
    hi = np.minimum(th0 + spec.reach, upper)
    lo[0] = hi[0] = th0[0]
    z0 = float(hand_points(th0[None], spec.tool_length)[0, :, 2].min())
    rng = np.random.default_rng(spec.seed)
    kept: list[Array] = []
    for _ in range(50):  # batches of candidates; a start pose low over a desk leaves few
        cand = rng.uniform(lo, hi, (8 * spec.poses, N_JOINTS))
        ok = hand_points(cand, spec.tool_length)[:, :, 2].min(axis=1) >= z0 - spec.drop
        kept.extend(cand[ok])
        if len(kept) >= spec.poses:
            break
    if len(kept) < spec.poses:
        raise SafetyError(f"gravity poses refused before moving: only {len(kept)} of {spec.poses} poses within "
                          f"{spec.reach:g} rad keep the hand above its start; start from a higher pose")
    floor = z0 - spec.drop

    def clear(a: Array, b: Array) -> bool:
        # a straight joint line between two poses that keep the hand up may still dip: check along it
        u = np.linspace(0.0, 1.0, 21)[:, None]
        return bool(hand_points(a + u * (b - a), spec.tool_length)[:, :, 2].min() >= floor)

    pool = list(kept)
    order: list[Array] = []
    here = th0
    while len(order) < spec.poses:  # nearest neighbour (by the longest joint move) among those reached clear
        ranked = sorted(range(len(pool)), key=lambda k: float(np.max(np.abs(pool[k] - here))))
        nxt = next((k for k in ranked[:50] if clear(here, pool[k])
                    and (len(order) < spec.poses - 1 or clear(pool[k], th0))), None)
        if nxt is None:
            raise SafetyError(f"gravity poses refused before moving: after {len(order)} poses no move keeps the "
                              "hand above its start; lower --reach or start from a higher pose")
        here = pool.pop(nxt)
        order.append(here)
    targets = np.asarray(order)
    vmax = spec.speed_fraction * arm.arr("velocity_limit")
    thetas: list[Array] = [th0[None]]
    dthetas: list[Array] = [np.zeros((1, N_JOINTS))]
    windows: list[tuple[int, int]] = []
    count = 1
    here = th0
    n_settle, n_hold = round(spec.settle / period), max(1, round(spec.hold / period))
    for goal in [*targets, th0]:
        d = goal - here
        T = max(spec.min_move, float(np.max(QUINTIC_PEAK * np.abs(d) / vmax)))
        n = max(2, math.ceil(T / period))  # rounded up: the peak speed stays within the bound
        s, ds = _quintic(n)
        thetas.append(here + np.outer(s, d))
        dthetas.append(np.outer(ds, d) / (n * period))
        count += n
        if len(windows) < len(targets):
            thetas.append(np.repeat(goal[None], n_settle + n_hold, axis=0))
            dthetas.append(np.zeros((n_settle + n_hold, N_JOINTS)))
            windows.append((count + n_settle, count + n_settle + n_hold))
            count += n_settle + n_hold
        here = goal
    return PosePlan(targets, np.concatenate(thetas), np.concatenate(dthetas), windows, spec)
