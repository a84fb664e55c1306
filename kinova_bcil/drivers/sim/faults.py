"""Fault injection for the simulated bus: what a real Gen2 on a real CAN bus does to the host on a bad day.

A `FaultConfig` is given per run and per arm as the bus keyword `faults` (a FaultConfig or a plain mapping of its
fields), so it can come from a transport YAML too:

    TransportConfig(channel="slave", kwargs={"faults": {"drop_rate": 0.01, "seed": 3}})

The bus then routes every frame through a `FaultInjector` (`bus.faults`; also `injector(channel)` for tests that
never see the bus object). Without the keyword the bus keeps its plain fast path: no per-frame cost.

What can be injected (times are simulated time, s; random faults start at `start`):
- drop_rate: each cyclic frame (a position command 0x14, a joint's ALL_VALUES_1 reply) is lost with this
  probability. A lost command leaves that joint on its previous target, and the world
  waits (lock-step) until every joint has its command of the period; a lost reply never arrives.
- delay_rate, delay_cycles: a joint state reply is held back a uniform whole number of cycles in [lo, hi] and then
  queued behind the replies of the cycle it arrives in (a Gen2 reply has no sequence number, see docs/safety.md).
- corrupt_rate, corrupt_mode: a joint's state reply has a float field set to NaN ("nan") or one random bit of its
  16 data bytes flipped ("flip", which may or may not be detectable).
- spike_rate, spike: a joint's state reply's torque gets `spike` Nm added (one sample).
- stuck: a joint's torque reading freezes (at its value when the window opens, or at `value`).
- silent: a joint transmits nothing (no reply of any kind) for a window; it still hears commands.
- error_passive: an error frame is queued every cycle of a window (frames still get through).
- bus_off: every send raises can.CanOperationError for a window, then the bus recovers.
- errors: a joint raises an actuator error: one REPORT_ERROR (0x30) of the window's type, at its first period.

Connection and mode frames (get position at connect, switch mode) are subject only to `silent` and `bus_off`: the
random faults model the cyclic traffic, and a connect that fails on one lost frame would say nothing about the loop.

Every injected fault is counted in `FaultCounts` (ground truth for the tests), and for drops the injector also
keeps, per cycle, whether the arm delivered a complete, valid set of six replies (`incomplete_cycles`).
"""

from __future__ import annotations

import math
import random
import struct
import threading
from dataclasses import dataclass, field
from typing import Any, Literal

import can
from pydantic import Field, field_validator

from kinova_bcil.config import Model
from kinova_bcil.drivers import protocol as P

_STATE = P.LAYOUTS[P.Command.ALL_VALUES_1].struct  # current, position, speed, torque
_CYCLIC_TX = frozenset((P.Command.POSITION_CMD_ALL,))
_STATE_REPLIES = frozenset((P.Command.ALL_VALUES_1,))


class Window(Model):
    """A time window of simulated time."""

    start: float = Field(ge=0, description="when the fault begins (s of simulated time)")
    duration: float = Field(gt=0, description="how long it lasts (s)")

    def covers(self, t: float) -> bool:
        return self.start <= t < self.start + self.duration


class JointWindow(Window):
    joint: int = Field(ge=0, le=P.N_JOINTS - 1, description="joint index 0..5")


class ErrorWindow(JointWindow):
    error_type: int = Field(default=int(P.ErrorType.TORQUE), ge=1, le=9,
                            description="REPORT_ERROR type the joint raises (protocol.ErrorType)")


class StuckWindow(JointWindow):
    value: float | None = Field(
        default=None, description="torque the sensor reads while stuck (Nm); None: frozen where it was"
    )


def _rate() -> Any:
    return Field(default=0.0, ge=0.0, le=1.0, description="probability per frame (1)")


