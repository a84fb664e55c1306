"""Four-channel bilateral teleoperation on the simulated pair, checked against analytic and ground-truth answers."""

from __future__ import annotations

import json
from dataclasses import dataclass, field

import numpy as np
import pytest
from click.testing import CliRunner

from kinova_bcil.cli.main import cli
from kinova_bcil.config import ArmConfig, TransportConfig, default_arm, default_loop, paper_calibration, paper_gains
from kinova_bcil.drivers.sim import registry
from kinova_bcil.drivers.sim.config import SimConfig
from kinova_bcil.tasks.metrics import mopping_metrics
from kinova_bcil.tasks.mopping import build_world
from kinova_bcil.tasks.operator import OperatorConfig
from kinova_bcil.tasks.session import ControlSetup, run_teleop
from kinova_bcil.types import CycleSample

T = 0.001


@dataclass
class Log:
    """Every cycle's sample, plus the simulators' true joint velocities."""

    every: int = 1
    t: list[float] = field(default_factory=list)
    th_m: list[np.ndarray] = field(default_factory=list)
    th_s: list[np.ndarray] = field(default_factory=list)
    tau_m: list[np.ndarray] = field(default_factory=list)
    tau_s: list[np.ndarray] = field(default_factory=list)
    cmd_m: list[np.ndarray] = field(default_factory=list)
    cmd_s: list[np.ndarray] = field(default_factory=list)
    v_m: list[np.ndarray] = field(default_factory=list)
    v_s: list[np.ndarray] = field(default_factory=list)
    pad_force: list[float] = field(default_factory=list)
    pad_xy: list[tuple[float, float]] = field(default_factory=list)

    def __call__(self, s: CycleSample) -> None:
        if s.k % self.every:
            return
        self.t.append(s.t)
        self.th_m.append(s.master.state.theta)
        self.th_s.append(s.slave.state.theta)
        self.tau_m.append(s.master.state.tau)
        self.tau_s.append(s.slave.state.tau)
        self.cmd_m.append(s.master.cmd)
        self.cmd_s.append(s.slave.cmd)
        m, sl = registry.get("master"), registry.get("slave")
        assert m is not None and sl is not None
        self.v_m.append(m.qvel)
        self.v_s.append(sl.qvel)
        self.pad_force.append(s.extras.get("pad_force", 0.0))
        self.pad_xy.append((s.extras.get("pad_x", 0.0), s.extras.get("pad_y", 0.0)))

    def a(self, name: str) -> np.ndarray:
        return np.asarray(getattr(self, name))


def _setup(mode: str = "velocity") -> ControlSetup:
    g = paper_gains()
    g.mode = mode  # type: ignore[assignment]
    return ControlSetup(g, paper_calibration(), default_loop(), default_arm())


def _run(setup: ControlSetup, duration: float, log: Log, extras: object = None) -> None:
    r = run_teleop(
        TransportConfig(channel="master"),
        TransportConfig(channel="slave"),
        setup,
        duration,
        listeners=[log],
        extras=extras,  # type: ignore[arg-type]
    )
    assert r.completed, r.reason


@pytest.mark.slow
@pytest.mark.parametrize("mode", ["velocity", "position", "torque"])
def test_free_motion_position_error_settles(mode: str) -> None:
    home = np.array(ArmConfig().home)
    registry.create("master", SimConfig(tool="none", initial_pose=(home + 0.02).tolist()))
    registry.create("slave", SimConfig(tool="mop"))
    log = Log(every=100)
    _run(_setup(mode), 20.0, log)
    err = log.a("th_m") - log.a("th_s")
    assert np.abs(err[0]).max() == pytest.approx(0.02, abs=1e-3)
    assert np.abs(err[-1]).max() < 1e-3, err[-1]


def _independent_error_model(log: Log, setup: ControlSetup) -> np.ndarray:
    """theta_m - theta_s from eq. (2)-(7) alone, in a few lines of state space.

    Subtracting the slave's law from the master's, the force term Kf (tau_m + tau_s) cancels:
        M du/dt + D u = -2 J (Kp e + Kd de_hat),   de/dt = u + delta,
    with u = dtheta_cmd_m - dtheta_cmd_s, de_hat the pseudo-derivative (g) of e, and delta the arms' measured
    velocity-tracking error (true velocity - command), the only thing the law does not decide.
    """
    g = setup.gains
    J, kp, kd, M = setup.calibration.arr("inertia"), g.arr("kp"), g.arr("kd"), g.arr("M")
    delta = (log.a("v_m") - log.a("cmd_m")) - (log.a("v_s") - log.a("cmd_s"))
    e = (log.a("th_m") - log.a("th_s"))[0].copy()
    x_pd = e.copy()  # pseudo-derivative state: low-passed e
    u = (log.a("cmd_m") - log.a("cmd_s"))[0].copy()
    out = [e.copy()]
    for k in range(1, len(delta)):
        de_hat = g.g * (e - x_pd)
        x_pd += T * g.g * (e - x_pd)
        u += T * (-2 * J * (kp * e + kd * de_hat) - g.omega * M * u) / M
        e = e + T * (u + delta[k])
        out.append(e.copy())
    return np.asarray(out)


