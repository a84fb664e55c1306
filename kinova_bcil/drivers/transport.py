"""The transport: a python-can bus opened from a TransportConfig, with timeouts and error counts.

Any python-can interface works (socketcan, pcan, kvaser, slcan, virtual, ...), and so does the simulator, which is
registered as the python-can interface `kinova-sim`. Nothing here knows which one it is talking to.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass
from importlib.metadata import entry_points
from types import TracebackType
from typing import Any

import can
import can.util
from can.typechecking import CanFilter

from kinova_bcil.config import TransportConfig
from kinova_bcil.errors import TransportError

# The project's own interfaces (pyproject's can.interface entry points), registered here too so that a checkout run
# through PYTHONPATH, whose installed metadata may predate an interface, still finds them.
OWN_INTERFACES = {
    "kinova-sim": ("kinova_bcil.drivers.sim.bus", "KinovaSimBus"),
    "kinova-usb": ("kinova_bcil.drivers.kinova_sdk.usb_bus", "KinovaUsbBus"),
}
for _name, _target in OWN_INTERFACES.items():
    can.interfaces.BACKENDS.setdefault(_name, _target)
if not set(OWN_INTERFACES) <= can.util.VALID_INTERFACES:  # can.Bus validates names against this frozen copy
    can.util.VALID_INTERFACES = can.util.VALID_INTERFACES | frozenset(OWN_INTERFACES)


def available_interfaces() -> list[str]:
    """The python-can interface names known on this machine, built-in and from plugins."""
    names = set(can.interfaces.VALID_INTERFACES) | set(OWN_INTERFACES)
    try:
        names.update(ep.name for ep in entry_points(group="can.interface"))
    except Exception:  # a broken plugin must not stop us listing the rest
        pass
    return sorted(names)


@dataclass(slots=True)
class TransportStats:
    tx_frames: int = 0
    rx_frames: int = 0
    tx_errors: int = 0
    rx_errors: int = 0
    error_frames: int = 0
    timeouts: int = 0


class Transport:
    """One CAN bus. Use as a context manager; `close` is idempotent."""

    def __init__(self, cfg: TransportConfig, **extra: Any) -> None:
        self.cfg = cfg
        self.stats = TransportStats()
        kwargs: dict[str, Any] = {"bitrate": cfg.bitrate}
        if cfg.fd:
            kwargs.update(fd=True, data_bitrate=cfg.data_bitrate)
        kwargs.update(cfg.kwargs)
        kwargs.update(extra)
        if cfg.interface not in available_interfaces():
            raise TransportError(
                f"unknown CAN interface '{cfg.interface}'; available: {', '.join(available_interfaces())}"
            )
        try:
            self.bus: can.BusABC = can.Bus(interface=cfg.interface, channel=cfg.channel, **kwargs)
        except (can.CanError, OSError, ValueError, TypeError, ImportError) as e:
            raise TransportError(
                f"cannot open CAN interface '{cfg.interface}' channel '{cfg.channel}': {e}"
            ) from None
        self._closed = False

    @property
    def fd(self) -> bool:
        return self.cfg.fd

    def send(self, msg: can.Message, timeout: float | None = 0.01) -> None:
        try:
            self.bus.send(msg, timeout=timeout)
        except (can.CanError, OSError) as e:
            self.stats.tx_errors += 1
            raise TransportError(f"{self.cfg.interface}/{self.cfg.channel}: send failed: {e}") from None
        self.stats.tx_frames += 1

    def set_filters(self, filters: Sequence[CanFilter] | None) -> None:
        """The bus's acceptance filters (python-can's form); interfaces that can apply them in hardware do."""
        self.bus.set_filters(filters)

    def send_all(self, msgs: list[can.Message], timeout: float | None = 0.01) -> None:
        """Send each frame in order; TransportError at the first that fails (the ones before it are sent)."""
        send = self.bus.send
        sent = 0
        try:
            for m in msgs:
                send(m, timeout)
                sent += 1
        except (can.CanError, OSError) as e:
            self.stats.tx_errors += 1
            raise TransportError(f"{self.cfg.interface}/{self.cfg.channel}: send failed: {e}") from None
        finally:
            self.stats.tx_frames += sent

    def recv(self, timeout: float) -> can.Message | None:
        """The next frame, or None when none came within `timeout` (s). Error frames are counted, not returned."""
        deadline = time.perf_counter() + timeout
        while True:
            try:
                msg = self.bus.recv(timeout=max(0.0, deadline - time.perf_counter()))
            except (can.CanError, OSError) as e:
                self.stats.rx_errors += 1
                raise TransportError(f"{self.cfg.interface}/{self.cfg.channel}: receive failed: {e}") from None
            if msg is None:
                self.stats.timeouts += 1
                return None
            if msg.is_error_frame:
                self.stats.error_frames += 1
                if time.perf_counter() >= deadline:
                    return None
                continue
            self.stats.rx_frames += 1
            return msg

    def poll(self) -> can.Message | None:
        """A frame already waiting, or None at once; error frames are counted and skipped."""
        try:
            msg = self.bus.recv(0.0)
        except (can.CanError, OSError) as e:
            self.stats.rx_errors += 1
            raise TransportError(f"{self.cfg.interface}/{self.cfg.channel}: receive failed: {e}") from None
        if msg is None:
            return None
        if msg.is_error_frame:
            self.stats.error_frames += 1
            return None
        self.stats.rx_frames += 1
        return msg

    def drain(self) -> int:
        """Drop every frame already waiting; returns how many (late replies of earlier cycles)."""
        n = 0
        while True:
            try:
                msg = self.bus.recv(timeout=0.0)
            except (can.CanError, OSError):
                self.stats.rx_errors += 1
                return n
            if msg is None:
                return n
            if msg.is_error_frame:
                self.stats.error_frames += 1  # a bus condition, not a late reply
                continue
            n += 1

    def close(self) -> None:
        if not self._closed:
            self._closed = True
            try:
                self.bus.shutdown()
            except (can.CanError, OSError):
                pass

    def __enter__(self) -> Transport:
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()