class FaultConfig(Model):
    """Faults injected by one simulated arm's bus. All zero / empty: a healthy bus."""

    seed: int = Field(default=0, description="seed of the fault generator (1)")
    start: float = Field(default=0.0, ge=0, description="random faults are off before this time (s)")
    drop_rate: float = _rate()
    delay_rate: float = _rate()
    delay_cycles: tuple[int, int] = Field(default=(1, 1), description="delay of a held-back reply, lo..hi (cycles)")
    corrupt_rate: float = _rate()
    corrupt_mode: Literal["nan", "flip"] = Field(default="nan", description="NaN field or one flipped bit")
    spike_rate: float = _rate()
    spike: float = Field(default=500.0, description="torque added to a spiked reading (Nm)")
    stuck: list[StuckWindow] = Field(default_factory=list, description="torque sensors that freeze")
    silent: list[JointWindow] = Field(default_factory=list, description="joints that stop answering")
    error_passive: list[Window] = Field(default_factory=list, description="windows with an error frame a cycle")
    bus_off: list[Window] = Field(default_factory=list, description="windows in which every send fails")
    errors: list[ErrorWindow] = Field(
        default_factory=list, description="actuator errors: the joint sends REPORT_ERROR (0x30) once a window"
    )

    @field_validator("delay_cycles")
    @classmethod
    def _delay(cls, v: tuple[int, int]) -> tuple[int, int]:
        if not 1 <= v[0] <= v[1]:
            raise ValueError("delay_cycles needs 1 <= lo <= hi")
        return v


@dataclass(slots=True)
class FaultCounts:
    dropped_commands: int = 0  # 0x14 frames lost (the joint kept its previous target)
    dropped_replies: int = 0
    delayed_replies: int = 0
    corrupted_replies: int = 0
    spiked_replies: int = 0
    stuck_replies: int = 0
    silenced_frames: int = 0
    error_frames: int = 0
    bus_off_sends: int = 0  # sends refused while bus-off
    cycles: int = 0  # control periods the world advanced with replies (every joint had its command)
    first_incomplete: int = 0  # cycles whose first request did not bring six valid replies
    incomplete_cycles: list[int] = field(default_factory=list)  # cycle indices without six valid replies at all

    def as_dict(self) -> dict[str, int]:
        return {k: (len(v) if isinstance(v, list) else int(v)) for k, v in _fields(self).items()}


def _fields(c: FaultCounts) -> dict[str, Any]:
    return {k: getattr(c, k) for k in c.__slots__}


