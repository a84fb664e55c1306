"""The real arms' control periods on the simulator: 4 ms (RS-485) and 10 ms (the API), with the paper's gains.

The same checks as at 1 ms (tests/test_teleop.py): free motion settles, steady pressing balances the forces, a
full mopping run is stable and mops; and record, train and play run at those periods (the network's 20 ms step is
then 5 or 2 control periods)."""

from __future__ import annotations

from pathlib import Path

import h5py
import numpy as np
import pytest
from click.testing import CliRunner

from kinova_bcil.cli.main import cli
from kinova_bcil.config import (
    ArmConfig,
    LoopConfig,
    TransportConfig,
    default_arm,
    default_path,
    load_yaml,
    paper_calibration,
    paper_gains,
)
from kinova_bcil.drivers.sim import registry
from kinova_bcil.drivers.sim.config import SimConfig
from kinova_bcil.tasks.metrics import mopping_metrics
from kinova_bcil.tasks.mopping import build_world, sim_timing
from kinova_bcil.tasks.operator import OperatorConfig
from kinova_bcil.tasks.session import ControlSetup, host_gravity, run_teleop
from kinova_bcil.types import CycleSample

LOOPS = {0.004: "loop_rs485_4ms.yaml", 0.01: "loop_api_10ms.yaml"}


def _setup(T: float, mop_length: float) -> ControlSetup:
    """The period's loop config, and the host's gravity models (the slave with its mop) as `bcil teleop` has them."""
    loop = load_yaml(default_path(LOOPS[T]), LoopConfig)
    assert loop.control_period == T and loop.decimation == round(0.02 / T)
    return ControlSetup(paper_gains(), paper_calibration(), loop, default_arm(),
                        host_gravity("slave", mop_length, "master"))


class Log:
    def __init__(self) -> None:
        self.t: list[float] = []
        self.err: list[np.ndarray] = []
        self.fsum: list[np.ndarray] = []
        self.tau_s: list[np.ndarray] = []
        self.pad: list[float] = []
        self.xy: list[tuple[float, float]] = []

    def __call__(self, s: CycleSample) -> None:
        self.t.append(s.t)
        self.err.append(s.master.state.theta - s.slave.state.theta)
        self.fsum.append(s.master.state.tau + s.slave.state.tau)
        self.tau_s.append(s.slave.state.tau)
        self.pad.append(s.extras.get("pad_force", 0.0))
        self.xy.append((s.extras.get("pad_x", 0.0), s.extras.get("pad_y", 0.0)))


def _run(setup: ControlSetup, duration: float, log: Log, extras: object = None) -> None:
    r = run_teleop(TransportConfig(channel="master"), TransportConfig(channel="slave"), setup, duration,
                   listeners=[log], extras=extras)  # type: ignore[arg-type]
    assert r.completed, r.reason
    assert r.cycles == round(duration / setup.loop.control_period)


@pytest.mark.slow
@pytest.mark.parametrize("T", list(LOOPS))
def test_free_motion_settles(T: float) -> None:
    home = np.array(ArmConfig().home)
    registry.create("master", SimConfig(tool="none", initial_pose=(home + 0.02).tolist(), **sim_timing(T)))
    registry.create("slave", SimConfig(tool="mop", **sim_timing(T)))
    log = Log()
    _run(_setup(T, SimConfig().mop_length), 20.0, log)
    err = np.asarray(log.err)
    assert np.abs(err[0]).max() == pytest.approx(0.02, abs=1e-3)
    assert np.abs(err).max() < 0.021  # no overshoot beyond the initial offset: no ringing up
    assert np.abs(err[-1]).max() < 1e-3, err[-1]
    print(f"T={T * 1e3:g} ms free motion: |err| start {np.abs(err[0]).max():.4f}, max {np.abs(err).max():.4f}, "
          f"after 20 s {np.abs(err[-1]).max():.2e} rad")