@pytest.mark.slow
def test_stroke_position_error_follows_the_linear_model_and_force_is_felt() -> None:
    op = OperatorConfig(approach_time=6.0, settle_time=3.0, n_strokes=2, stroke_period=8.0)
    w = build_world(0.50, op)
    log = Log()
    setup = _setup()
    _run(setup, op.duration, log, w.extras)
    t = log.a("t")
    model = _independent_error_model(log, setup)
    err = log.a("th_m") - log.a("th_s")
    strokes = t >= op.strokes_start
    for j in range(6):
        rms = np.sqrt(np.mean(err[strokes, j] ** 2))
        if rms < 1e-5:
            continue  # a joint the strokes do not move
        mismatch = np.sqrt(np.mean((model[strokes, j] - err[strokes, j]) ** 2))
        assert mismatch < 0.10 * rms, (j, mismatch, rms)
    # The operator feels the desk: on the pressing joints the master's mean torque mirrors the slave's, and on
    # the elbow (the joint the pressing loads most) so does its variation. The rest of tau_m + tau_s is what
    # drives the strokes: with Table II the force channel moves the shoulder only Kf/(M w) = 3.3 mrad/s per Nm.
    tau_m, tau_s = log.a("tau_m")[strokes], log.a("tau_s")[strokes]
    for j in (1, 2):
        assert abs(tau_m[:, j].mean() + tau_s[:, j].mean()) < 0.3 * abs(tau_s[:, j].mean())
    assert np.corrcoef(tau_m[:, 2], -tau_s[:, 2])[0, 1] > 0.9
    rms_sum = np.sqrt(np.mean((tau_m + tau_s) ** 2, axis=0))
    print("rms of tau_m + tau_s during strokes per joint (Nm):", np.round(rms_sum, 3))


@pytest.mark.slow
@pytest.mark.parametrize("mode", ["velocity", "position", "torque"])
def test_steady_pressing_balances_forces_and_positions(mode: str) -> None:
    # The operator reaches its posture (pad 5 mm above the desk) in 12 s, as in a demonstration, then presses; with
    # Table II's slow coupling the pair touches down at about 20 s, then rings down (period ~20 s) for 30 s more.
    op = OperatorConfig(approach_time=12.0, settle_time=44.0, n_strokes=0)
    w = build_world(0.50, op)
    log = Log(every=10)
    _run(_setup(mode), op.strokes_start, log, w.extras)
    assert log.pad_force[-1] > 3.0  # the pad is pressed on the desk
    tau_s, fsum = log.a("tau_s")[-1], (log.a("tau_m") + log.a("tau_s"))[-1]
    loaded = np.abs(tau_s) > 0.5
    assert loaded[1] and loaded[2]
    assert np.all(np.abs(fsum[loaded]) < 0.02 * np.abs(tau_s[loaded])), (fsum, tau_s)
    assert np.abs((log.a("th_m") - log.a("th_s"))[-1]).max() < 1e-3


@pytest.mark.slow
@pytest.mark.parametrize("length", [0.46, 0.505, 0.55])
def test_every_mop_length_is_stable_and_mops(length: float) -> None:
    op = OperatorConfig()
    assert op.duration >= 58.0
    w = build_world(length, op)
    log = Log(every=5)
    _run(_setup(), 60.0, log, w.extras)
    t = log.a("t")
    assert np.all(np.isfinite(log.a("th_s"))) and np.abs(log.a("th_m") - log.a("th_s")).max() < 0.05
    m = mopping_metrics(
        t, log.a("pad_force"), log.a("pad_xy"), (op.strokes_start, op.strokes_start + 4 * op.stroke_period)
    )
    assert m.contact_share >= 0.90, m
    assert m.excess_events == 0 and m.stroke_length > 0.06, m


def test_bcil_teleop_cli_runs_and_prints_the_summary() -> None:
    r = CliRunner().invoke(cli, ["teleop", "--duration", "2", "--mop-length", "0.5", "--quiet"])
    assert r.exit_code == 0, r.output
    assert "work_p99_us" in r.output and "rms tau_m+tau_s Nm" in r.output and "2000 cycles" in r.output
    bad = CliRunner().invoke(cli, ["teleop", "--duration", "1", "--gains", "/no/such.yaml"])
    assert bad.exit_code != 0 and "no such file" in bad.output