class FaultInjector:
    """The per-bus state of the faults: the random generator, held-back frames, the counts."""

    def __init__(self, cfg: FaultConfig, channel: str) -> None:
        self.cfg = cfg
        self.channel = channel
        self.counts = FaultCounts()
        # random.Random, not numpy: one draw per frame, and a Python float draw is ~20x cheaper than numpy's
        self._rng = random.Random(cfg.seed)
        self._held: list[tuple[int, can.Message]] = []  # (cycle it is released in, frame)
        self._stuck_at: dict[int, float] = {}
        self._delivered = [True] * P.N_JOINTS
        self._cycle = -1
        self._raised: set[int] = set()  # error windows already reported

    # ------------------------------------------------------------------ windows
    @staticmethod
    def _in(windows: list[Any], t: float) -> bool:
        return any(w.covers(t) for w in windows)

    def bus_off(self, t: float) -> bool:
        return bool(self.cfg.bus_off) and self._in(self.cfg.bus_off, t)

    def error_passive(self, t: float) -> bool:
        return bool(self.cfg.error_passive) and self._in(self.cfg.error_passive, t)

    def silent(self, joint: int, t: float) -> bool:
        return any(w.joint == joint and w.covers(t) for w in self.cfg.silent)

    def _p(self, rate: float, t: float) -> bool:
        return rate > 0.0 and t >= self.cfg.start and self._rng.random() < rate

    # ------------------------------------------------------------------ host -> joints
    def drop_host_frame(self, command: int, t: float) -> bool:
        """True when a host frame is lost on the way to the joints (only the cyclic command ever is)."""
        if command not in _CYCLIC_TX or not self._p(self.cfg.drop_rate, t):
            return False
        self.counts.dropped_commands += 1
        return True

    def errors_due(self, t: float) -> list[tuple[int, int]]:
        """(joint, error type) of each error window that opens by `t` and was not reported yet."""
        out = []
        for i, w in enumerate(self.cfg.errors):
            if i not in self._raised and w.covers(t):
                self._raised.add(i)
                out.append((w.joint, w.error_type))
        return out

    def begin_cycle(self, cycle: int) -> None:
        """A broadcast state request (delivered or not) starts a new cycle: close the books of the last one."""
        self._close_cycle()
        self._cycle = cycle
        self._delivered = [False] * P.N_JOINTS
        self.counts.cycles += 1

    def end_first_request(self) -> None:
        if not all(self._delivered):
            self.counts.first_incomplete += 1

    def finish(self) -> None:
        """Close the books of the current cycle (call after the run, before reading incomplete_cycles)."""
        self._close_cycle()
        self._cycle = -1

    def _close_cycle(self) -> None:
        if self._cycle >= 0 and not all(self._delivered):
            self.counts.incomplete_cycles.append(self._cycle)
            self._delivered = [True] * P.N_JOINTS

    # ------------------------------------------------------------------ joints -> host
    def reply(self, frame: can.Message, t: float) -> can.Message | None:
        """The frame the host will see for one joint frame: itself, a changed copy, or None (lost or held)."""
        _, src, _, _ = P.split_id(frame.arbitration_id)
        j = src - P.JOINT_BASE
        if self.silent(j, t):
            self.counts.silenced_frames += 1
            return None
        cmd = (frame.arbitration_id >> 16) & 0xFFF
        if cmd not in _STATE_REPLIES or not frame.is_fd:
            return frame
        cfg = self.cfg
        if self._p(cfg.drop_rate, t):
            self.counts.dropped_replies += 1
            return None
        if self._p(cfg.delay_rate, t):
            lo, hi = cfg.delay_cycles
            self._held.append((self._cycle + self._rng.randint(lo, hi), frame))
            self.counts.delayed_replies += 1
            return None
        valid = True
        if cfg.stuck or cfg.spike_rate > 0:
            frame = self._torque_faults(frame, j, t)
        if self._p(cfg.corrupt_rate, t):
            frame, valid = self._corrupt(frame)
            self.counts.corrupted_replies += 1
        if valid:
            self._delivered[j] = True
        return frame

    def release(self) -> list[can.Message]:
        """Held-back frames whose delay is over, in the order they were held."""
        if not self._held:
            return []
        out = [f for c, f in self._held if c <= self._cycle]
        self._held = [(c, f) for c, f in self._held if c > self._cycle]
        return out

    @property
    def pending(self) -> int:
        """Frames still held back."""
        return len(self._held)

    def _torque_faults(self, frame: can.Message, j: int, t: float) -> can.Message:
        cur, th, dth, tr = _STATE.unpack_from(frame.data)
        changed = False
        w = next((w for w in self.cfg.stuck if w.joint == j and w.covers(t)), None)
        if w is not None:
            if j not in self._stuck_at:
                self._stuck_at[j] = tr if w.value is None else w.value
            tr = self._stuck_at[j]
            self.counts.stuck_replies += 1
            changed = True
        else:
            self._stuck_at.pop(j, None)
        if self._p(self.cfg.spike_rate, t):
            tr += self.cfg.spike
            self.counts.spiked_replies += 1
            changed = True
        if not changed:
            return frame
        return _with_data(frame, _STATE.pack(cur, th, dth, tr))

    def _corrupt(self, frame: can.Message) -> tuple[can.Message, bool]:
        data = bytearray(frame.data)
        if self.cfg.corrupt_mode == "nan":
            i = self._rng.randrange(4)
            struct.pack_into("<f", data, 4 * i, math.nan)
            return _with_data(frame, bytes(data)), False
        bit = self._rng.randrange(8 * len(data))
        data[bit // 8] ^= 1 << (bit % 8)
        vals = _STATE.unpack_from(bytes(data))
        # a flip that makes a value non-finite is refused by the decoder; any other may pass unnoticed
        return _with_data(frame, bytes(data)), all(math.isfinite(v) for v in vals)


def _with_data(frame: can.Message, data: bytes) -> can.Message:
    return can.Message(
        timestamp=frame.timestamp,
        arbitration_id=frame.arbitration_id,
        is_extended_id=True,
        is_fd=frame.is_fd,
        bitrate_switch=frame.bitrate_switch,
        data=data,
        channel=frame.channel,
    )


_lock = threading.Lock()
_injectors: dict[str, FaultInjector] = {}


def make(spec: FaultConfig | dict[str, Any], channel: str) -> FaultInjector:
    """The injector of a bus opened with `faults=spec`; it is also found afterwards with `injector(channel)`."""
    cfg = spec if isinstance(spec, FaultConfig) else FaultConfig.model_validate(spec)
    inj = FaultInjector(cfg, channel)
    with _lock:
        _injectors[channel] = inj
    return inj


def injector(channel: str) -> FaultInjector | None:
    """The injector of the last faulty bus opened on `channel` (ground truth for tests), or None."""
    with _lock:
        return _injectors.get(channel)


def clear() -> None:
    with _lock:
        _injectors.clear()