@pytest.mark.slow
@pytest.mark.parametrize("T", list(LOOPS))
def test_steady_pressing_balances_forces(T: float) -> None:
    op = OperatorConfig(approach_time=12.0, settle_time=44.0, n_strokes=0)
    w = build_world(0.50, op, control_period=T)
    log = Log()
    try:
        _run(_setup(T, 0.50), op.strokes_start, log, w.extras)
    finally:
        w.release()
    assert log.pad[-1] > 3.0
    tau_s, fsum = log.tau_s[-1], log.fsum[-1]
    loaded = np.abs(tau_s) > 0.5
    assert loaded[1] and loaded[2]
    assert np.all(np.abs(fsum[loaded]) < 0.02 * np.abs(tau_s[loaded])), (fsum, tau_s)
    assert np.abs(log.err[-1]).max() < 1e-3
    print(f"T={T * 1e3:g} ms pressing: pad {log.pad[-1]:.2f} N, |tau_m+tau_s|/|tau_s| on loaded joints "
          f"{np.flatnonzero(loaded).tolist()}: {np.round(np.abs(fsum[loaded]) / np.abs(tau_s[loaded]), 4).tolist()}, "
          f"|err| {np.abs(log.err[-1]).max():.1e} rad")


@pytest.mark.slow
@pytest.mark.parametrize("T", list(LOOPS))
def test_a_mopping_run_is_stable_and_mops(T: float) -> None:
    op = OperatorConfig()
    w = build_world(0.505, op, control_period=T)
    log = Log()
    try:
        _run(_setup(T, 0.505), 60.0, log, w.extras)
    finally:
        w.release()
    assert np.all(np.isfinite(log.err)) and np.abs(log.err).max() < 0.05
    m = mopping_metrics(np.asarray(log.t), np.asarray(log.pad), np.asarray(log.xy),
                        (op.strokes_start, op.strokes_start + 4 * op.stroke_period))
    assert m.contact_share >= 0.90, m
    assert m.excess_events == 0 and m.stroke_length > 0.06, m
    print(f"T={T * 1e3:g} ms mopping 60 s, L=0.505 m: max |err| {np.abs(log.err).max():.4f} rad, contact "
          f"{100 * m.contact_share:.1f}%, force mean {m.force_mean:.1f} N peak {m.force_peak:.1f} N, stroke "
          f"{m.stroke_length:.3f} m, excess events {m.excess_events}")


@pytest.mark.parametrize("T", list(LOOPS))
def test_record_train_play_at_the_period(T: float, tmp_path: Path) -> None:
    loop = str(default_path(LOOPS[T]))
    data, model = tmp_path / "d.h5", tmp_path / "m"
    run = CliRunner().invoke
    r = run(cli, ["record", "--out", str(data), "--episodes", "2", "--mop-length", "0.46:0.55", "--duration", "4",
                  "--loop", loop, "--quiet"])
    assert r.exit_code == 0, r.output
    with h5py.File(data, "r") as f:
        t = f["episodes/ep_0000/time"][:]
        assert len(t) == round(4 / T)
        np.testing.assert_allclose(np.diff(t), T, rtol=0, atol=1e-9)
        assert float(f["episodes/ep_0000"].attrs["control_period"]) == T
    r = run(cli, ["train", str(data), "--out", str(model), "--epochs", "1", "--hidden", "16", "--layers", "1",
                  "--window", "50", "--stride", "25", "--val-episodes", "1", "--quiet"])
    assert r.exit_code == 0, r.output
    r = run(cli, ["play", str(model), "--duration", "3", "--mop-length", "0.5", "--loop", loop])
    assert r.exit_code == 0, r.output
    assert f"{round(3 / T)} cycles" in r.output
    print(f"T={T * 1e3:g} ms record/train/play: {len(t)} samples an episode, network step = "
          f"{round(0.02 / T)} periods; play ran {round(3 / T)} cycles")
