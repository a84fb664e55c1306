"""Fingerprints of lock-step teleoperation runs, to show a speed change leaves a run the same to the bit.

    python scripts/lockstep_fingerprint.py [SECONDS]     # default 15 s; prints three lines of hashes

Three runs of the mopping world through a simulated Rig's teleop: plain (the fast path), with `capture` on both
buses and the world's full extras, and 5 s with faults on the slave's bus (drops, delays, corruption, spikes). Each
line hashes every cycle sample (k, t, both arms' state, command and torque reference, the extras), every captured
frame (id, data, timestamp, direction, flags) and the final simulator state (positions, speeds, controls, applied
forces, warm start, time, the actuators' targets, integrals and sensor readings), with the run's fault counts. Run it
before and after a change (and with KINOVA_BCIL_NATIVE=0 for the pure-Python simulator): the lines must match.
"""

from __future__ import annotations

import hashlib
import struct
import sys
from typing import Any

import can
import numpy as np

from kinova_bcil.config import TransportConfig, default_arm, default_loop, paper_calibration, paper_gains
from kinova_bcil.errors import SafetyError
from kinova_bcil.tasks.operator import OperatorConfig
from kinova_bcil.tasks.rig import Rig
from kinova_bcil.tasks.session import ControlSetup
from kinova_bcil.types import CycleSample

FAULTS = {"drop_rate": 0.01, "delay_rate": 0.01, "delay_cycles": [1, 2], "corrupt_rate": 0.005,
          "spike_rate": 0.005, "seed": 3}


def _arr(h: Any, a: Any) -> None:
    h.update(np.ascontiguousarray(np.asarray(a, dtype=np.float64)).tobytes())


def run(seconds: float, capture: bool, faults: dict[str, Any] | None = None, full_extras: bool = False) -> str:
    """One run's fingerprint line."""
    setup = ControlSetup(paper_gains(), paper_calibration(), default_loop(), default_arm())
    caps: dict[str, list[can.Message]] = {"master": [], "slave": []}
    hs = hashlib.sha256()
    n = 0

    def listener(s: CycleSample) -> None:
        nonlocal n
        n += 1
        hs.update(struct.pack("<qd", s.k, s.t))
        for a in (s.master, s.slave):
            st = a.state
            for x in (st.theta, st.dtheta, st.tau, st.tau_raw, a.cmd, a.tau_ref):
                _arr(hs, x)
        for k in sorted(s.extras):
            hs.update(k.encode())
            hs.update(struct.pack("<d", s.extras[k]))

    def kwargs(ch: str) -> dict[str, Any]:
        kw: dict[str, Any] = {"capture": caps[ch]} if capture else {}
        if faults and ch == "slave":
            kw["faults"] = faults
        return kw

    stop = None
    counts: dict[str, int] | None = None
    rig = Rig.simulated(setup, 0.50, OperatorConfig(),
                        master=TransportConfig(channel="master", kwargs=kwargs("master")),
                        slave=TransportConfig(channel="slave", kwargs=kwargs("slave")))
    w = rig.world
    assert w is not None
    try:
        r = rig.teleop(seconds, listeners=[listener], full_extras=full_extras)
        counts = {k: v for k, v in r.faults.items() if v}
    except SafetyError as e:
        stop = str(e)
    hst = hashlib.sha256()
    for arm in (w.master, w.slave):
        assert arm is not None
        d = arm.data
        for x in (d.qpos, d.qvel, d.act, d.ctrl, d.qfrc_applied, d.qacc_warmstart, [d.time], arm.position_targets,
                  arm._pos_integral, arm._tau_raw):
            _arr(hst, x)
    hf = hashlib.sha256()
    frames = 0
    for ch in ("master", "slave"):
        for f in caps[ch]:
            frames += 1
            hf.update(struct.pack("<IdBBBB", f.arbitration_id, f.timestamp, f.is_rx, f.is_fd, f.is_error_frame,
                                  f.is_extended_id))
            hf.update(bytes(f.data))
            hf.update(str(f.channel).encode())
    rig.close()
    return (f"samples {n} {hs.hexdigest()[:16]}  state {hst.hexdigest()[:16]}  frames {frames} "
            f"{hf.hexdigest()[:16]}  stop {stop}  faults {counts}")


def main() -> None:
    seconds = float(sys.argv[1]) if len(sys.argv) > 1 else 15.0
    print("plain   ", run(seconds, capture=False))
    print("capture ", run(seconds, capture=True, full_extras=True))
    print("faults  ", run(min(seconds, 5.0), capture=True, faults=FAULTS))


if __name__ == "__main__":
    main()
