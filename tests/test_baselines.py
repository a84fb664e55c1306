"""The conventional-IL baseline: slave-only training targets, and play in position form without the force channel."""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from kinova_bcil.config import DataConfig, default_arm, default_loop, paper_calibration, paper_gains
from kinova_bcil.learning.dataset import prepare
from kinova_bcil.tasks.baselines import slave_only
from kinova_bcil.tasks.experiment import play_run
from kinova_bcil.tasks.session import ControlSetup
from kinova_bcil.types import CycleSample


class Still:
    """A predictor that always names the same master response: a fixed target a little off the start."""

    def __init__(self, theta: np.ndarray) -> None:
        self.theta = theta

    def reset(self) -> None:
        pass

    def step(self, theta_s: np.ndarray, dtheta_s: np.ndarray, tau_s: np.ndarray
             ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        return self.theta.copy(), np.zeros(6), np.full(6, 3.0)


def _play(force_channel: bool) -> list[CycleSample]:
    setup = ControlSetup(paper_gains(), paper_calibration(), default_loop(), default_arm())
    samples: list[CycleSample] = []
    start = play_run(setup, 0.5, 0.002, predictor=Still(np.zeros(6))).trace.theta_s[0]  # where the arm starts
    target = start + np.array([0.0, 0.01, -0.01, 0.0, 0.0, 0.0])
    play_run(setup, 0.5, 0.3, predictor=Still(target), blend_in=0.0, force_channel=force_channel,
             listeners=[samples.append])
    return samples


def test_position_form_drops_the_force_channel_and_keeps_the_law_otherwise() -> None:
    g, cal = paper_gains(), paper_calibration()
    jkp, jkd, kf = cal.arr("inertia") * g.arr("kp"), cal.arr("inertia") * g.arr("kd"), g.arr("kf")
    for force_channel in (False, True):
        samples = _play(force_channel)
        assert len(samples) == 300
        for s in samples[25:]:  # past the first network period's start-up
            m, sl = s.master.state, s.slave.state
            pd = jkp * (m.theta - sl.theta) + jkd * (m.dtheta - sl.dtheta)
            if force_channel:  # the predicted torque reaches the law: tau_m_hat = 3 Nm
                np.testing.assert_allclose(m.tau, 3.0)
                np.testing.assert_allclose(s.slave.tau_ref, pd - kf * (m.tau + sl.tau), atol=1e-9)
            else:  # position form: the torque it uses is -tau_s, so the force term is exactly nothing
                assert np.array_equal(m.tau + sl.tau, np.zeros(6))
                np.testing.assert_allclose(s.slave.tau_ref, pd, atol=1e-9)


def test_slave_only_episodes_teach_the_slaves_own_next_response() -> None:
    rng = np.random.default_rng(0)
    n = 400

    def arm() -> SimpleNamespace:
        return SimpleNamespace(theta=rng.normal(size=(n, 6)), dtheta=rng.normal(size=(n, 6)),
                               tau=rng.normal(size=(n, 6)))

    eps = [SimpleNamespace(name=f"ep{i}", time=np.arange(n) * 1e-3, master=arm(), slave=arm(), attrs={})
           for i in range(2)]
    cfg = DataConfig(window=5, stride=5, val_episodes=0)
    p = prepare(slave_only(eps), cfg)
    x, y = p.x_norm.inverse(p.train.x), p.y_norm.inverse(p.train.y)
    f = cfg.factor
    s0 = np.concatenate([eps[0].slave.theta, eps[0].slave.dtheta, eps[0].slave.tau], axis=1)
    # series 0 of episode 0: inputs slave[0, f, 2f, ...], targets slave[f, 2f, ...]; no master anywhere
    k = (n - f - 1) // f + 1
    np.testing.assert_allclose(x[:k], s0[0:k * f:f], atol=1e-9)
    np.testing.assert_allclose(y[:k], s0[f:(k + 1) * f:f], atol=1e-9)
    assert slave_only(eps)[0].name == "ep0" and slave_only(eps)[0].master is eps[0].slave
    with pytest.raises(AttributeError):
        slave_only(eps)[0].master = None  # type: ignore[misc]