def test_position_error_rms_is_the_rms_over_the_window_only() -> None:
    from kinova_bcil.tasks.metrics import position_error_rms

    t = np.arange(0, 20, 0.001)
    theta_s = np.tile(np.linspace(0, 1, 6), (len(t), 1))
    amp = np.array([1e-3, 2e-3, 0, 5e-3, 1e-2, 3e-3])
    # a sine of whole periods inside [5, 15) s, a large offset outside that must not count
    theta_m = theta_s + np.where(((t >= 5) & (t < 15))[:, None], amp * np.sin(2 * np.pi * 0.5 * t)[:, None], 1.0)
    rms = position_error_rms(t, theta_m, theta_s, (5.0, 15.0))
    np.testing.assert_allclose(rms, amp / np.sqrt(2), rtol=1e-3, atol=1e-12)
    assert np.all(np.isnan(position_error_rms(t, theta_m, theta_s, (30.0, 40.0))))


class _HoldStill:
    """A predictor of a master that stays where the slave started, with its forces balanced."""

    def __init__(self) -> None:
        self.theta0: np.ndarray | None = None

    def reset(self) -> None:
        self.theta0 = None

    def step(self, theta_s: np.ndarray, dtheta_s: np.ndarray, tau_s: np.ndarray
             ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        if self.theta0 is None:
            self.theta0 = theta_s.copy()
        return self.theta0.copy(), np.zeros(6), -np.asarray(tau_s)


@pytest.mark.slow
def test_shared_control_moves_the_slave_by_the_policys_share(tmp_path) -> None:  # type: ignore[no-untyped-def]
    # DAgger recording: with share 0 the run is teleoperation's to the bit; with the whole share the slave follows a
    # policy that holds still while the operator reaches with the master, and the file says who led it
    import h5py

    from kinova_bcil.tasks.cycles import ShareSchedule
    from kinova_bcil.tasks.record import RecordPlan, record_simulated

    op = OperatorConfig()
    moved = {}
    # "reach": the policy's whole share for 2 s (the reach), then a 0.5 s ramp to none of it
    runs: tuple[tuple[str, float | ShareSchedule | None], ...] = (
        ("teleop", None), ("share0", 0.0), ("share1", 1.0), ("reach", ShareSchedule(0.0, 1.0, 2.0, 0.5)))
    for name, share in runs:
        plan = RecordPlan(out=tmp_path / f"{name}.h5", episodes=1, mop_lengths=[0.5], duration=4.0,
                          operators=[op], shared=None if share is None else (_HoldStill(), share, "hold-still"))
        (rep,) = record_simulated(plan, _setup(), TransportConfig(channel="master"), TransportConfig(channel="slave"))
        assert rep.completed
        with h5py.File(tmp_path / f"{name}.h5", "r") as f:
            ep = f["episodes/ep_0000"]
            moved[name] = {arm: ep[f"{arm}/theta"][()] for arm in ("master", "slave")}
            steady = share.steady if isinstance(share, ShareSchedule) else share
            assert ep.attrs.get("policy_share", -1.0) == (-1.0 if steady is None else steady)
            reach = ep.attrs.get("policy_share_reach")  # a list attribute is stored as JSON text
            assert (None if reach is None else json.loads(reach)) == ([1.0, 2.0, 0.5] if name == "reach" else None)
    for arm in ("master", "slave"):
        np.testing.assert_array_equal(moved["teleop"][arm], moved["share0"][arm])
        # while reaching, the scheduled run is the whole-share run to the bit
        np.testing.assert_array_equal(moved["reach"][arm][:1990], moved["share1"][arm][:1990])
    span = {k: {a: float(np.abs(v[a] - v[a][0]).max()) for a in v} for k, v in moved.items()}
    assert span["teleop"]["slave"] > 0.5 * span["teleop"]["master"] > 0.005, span
    assert span["share1"]["slave"] < 0.1 * span["share1"]["master"], span
    # after the ramp the operator leads again: the slave closes on the master, where the whole-share one does not
    gap = {k: float(np.abs(v["master"][-1] - v["slave"][-1]).max()) for k, v in moved.items()}
    assert gap["reach"] < 0.5 * gap["share1"], gap


def test_share_schedule_holds_ramps_and_refuses_bad_shares() -> None:
    from kinova_bcil.tasks.cycles import ShareSchedule

    s = ShareSchedule(0.5, 1.0, 12.0, 2.0)
    assert [s.at(t) for t in (0.0, 12.0, 13.0, 14.0, 50.0)] == [1.0, 1.0, 0.75, 0.5, 0.5]
    assert ShareSchedule(0.3).at(0.0) == ShareSchedule(0.3).at(99.0) == 0.3
    for bad in ((1.5,), (0.5, -0.1), (0.5, 1.0, -1.0), (0.5, 1.0, 1.0, 0.0)):
        with pytest.raises(ValueError, match=r"share|ramp"):
            ShareSchedule(*bad)
