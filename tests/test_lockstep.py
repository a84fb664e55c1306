"""Fingerprints of lock-step teleoperation runs, to show a speed change leaves a run the same to the bit.

The tests: a run is the same to the bit when run again (faults and all), with its buses captured, and on the pure-Python
simulator. Before and after a change, print the fingerprints and compare them:

    python tests/test_lockstep.py [SECONDS]     # default 15 s; prints three lines of hashes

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
import pytest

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


def run(seconds: float, capture: bool, faults: dict[str, Any] | None = None, full_extras: bool = False
        ) -> dict[str, Any]:
    """One run's fingerprint: the hashes of its samples, the final simulator state and the frames, with counts."""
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
                  arm.actuators.position.integral, arm.actuators.tau_raw):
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
    return {"samples": (n, hs.hexdigest()[:16]), "state": hst.hexdigest()[:16], "frames": (frames, hf.hexdigest()[:16]),
            "stop": stop, "faults": counts}


def line(f: dict[str, Any]) -> str:
    return (f"samples {f['samples'][0]} {f['samples'][1]}  state {f['state']}  frames {f['frames'][0]} "
            f"{f['frames'][1]}  stop {f['stop']}  faults {f['faults']}")


SECONDS = 0.5  # s of the tests' runs: the start of the reach toward the desk, 500 cycles of both arms


def test_a_run_with_faults_is_the_same_to_the_bit_run_again() -> None:
    """No state leaks from one run into the next (registry, random streams, caches): faults, frames and all."""
    first = run(SECONDS, capture=True, faults=FAULTS, full_extras=True)
    assert first["samples"][0] == 500 and first["frames"][0] > 4 * 500 and first["faults"]
    assert run(SECONDS, capture=True, faults=FAULTS, full_extras=True) == first


def test_capturing_the_buses_changes_nothing_of_the_run() -> None:
    """The capture only listens: the same samples and final state as the plain, fast path's."""
    plain, captured = run(SECONDS, capture=False), run(SECONDS, capture=True)
    assert plain["frames"][0] == 0 < captured["frames"][0]
    assert (captured["samples"], captured["state"], captured["stop"]) == (plain["samples"], plain["state"], None)


def test_the_python_simulator_runs_the_compiled_ones_run(monkeypatch: pytest.MonkeyPatch) -> None:
    """KINOVA_BCIL_NATIVE=0 (no compiler, or switched off) gives the run of the compiled path to the bit."""
    from kinova_bcil.drivers.sim import native

    if native.find_compiler() is None:
        pytest.skip("no C compiler to build the native part")
    monkeypatch.setenv("KINOVA_BCIL_NATIVE", "1")
    compiled = run(SECONDS, capture=True, faults=FAULTS)
    monkeypatch.setenv("KINOVA_BCIL_NATIVE", "0")
    assert run(SECONDS, capture=True, faults=FAULTS) == compiled


def main() -> None:
    seconds = float(sys.argv[1]) if len(sys.argv) > 1 else 15.0
    print("plain   ", line(run(seconds, capture=False)))
    print("capture ", line(run(seconds, capture=True, full_extras=True)))
    print("faults  ", line(run(min(seconds, 5.0), capture=True, faults=FAULTS)))


if __name__ == "__main__":
    main()
