"""Two real arms in one run: each SDK arm in a process of its own, its state exchanged every period through
shared memory.

Kinova's SDK keeps one active device per process (public drivers run one process per arm). `RemoteArm` is the
arm face the runner drives (read, command, stop, close); behind it a child process owns the SDK session and the
arm (KinovaGen2 over kinova-usb, or KinovaApiArm), connects and enables it, then serves one request at a time:
the parent writes the operation (and the command) into a shared block of doubles, releases a semaphore, and waits
for the child's; the child writes the state (or what it sent) back. Typed errors cross as a code and a message and
are raised again in the parent as the same class, so the runner rides through a missed reply and stops on a
transport failure exactly as in one process.

Safety across the boundary: the parent waits at most `timeout` for an answer (a dead or hung child is a
TransportError: the runner stops the other arm); the child stops its arm when no request came for
`idle_stop` seconds after a command, or when its parent is gone, and always on its way out.
"""

from __future__ import annotations

import json
import multiprocessing as mp
import os
from collections.abc import Callable
from typing import Any

import numpy as np

from kinova_bcil.config import ArmConfig, LoopConfig, TransportConfig
from kinova_bcil.drivers.kinova_gen2 import ActuatorError, GravityModel, ReadingRefused
from kinova_bcil.drivers.local_arm import make_arm
from kinova_bcil.errors import ReplyTimeout, SafetyError, TransportError
from kinova_bcil.types import N_JOINTS, ArmState, Vec6

_READ, _COMMAND, _STOP, _CLOSE, _FAULTS, _ENABLE = 1, 2, 3, 4, 5, 6
_ERRORS: list[type[Exception]] = [ReplyTimeout, ReadingRefused, ActuatorError, SafetyError, TransportError]
_SLOTS = 5 * N_JOINTS + 1  # cmd/sent, theta, dtheta, tau, tau_raw, stamp
_MSG = 2048
Init = tuple[Callable[..., Any], tuple[Any, ...]]


def _serve(tcfg: dict[str, Any], arm_cfg: dict[str, Any], loop_cfg: dict[str, Any], mode: str, init: Init | None,
           gravity: GravityModel | None, data: Any, op: Any, status: Any, msg: Any, req: Any, done: Any,
           idle_stop: float) -> None:
    parent = os.getppid()
    buf = np.frombuffer(data, dtype=np.float64)

    def fail(e: BaseException) -> None:
        kind = next((i for i, c in enumerate(_ERRORS) if isinstance(e, c)), len(_ERRORS))
        status.value = kind + 1
        text = f"{e}".encode()[: _MSG - 1]
        msg.value = text

    arm = None
    try:
        if init is not None:
            init[0](*init[1])
        arm = make_arm(TransportConfig.model_validate(tcfg), ArmConfig.model_validate(arm_cfg),
                       LoopConfig.model_validate(loop_cfg), gravity)
        arm.connect()
        arm.enable(mode)
        status.value = 0
    except BaseException as e:
        fail(e)
        done.release()
        if arm is not None:
            arm.close()
        return
    done.release()
    enabled = True
    commanded = False  # enabled and not yet commanded, the arm holds where it is: no stop needed while it waits
    stopped_by = ""  # why the arm last stopped, for the refusal of the next command
    try:
        while True:
            if not req.acquire(timeout=idle_stop):
                if os.getppid() != parent:
                    break  # the parent is gone: stop the arm and leave
                if enabled and commanded:
                    arm.stop()  # no request for a while: the host side stops too, not only the arm's watchdog
                    enabled, stopped_by = False, f"no request from the host for {idle_stop:g} s"
                continue
            status.value = 0
            o = op.value
            try:
                if o == _READ:
                    s = arm.read()
                    buf[6:12], buf[12:18], buf[18:24], buf[24:30] = s.theta, s.dtheta, s.tau, s.tau_raw
                    buf[30] = s.stamp
                elif o == _COMMAND:
                    if not enabled:  # stopped (by request or idle): only enable() moves it again
                        raise SafetyError(f"{arm.name}: command after a stop ({stopped_by}); enable() first")
                    buf[0:6] = arm.command(buf[0:6].copy())
                    commanded = True
                elif o == _ENABLE:
                    arm.enable(msg.value.decode())
                    enabled, commanded = True, False
                elif o == _STOP:
                    arm.stop()
                    enabled, stopped_by = False, "the host stopped it"
                elif o == _FAULTS:
                    msg.value = json.dumps(arm.fault_counts()).encode()
                elif o == _CLOSE:
                    break
            except BaseException as e:
                fail(e)
            finally:
                done.release()
    finally:
        arm.close()
        if op.value == _CLOSE:
            done.release()


