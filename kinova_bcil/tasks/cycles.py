"""The control cycles the runner drives: teleoperation (master + slave) and autonomous play (network + slave).

Each turns arm states into commands through the same BilateralController, so the slave's controller in play is
exactly the one of the demonstrations (the paper's point, eq. (8)). What a cycle records as a response is what the
law used: theta, the (pseudo-differentiated) dtheta and the gravity-free tau.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from kinova_bcil.control.bilateral import BilateralController, BilateralOutput, Responses, SlaveOutput
from kinova_bcil.runtime.clock import Tick
from kinova_bcil.types import ArmSample, ArmState, CycleSample, Vec6

ExtrasFn = Callable[[], dict[str, float]]


def _arm_sample(res: Responses, state: ArmState, cmd: Vec6, tau_ref: Vec6) -> ArmSample:
    return ArmSample(ArmState(res.theta, res.dtheta, res.tau, state.tau_raw, state.stamp), cmd, tau_ref)


class TeleopCycle:
    """Four-channel bilateral teleoperation; arms are (master, slave)."""

    def __init__(self, controller: BilateralController, extras: ExtrasFn | None = None) -> None:
        self.controller = controller
        self.extras = extras
        self.last: BilateralOutput | None = None

    def reset(self, states: Sequence[ArmState]) -> None:
        m, s = states
        self.controller.reset(m.theta, m.dtheta, s.theta, s.dtheta)

    def compute(self, tick: Tick, states: Sequence[ArmState]) -> list[Vec6]:
        m, s = states
        out = self.controller.step(m.theta, m.dtheta, m.tau, s.theta, s.dtheta, s.tau)
        self.last = out
        return [out.cmd_m, out.cmd_s]

    def sample(self, tick: Tick, states: Sequence[ArmState], sent: Sequence[Vec6]) -> CycleSample:
        m, s = states
        out = self.last
        if out is None:  # a held cycle before the first compute: report the raw states
            z = np.zeros(6)
            res_m, res_s = Responses(m.theta, m.dtheta, m.tau), Responses(s.theta, s.dtheta, s.tau)
            tr_m = tr_s = z
        else:
            res_m, res_s, tr_m, tr_s = out.res_m, out.res_s, out.tau_ref_m, out.tau_ref_s
        return CycleSample(
            tick.k,
            tick.t,
            _arm_sample(res_m, m, sent[0], tr_m),
            _arm_sample(res_s, s, sent[1], tr_s),
            self.extras() if self.extras else {},
        )


class Predictor(Protocol):
    """What play needs of a policy: reset(), and step(theta_s, dtheta_s, tau_s) -> master response 20 ms ahead."""

    def reset(self) -> None: ...

    def step(self, theta_s: Vec6, dtheta_s: Vec6, tau_s: Vec6) -> tuple[Vec6, Vec6, Vec6]: ...


class PredictionTrack:
    """The master's response as a predictor gives it, on the control grid: what play and shared control feed the law.

    Every network period (`decimation` control periods) the predictor steps on the slave's response; the 1 ms
    controller interpolates linearly between the prediction for the current network step (made one period ago) and
    the prediction for the next one (made now). The two are predictions of the master's response at those two
    instants, so the interpolation is the predicted trajectory on the 1 ms grid with no added delay; holding would
    add a 10 ms mean lag and a 20 ms staircase in theta_m_hat that the Kd term would turn into torque spikes.

    The prediction is checked before use: outside the arm's joint range, twice its speed limit or twice its torque
    limit, it is refused (SafetyError, the runner stops the arm); within those it is clamped to the limits.
    `replay` (theta, dtheta, tau arrays at the control period) replaces the predictor by a recorded master
    response, one network period ahead, as a prediction would be.
    """

    def __init__(
        self,
        decimation: int,
        predictor: Predictor | None = None,
        replay: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None,
        limits: tuple[Vec6, Vec6, Vec6, Vec6] | None = None,
    ) -> None:
        if (predictor is None) == (replay is None):
            raise ValueError("give exactly one of predictor or replay")
        self.decimation = decimation
        self.predictor = predictor
        self.replay = replay
        self.limits = limits  # (lower, upper, velocity limit, torque limit)
        self._prepare = getattr(predictor, "prepare_next", None) if getattr(predictor, "deferred", False) else None
        self.refused = 0
        self._prev: tuple[Vec6, Vec6, Vec6] | None = None
        self._cur: tuple[Vec6, Vec6, Vec6] | None = None
        self._res_dtheta = np.zeros(6)

    def reset(self, dtheta_s: Vec6) -> None:
        """Start a run from the slave's state: its velocity (rad/s) stands in for the law's first response."""
        self._prev = self._cur = None
        self._res_dtheta = np.array(dtheta_s, dtype=np.float64)
        if self.predictor is not None:
            self.predictor.reset()

    def responded(self, res_s: Responses) -> None:
        """The slave law's responses this cycle: its pseudo-differentiated velocity is the predictor's next input,
        as training saw it (the law's response, not the raw encoder rate, which the law has not filtered yet)."""
        self._res_dtheta = res_s.dtheta

    def _check(self, hat: tuple[Vec6, Vec6, Vec6], t: float) -> tuple[Vec6, Vec6, Vec6]:
        from kinova_bcil.errors import SafetyError

        th, dth, tau = (np.asarray(x, dtype=np.float64) for x in hat)
        if not (np.all(np.isfinite(th)) and np.all(np.isfinite(dth)) and np.all(np.isfinite(tau))):
            self.refused += 1
            raise SafetyError(f"the predicted master response is not finite at t={t:.3f} s")
        if self.limits is None:
            return th, dth, tau
        lo, hi, vmax, tmax = self.limits
        span = np.minimum(hi - lo, 1e3)
        if (
            np.any(th < lo - 0.25 * span)
            or np.any(th > hi + 0.25 * span)
            or np.any(np.abs(dth) > 2 * vmax)
            or np.any(np.abs(tau) > 2 * tmax)
        ):
            self.refused += 1
            raise SafetyError(
                f"the predicted master response is far outside the arm's range at t={t:.3f} s: "
                f"theta {np.round(th, 3).tolist()}, dtheta {np.round(dth, 3).tolist()}, tau {np.round(tau, 2).tolist()}"
            )
        return np.clip(th, lo, hi), np.clip(dth, -vmax, vmax), np.clip(tau, -tmax, tmax)

    def _predict(self, tick: Tick, theta_s: Vec6, dtheta_s: Vec6, tau_s: Vec6) -> tuple[Vec6, Vec6, Vec6]:
        if self.replay is not None:
            th, dth, tau = self.replay
            i = min(tick.k + self.decimation, len(th) - 1)
            return th[i].copy(), dth[i].copy(), tau[i].copy()
        assert self.predictor is not None
        return self.predictor.step(theta_s, dtheta_s, tau_s)

    def at(self, tick: Tick, theta_s: Vec6, tau_s: Vec6) -> tuple[Vec6, Vec6, Vec6]:
        """The predicted master response for this control period, from the slave's angle (rad) and torque (Nm)
        now and its last response velocity (`responded`, rad/s).

        :raises SafetyError: the prediction is not finite or far outside the arm's range."""
        phase = tick.k % self.decimation
        if phase == 0 or self._cur is None:
            new = self._check(self._predict(tick, theta_s, self._res_dtheta, tau_s), tick.t)
            self._prev = self._cur if self._cur is not None else new
            self._cur = new
        elif phase == 1 and self._prepare is not None:
            # the recurrent half of the next network step does not depend on the next input: do it now, in a
            # cycle with nothing else to do, so the step at phase 0 costs only the input half
            self._prepare()
        assert self._prev is not None
        a = phase / self.decimation
        p, c = self._prev, self._cur
        return p[0] + a * (c[0] - p[0]), p[1] + a * (c[1] - p[1]), p[2] + a * (c[2] - p[2])


@dataclass(frozen=True)
class ShareSchedule:
    """The policy's share of the slave's reference over a shared run (DAgger's mixing weight, per period).

    `reach` while the arm reaches the desk (t < reach_end s), then a linear ramp over `ramp` s to `steady`: a
    policy that leads its own reach shows the operator the reach it makes, and the slave's reference does not jump
    when the share changes. Without `reach`, `steady` throughout.
    """

    steady: float
    reach: float | None = None
    reach_end: float = 0.0  # s
    ramp: float = 2.0  # s

    def __post_init__(self) -> None:
        for name, v in (("steady", self.steady), ("reach", self.reach)):
            if v is not None and not 0.0 <= v <= 1.0:
                raise ValueError(f"the policy's share of the slave's reference ({name}) must be within 0 to 1, "
                                 f"got {v}")
        if not (self.reach_end >= 0.0 and self.ramp > 0.0):
            raise ValueError(f"reach_end must be >= 0 s and ramp > 0 s, got {self.reach_end} and {self.ramp}")

    @staticmethod
    def of(share: float | ShareSchedule) -> ShareSchedule:
        """A constant share as a schedule; a schedule as it is."""
        return share if isinstance(share, ShareSchedule) else ShareSchedule(float(share))

    def at(self, t: float) -> float:
        """The share at loop time t (s)."""
        if self.reach is None or t >= self.reach_end + self.ramp:
            return self.steady
        if t <= self.reach_end:
            return self.reach
        return self.reach + (self.steady - self.reach) * (t - self.reach_end) / self.ramp

    def attrs(self) -> dict[str, object]:
        """The episode attributes that say how the run was shared (docs/data-format.md)."""
        out: dict[str, object] = {"policy_share": self.steady}
        if self.reach is not None:
            out["policy_share_reach"] = [self.reach, self.reach_end, self.ramp]
        return out


class SharedCycle(TeleopCycle):
    """Teleoperation in which the slave's law follows a mix of the master and a policy's prediction of it.

    Arms are (master, slave). The master's law is the bilateral one, so the operator feels the slave wherever the
    policy takes it; the slave's reference is (1 - share) master + share prediction
    (`BilateralController.step_shared`). Recorded, a run is a DAgger demonstration: the slave's responses are the
    states a policy reaches, the master's are the operator's answer to them, the label play needs.
    """

    def __init__(self, controller: BilateralController, track: PredictionTrack, share: float | ShareSchedule,
                 extras: ExtrasFn | None = None) -> None:
        self.schedule = ShareSchedule.of(share)
        super().__init__(controller, extras)
        self.track = track

    def reset(self, states: Sequence[ArmState]) -> None:
        super().reset(states)
        self.track.reset(states[1].dtheta)

    def compute(self, tick: Tick, states: Sequence[ArmState]) -> list[Vec6]:
        m, s = states
        hat = self.track.at(tick, s.theta, s.tau)
        share = self.schedule.at(tick.t)
        out = self.controller.step_shared(m.theta, m.dtheta, m.tau, s.theta, s.dtheta, s.tau, hat, share)
        self.track.responded(out.res_s)
        self.last = out
        return [out.cmd_m, out.cmd_s]


class PlayCycle:
    """Eq. (8): the slave's unchanged law, with the master's response taken from a predictor (`PredictionTrack`).

    `replay` (theta, dtheta, tau arrays at the control period) replaces the predictor by a recorded master
    response, played open loop: the motion-copying baseline. `force_channel=False` drops the law's force term
    (the predicted torque is replaced by -tau_s, so tau_m_hat + tau_s is exactly 0): the position form in which
    conventional imitation learning commands the slave with a prediction of its own next response.
    """

    def __init__(
        self,
        controller: BilateralController,
        decimation: int,
        predictor: Predictor | None = None,
        replay: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None,
        limits: tuple[Vec6, Vec6, Vec6, Vec6] | None = None,
        extras: ExtrasFn | None = None,
        blend_in: float = 0.0,
        force_channel: bool = True,
    ) -> None:
        self.controller = controller
        self.track = PredictionTrack(decimation, predictor, replay, limits)
        self.extras = extras
        # s over which the target moves from the slave's own response to the prediction: the LSTM starts from a
        # zero state, and its first outputs (least constrained by training) would otherwise kick the arm
        self.blend_in = blend_in
        self.force_channel = force_channel
        self._hat: tuple[Vec6, Vec6, Vec6] = (np.zeros(6), np.zeros(6), np.zeros(6))
        self._last: SlaveOutput | None = None  # the law's last output: tau_ref and the responses it used

    @property
    def refused(self) -> int:
        """Predictions refused as unsafe (each stopped the run)."""
        return self.track.refused

    def reset(self, states: Sequence[ArmState]) -> None:
        (s,) = states
        self.controller.reset(s.theta, s.dtheta, s.theta, s.dtheta)
        self._last = None
        self.track.reset(s.dtheta)

    def compute(self, tick: Tick, states: Sequence[ArmState]) -> list[Vec6]:
        (s,) = states
        self._hat = self.track.at(tick, s.theta, s.tau)
        if self.blend_in > 0 and tick.t < self.blend_in:
            b = tick.t / self.blend_in
            th, dth, tau = self._hat
            # from "master = slave, forces balanced" to the prediction
            self._hat = (s.theta + b * (th - s.theta), b * dth + (1 - b) * s.dtheta, b * tau - (1 - b) * s.tau)
        if not self.force_channel:
            self._hat = (self._hat[0], self._hat[1], -np.asarray(s.tau, dtype=np.float64))
        out = self.controller.step_slave(self._hat[0], self._hat[1], self._hat[2], s.theta, s.dtheta, s.tau)
        self.track.responded(out.res_s)
        self._last = out
        return [out.cmd_s]

    def sample(self, tick: Tick, states: Sequence[ArmState], sent: Sequence[Vec6]) -> CycleSample:
        (s,) = states
        th, dth, tau = self._hat
        z = np.zeros(6)
        master = ArmSample(ArmState(th.copy(), dth.copy(), tau.copy(), z, s.stamp), z, z)
        if self._last is None:  # a held cycle before the first compute: report the raw state
            slave = _arm_sample(Responses(s.theta, s.dtheta, s.tau), s, sent[0], z)
        else:
            slave = _arm_sample(self._last.res_s, s, sent[0], self._last.tau_ref_s)
        return CycleSample(tick.k, tick.t, master, slave, self.extras() if self.extras else {})
