"""The fake SDK's Gen2 timing model: what real Gen2 users report, as parameters (issue 33; sources in each field).

Off (the fake's default, `FakeKinova.set_timing(None)`), the fake is lock-step: every velocity point or torque
command advances the simulated world one period and no call takes time, so a run through it equals one on
kinova-sim to the bit. On, the fake behaves as a Gen2 over USB does:

- every device transaction blocks for a latency drawn from `Latency` (the API's calls: `api_latency`; RS-485
  reads and writes: `rs485_latency`), and RS-485 replies can be read only `rs485_reply_delay` after the write that
  asked for them;
- the base runs on the wall clock: every `base_tick` it takes one ANGULAR_VELOCITY point from a FIFO of
  `buffer_depth` points and moves the actuators' targets by it (an empty FIFO: the targets stay, the arm stops), so
  points sent faster than 1 / base_tick pile up and the arm keeps moving after the host stops, and slower ones
  leave ticks empty and the speed is not reached;
- torque mode reverts to position after `api_torque_revert` without a torque command;
- the torque sensors' offsets drift (a random walk from `initial_offset`), in GetAngularForce, in the gravity-free
  torque and in the RS-485 replies' torque word; SetTorqueZero makes the present reading zero;
- the velocity reading carries white noise `velocity_noise` (beside the firmware factor each device has).

Every figure is a field; `gen2()` is the default set. The simulated world's own figures (masses, friction, the
actuators' loops) are the simulator's (drivers/sim/config.py).
"""

from __future__ import annotations

import random
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, model_validator

# kinova-ros's KinovaArm::statusTimer makes 9 API calls a cycle (finger positions twice, joint angles, angular
# command, joint velocities, joint torques, cartesian position, cartesian command, cartesian force); with the
# timer at 10 ms it reaches about 40 Hz over USB (kinova-ros #281; 40-60 Hz in #372): 25 ms / 9 calls.
KINOVA_ROS_CALLS_PER_CYCLE = 9
KINOVA_ROS_RATE_HZ = 40.0


class Latency(BaseModel):
    """How long one USB transaction blocks (s): `minimum` plus an exponential tail of mean `mean - minimum`
    ("shifted-exponential"), `mean` always ("fixed"), or uniform on [minimum, 2 mean - minimum] ("uniform");
    never more than `maximum`."""

    model_config = ConfigDict(extra="forbid", frozen=True)
    kind: Literal["shifted-exponential", "fixed", "uniform"] = "shifted-exponential"
    minimum: float = Field(ge=0, le=0.1, description="shortest transaction (s)")
    mean: float = Field(ge=0, le=0.1, description="mean transaction (s), before the cap")
    maximum: float = Field(gt=0, le=0.5, description="longest transaction (s): the tail's cap")

    @model_validator(mode="after")
    def _order(self) -> Latency:
        if not self.minimum <= self.mean <= self.maximum:
            raise ValueError(f"latency needs minimum <= mean <= maximum, got {self.minimum}, {self.mean}, "
                             f"{self.maximum}")
        return self

    def draw(self, rng: random.Random) -> float:
        if self.kind == "fixed":
            x = self.mean
        elif self.kind == "uniform":
            x = rng.uniform(self.minimum, 2 * self.mean - self.minimum)
        else:
            tail = self.mean - self.minimum
            x = self.minimum + (rng.expovariate(1.0 / tail) if tail > 0 else 0.0)
        return min(x, self.maximum)


def _api_latency() -> Latency:
    per_call = 1.0 / KINOVA_ROS_RATE_HZ / KINOVA_ROS_CALLS_PER_CYCLE  # 2.78 ms
    return Latency(minimum=0.8 * per_call, mean=per_call, maximum=4 * per_call)


class Gen2Timing(BaseModel):
    """The fake SDK's Gen2 timing (see the module's doc). Units SI; the sources are kinova-ros issues (KR #n), its
    README (KR README), abr_jaco2 (ABR) and drake-jaco-driver (DRK)."""

    model_config = ConfigDict(extra="forbid", frozen=True)
    api_latency: Latency = Field(
        default_factory=_api_latency,
        description="one high-level API call over USB: 25 ms / 9 calls = 2.8 ms mean, so kinova-ros's status cycle "
        "of 9 getters set to 10 ms runs at about 40 Hz (KR #281; 40-60 Hz KR #372)")
    rs485_latency: Latency = Field(
        default=Latency(minimum=0.4e-3, mean=0.6e-3, maximum=2.0e-3),
        description="one OpenRS485_Read or _Write call: with the reply delay a write-wait-read cycle takes about "
        "2.5-3 ms, the 300-500 Hz RS-485 users reach (KR #229, #423; DRK caps at 250 Hz, 'the API starts blocking at "
        "about 300 Hz')")
    rs485_reply_delay: float = Field(
        default=1.25e-3, ge=0, le=0.01,
        description="the actuators' replies are readable this long after the write that asked (ABR waits 1.25 ms)")
    base_tick: float = Field(
        default=0.01, gt=0, le=0.05,
        description="the base's DSP loop: it applies one velocity point a tick (10 ms, 100 Hz: KR #229, #423)")
    buffer_depth: int = Field(
        default=2000, ge=1, le=100000,
        description="the base's trajectory FIFO; a point sent to a full one is dropped (2000 points: KR README)")
    api_torque_revert: float = Field(
        default=0.25, gt=0, le=2.0,
        description="the base leaves torque mode this long after the last torque command (250 ms: KR README; "
        "200 ms at the actuators over RS-485, ABR: the simulator's torque_revert)")
    initial_offset: tuple[float, float, float, float, float, float] = Field(
        default=(0.0,) * 6,
        description="each torque sensor's offset when the fake starts (Nm): the drift since the last zeroing "
        "(offsets drift and need re-zeroing in the candle pose: KR #366, #411)")
    offset_drift: float = Field(
        default=0.002, ge=0, le=1.0,
        description="the offsets' random walk (Nm / sqrt(s)): 0.02 Nm in 100 s. KR #366 and #411 report drift, not "
        "its rate: a figure to replace from a real arm's log")
    velocity_noise: float = Field(
        default=0.3, ge=0, le=20.0,
        description="white noise on GetAngularVelocity's reading (deg/s, standard deviation, before the firmware "
        "factor's reading): the feedback is noisy and differs from the position's derivative (KR #381); the "
        "magnitude is not reported, a figure to replace from a real arm's log")
    seed: int = Field(default=0, description="seed of the latencies, the drift and the noise")


def gen2() -> Gen2Timing:
    """The default Gen2 timing (every figure as its field documents)."""
    return Gen2Timing()