class RemoteArm:
    """An arm served by a process of its own (see the module's doc). Connected and enabled on creation."""

    def __init__(self, transport: TransportConfig, arm: ArmConfig | None = None, loop: LoopConfig | None = None,
                 mode: str = "velocity", init: Init | None = None, timeout: float = 1.0, start_timeout: float = 120.0,
                 idle_stop: float = 0.25, gravity: GravityModel | None = None) -> None:
        """
        :param transport: the arm's transport (kinova-usb or kinova-api, or any other the child can open)
        :param mode: command mode the child enables
        :param init: (function, args) the child runs first, e.g. to build a simulated world for the fake SDK
        :param gravity: the host's gravity model the child's KinovaGen2 subtracts (picklable, as ArmGravity is)
        :param timeout: longest wait for one answer (s)
        :param idle_stop: the child stops its arm after this long without a request (s)
        :raises TransportError: the child could not connect, or did not start in time
        """
        ctx = mp.get_context("spawn")  # no fork of a process that holds threads, MuJoCo or an SDK session
        self._name = f"{transport.interface}/{transport.channel}"
        self.timeout = timeout
        self._data = ctx.RawArray("d", _SLOTS)
        self._buf = np.frombuffer(self._data, dtype=np.float64)
        self._op = ctx.RawValue("i", 0)
        self._status = ctx.RawValue("i", 0)
        self._msg = ctx.RawArray("c", _MSG)
        self._req, self._done = ctx.Semaphore(0), ctx.Semaphore(0)
        self._closed = False
        self._proc = ctx.Process(
            target=_serve, name=f"arm {self._name}", daemon=True,
            args=(transport.model_dump(), (arm or ArmConfig()).model_dump(), (loop or LoopConfig()).model_dump(),
                  mode, init, gravity, self._data, self._op, self._status, self._msg, self._req, self._done, idle_stop),
        )
        self._proc.start()
        if not self._done.acquire(timeout=start_timeout):
            self._kill()
            raise TransportError(f"{self._name}: its arm process did not start within {start_timeout:g} s")
        if self._status.value:
            self._proc.join(5.0)
            self._closed = True
            self._raise()

    @property
    def name(self) -> str:
        return self._name

    def _call(self, o: int) -> None:
        if self._closed:
            raise TransportError(f"{self._name}: its arm process is closed")
        self._op.value = o
        self._req.release()
        if not self._done.acquire(timeout=self.timeout):
            alive = self._proc.is_alive()
            self._kill()
            raise TransportError(f"{self._name}: its arm process {'hung' if alive else 'died'}")
        if self._status.value:
            self._raise()

    def _raise(self) -> None:
        k = self._status.value - 1
        cls = _ERRORS[k] if k < len(_ERRORS) else TransportError
        raise cls(self._msg.value.decode(errors="replace"))

    def read(self) -> ArmState:
        self._call(_READ)
        b = self._buf
        return ArmState(b[6:12].copy(), b[12:18].copy(), b[18:24].copy(), b[24:30].copy(), float(b[30]))

    def command(self, cmd: Vec6) -> Vec6:
        c = np.asarray(cmd, dtype=np.float64)
        if c.shape != (N_JOINTS,):
            raise SafetyError(f"{self._name}: command must have shape (6,), got {c.shape}")
        self._buf[0:6] = c
        self._call(_COMMAND)
        return self._buf[0:6].copy()

    def stop(self) -> None:
        """Best effort, never raises (the child also stops its arm when requests stop)."""
        try:
            self._call(_STOP)
        except Exception:
            pass

    def fault_counts(self) -> dict[str, int]:
        try:
            self._call(_FAULTS)
            return {k: int(v) for k, v in json.loads(self._msg.value.decode()).items()}
        except Exception:
            return {}

    def close(self) -> None:
        if self._closed:
            return
        try:
            self._call(_CLOSE)
            self._done.acquire(timeout=5.0)  # the child's last word, after it closed its arm
        except Exception:
            pass
        self._closed = True
        self._proc.join(5.0)
        if self._proc.is_alive():
            self._kill()

    def _kill(self) -> None:
        self._closed = True
        if self._proc.is_alive():
            self._proc.terminate()
            self._proc.join(2.0)

    def connect(self) -> None:
        """Nothing to do: the child connected the arm before the constructor returned."""

    def enable(self, mode: str = "velocity") -> None:
        """Enter `mode` again (the child stops its arm when requests pause, e.g. while the other arm's process
        starts)."""
        self._msg.value = mode.encode()
        self._call(_ENABLE)

    def __enter__(self) -> RemoteArm:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
