"""One tick of the six actuators' PID position loops: the interface the Python loop here and the compiled one
(`_native.c`, loaded by `native.position_loop`) share, so an arm calls whichever it was given the same way.

The Python loop is the reference arithmetic: the compiled one matches it to the bit (tests/test_sim_native.py holds
the two to each other), and it runs wherever the compiled part cannot be had.
"""

from __future__ import annotations

import math
from typing import Protocol

import numpy as np
import numpy.typing as npt

from kinova_bcil.types import N_JOINTS

Vec6 = npt.NDArray[np.float64]
_ZEROS: list[float] = [0.0] * N_JOINTS


class PositionLoop(Protocol):
    """position_loop(q, dq, g, targets, prev, integral, kp, kd, ki_tick, torque_limit, coulomb, inv_tick, inv_vc,
    saturations, drive, ctrl, friction): one tick of the six loops.

    q, dq: the joints' angles (rad) and speeds (rad/s), float64 (6,); g: the gravity feedforward (Nm) or None;
    targets, kp (Nm/rad), kd (Nm s/rad), ki_tick (Nm/rad, the integral gain times the tick period), torque_limit
    (Nm), coulomb (Nm): lists of 6 floats; prev, integral: lists of 6 floats, updated (the targets held now, the
    integral after this tick); inv_tick (1/s), inv_vc (s/rad): the tick rate and the Coulomb model's velocity
    scale's inverse; saturations: int64 (6,), counted up; drive, ctrl, friction: float64 (6,), written: the
    saturated drive torque (into both) and the Coulomb friction (Nm) to hold over the tick.
    """

    def __call__(self, q: Vec6, dq: Vec6, g: Vec6 | None, targets: list[float], prev: list[float],
                 integral: list[float], kp: list[float], kd: list[float], ki_tick: list[float],
                 torque_limit: list[float], coulomb: list[float], inv_tick: float, inv_vc: float,
                 saturations: npt.NDArray[np.int64], drive: Vec6, ctrl: Vec6, friction: Vec6, /) -> None: ...


def python_loop(q: Vec6, dq: Vec6, g: Vec6 | None, targets: list[float], prev: list[float], integral: list[float],
                kp: list[float], kd: list[float], ki_tick: list[float], torque_limit: list[float],
                coulomb: list[float], inv_tick: float, inv_vc: float, saturations: npt.NDArray[np.int64],
                drive: Vec6, ctrl: Vec6, friction: Vec6) -> None:
    """The `PositionLoop` in Python. u = Kd (d target/dt - dtheta) + Kp e + Ki integral(e) + gravity feedforward,
    saturated at the torque limit; the integral does not wind further into a saturation. The six joints run on
    plain floats: on (6,) arrays each numpy call costs about as much as one joint's whole arithmetic."""
    q_l, dq_l = q.tolist(), dq.tolist()
    g_l = _ZEROS if g is None else g.tolist()
    tanh = math.tanh
    u_out = [0.0] * N_JOINTS
    fr = [0.0] * N_JOINTS
    for j in range(N_JOINTS):
        pc = targets[j]
        e = pc - q_l[j]
        v = dq_l[j]
        u = kd[j] * ((pc - prev[j]) * inv_tick - v) + kp[j] * e + integral[j] + g_l[j]
        prev[j] = pc
        lim = torque_limit[j]
        if u > lim or u < -lim:
            saturations[j] += 1
            if (e > 0.0) == (u > 0.0):
                e = 0.0
            u = lim if u > 0.0 else -lim
        integral[j] += ki_tick[j] * e
        u_out[j] = u
        fr[j] = -coulomb[j] * tanh(v * inv_vc)
    drive[:] = u_out
    ctrl[:] = drive
    friction[:] = fr
