"""Training phase and policy: augmentation, normaliser, learning a known causal map, checkpoints, backends, CLI."""

from __future__ import annotations

import json
import subprocess
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import h5py
import numpy as np
import pytest
import torch
from click.testing import CliRunner

from kinova_bcil.config import DataConfig, ModelConfig, TrainConfig
from kinova_bcil.errors import LearningError
from kinova_bcil.learning.dataset import (
    load_episodes,
    make_windows,
    phase_series,
    prepare,
    split_episodes,
)
from kinova_bcil.learning.model import BcilLSTM
from kinova_bcil.learning.normalize import MinMaxNormalizer
from kinova_bcil.learning.policy import Policy
from kinova_bcil.learning.trainer import Checkpoint, bf16_unavailable, channel_rms, evaluate, load_checkpoint, train

ROOT = Path(__file__).resolve().parent.parent


# --- synthetic episodes ------------------------------------------------------------------------------------------
@dataclass
class Arm:
    theta: np.ndarray
    dtheta: np.ndarray
    tau: np.ndarray


@dataclass
class Ep:
    name: str
    time: np.ndarray
    master: Arm
    slave: Arm
    attrs: dict[str, Any] = field(default_factory=dict)


DT = 0.001
DELAY = 40  # samples = 40 ms: longer than the 20 ms horizon, so master(t + 20 ms) is a causal function of the slave
TAU_F = 0.05  # s, first-order filter time constant


def split18(a: np.ndarray) -> Arm:
    return Arm(a[:, :6].copy(), a[:, 6:12].copy(), a[:, 12:].copy())


def synthetic_episodes(n: int, seconds: float, seed: int = 0) -> list[Ep]:
    """Slave: sums of six sinusoids per channel (0.2-2 Hz). Master: the slave delayed 40 ms, then low-passed."""
    rng = np.random.default_rng(seed)
    N = round(seconds / DT)
    t = np.arange(N) * DT
    alpha = DT / (TAU_F + DT)
    out = []
    for e in range(n):
        f = rng.uniform(0.2, 2.0, (6, 18))
        a = rng.uniform(0.2, 1.0, (6, 18))
        ph = rng.uniform(0, 2 * np.pi, (6, 18))
        s = (a[None] * np.sin(2 * np.pi * f[None] * t[:, None, None] + ph[None])).sum(1)
        d = np.vstack([np.repeat(s[:1], DELAY, 0), s[:-DELAY]])
        m = np.empty_like(d)
        m[0] = d[0]
        for i in range(1, N):
            m[i] = m[i - 1] + alpha * (d[i] - m[i - 1])
        out.append(Ep(f"ep_{e:04d}", t, split18(m), split18(s), {"control_period": DT}))
    return out


def write_h5(path: Path, eps: list[Ep], drop: str | None = None) -> Path:
    """An episode file in the recording schema (format kinova-bcil-episodes v1); `drop` leaves one dataset out."""
    from kinova_bcil.recording import schema

    with h5py.File(path, "w") as f:
        f.attrs["format"] = schema.FORMAT_NAME
        f.attrs["format_version"] = schema.FORMAT_VERSION
        root = f.create_group(schema.EPISODES_GROUP)
        for i, ep in enumerate(eps):
            g = root.create_group(schema.episode_name(i))
            n = ep.time.shape[0]
            g.attrs.update({"control_period": DT, "n_samples": n, "completed": True, "json_attrs": "[]"})
            g["time"] = ep.time
            for arm_name, arm in (("master", ep.master), ("slave", ep.slave)):
                for fld in schema.ARM_FIELDS:
                    if f"{arm_name}/{fld}" == drop:
                        continue
                    g[f"{arm_name}/{fld}"] = getattr(arm, fld) if hasattr(arm, fld) else np.zeros((n, 6))
    return path


SMALL = ModelConfig(hidden_size=32, num_layers=1)
DCFG = DataConfig(window=50, stride=10, val_episodes=2)
TCFG = TrainConfig(max_epochs=10, patience=5, lr=1e-2, precision="float32")  # the numerics checked in float32


@pytest.fixture(scope="module")
def episodes() -> list[Ep]:
    return synthetic_episodes(8, 8.0)


@pytest.fixture(scope="module")
def trained(episodes: list[Ep], tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Any]:
    out = tmp_path_factory.mktemp("model")
    res = train(episodes, out, SMALL, DCFG, TCFG, data_fingerprint="test")
    return out, res


# --- dataset -------------------------------------------------------------------------------------------------------
def test_phase_shift_augmentation_on_a_ramp() -> None:
    N, factor = 1000, 20
    ramp = np.arange(N, dtype=np.float64)[:, None] * np.ones((1, 18))
    series = phase_series(ramp, ramp + 0.5, factor)
    assert len(series) == factor
    for p, (x, y) in enumerate(series):
        # series p is the 20 ms grid starting at sample p; its target is exactly 20 samples (20 ms) later
        expected_len = (N - 1 - factor - p) // factor + 1
        assert x.shape == (expected_len, 18) and y.shape == x.shape
        assert np.array_equal(x[:, 0], np.arange(p, p + factor * expected_len, factor))
        assert np.all(np.diff(x[:, 0]) == factor)  # one network step = 20 control periods
        assert np.all(y[:, 0] - 0.5 - x[:, 0] == factor)
        assert y[-1, 0] - 0.5 <= N - 1  # the last target exists
    # every sample but the last 20 is the input of exactly one series
    inputs = np.sort(np.concatenate([x[:, 0] for x, _ in series]))
    assert np.array_equal(inputs, np.arange(N - factor))


def test_offset_targets_round_trip_to_the_master() -> None:
    """Offset mode: each target plus its own input gives back the master 20 ms later on angle and velocity, and
    the torque target is the master's own."""
    from kinova_bcil.learning.dataset import offset_master

    rng = np.random.default_rng(1)
    s, m, factor = rng.normal(size=(300, 18)), rng.normal(size=(300, 18)), 20
    for p, (x, y) in enumerate(phase_series(s, offset_master(s, m, factor), factor)):
        idx = np.arange(p, 300 - factor, factor)
        np.testing.assert_allclose(y[:, :12] + x[:, :12], m[idx + factor, :12], rtol=0, atol=1e-12)
        assert np.array_equal(y[:, 12:], m[idx + factor, 12:])


@pytest.mark.slow
def test_offset_policy_learns_the_causal_map_and_adds_the_slave_back(episodes: list[Ep], tmp_path: Path) -> None:
    """Trained on offsets, the policy still returns the master's absolute response (network output denormalised
    plus the slave's angle and velocity), its two backends agree, and it predicts the master better than the
    trivial master(t + 20 ms) = slave(t) does."""
    dcfg = DCFG.model_copy(update={"target": "offset"})
    res = train(episodes, tmp_path / "m", SMALL, dcfg, TCFG)
    ck = load_checkpoint(tmp_path / "m")
    assert ck.data_cfg.target == "offset"
    ep = episodes[-1]
    xs = np.hstack([ep.slave.theta, ep.slave.dtheta, ep.slave.tau])[::20]
    ms = np.hstack([ep.master.theta, ep.master.dtheta, ep.master.tau])[::20]
    fast, torch_ = _drive(Policy.load(tmp_path / "m"), xs), _drive(Policy.load(tmp_path / "m", backend="torch"), xs)
    np.testing.assert_allclose(fast, torch_, atol=1e-4)
    model = ck.model.eval()
    with torch.inference_mode():
        yn, _ = model(torch.from_numpy(ck.x_norm.transform(xs)).float()[None], model.zero_state(1))
    manual = ck.y_norm.inverse(yn[0].double().numpy())
    manual[:, :12] += xs[:, :12]
    np.testing.assert_allclose(fast, manual, atol=1e-4)
    err = np.mean((fast[:-1] - ms[1:]) ** 2, axis=0)
    trivial = np.mean((xs[:-1] - ms[1:]) ** 2, axis=0)
    assert np.all(err[:12] < 0.5 * trivial[:12]), (err[:12], trivial[:12])
    # offsets are the hard part of the target (the absolute part is the input): a model that learnt nothing scores
    # their variance; measured with this seed, 0.020 against 0.114
    val = prepare(episodes, dcfg).val
    assert val is not None and res.best_val < 0.3 * float(np.mean(np.var(val.y, axis=0))), res.best_val


def test_windows_never_span_two_series() -> None:
    a = [(np.full((30, 18), i, dtype=float), np.full((30, 18), i, dtype=float)) for i in range(3)]
    ws = make_windows(a, window=10, stride=5)
    assert len(ws) == 3 * 5  # starts 0, 5, 10, 15, 20 in each series of 30
    x, _ = ws.batch(np.arange(len(ws)))
    assert x.shape == (15, 10, 18)
    assert np.all(x.min(axis=(1, 2)) == x.max(axis=(1, 2)))


def test_split_is_by_episode(episodes: list[Ep]) -> None:
    tr, va = split_episodes(8, val_episodes=2, seed=3)
    assert len(va) == 2 and len(tr) == 6 and not set(tr) & set(va)
    assert split_episodes(5, val_fraction=0.1)[1].size == 1  # a positive fraction holds out at least one
    with pytest.raises(LearningError, match="cannot be split"):
        split_episodes(1, val_fraction=0.2)
    p = prepare(episodes, DCFG)
    assert not set(p.train_names) & set(p.val_names)
    assert p.val is not None and len(p.val) > 0


def test_normaliser_round_trip_and_zero_range() -> None:
    rng = np.random.default_rng(1)
    x = rng.normal(size=(500, 4)) * [1, 10, 0.1, 0]
    x[:, 3] = 7.0  # a constant channel
    for rng_name, (lo, hi) in (("-1..1", (-1, 1)), ("0..1", (0, 1))):
        n = MinMaxNormalizer.fit(x, rng_name)  # type: ignore[arg-type]
        xn = n.transform(x)
        assert np.allclose(xn[:, :3].min(0), lo) and np.allclose(xn[:, :3].max(0), hi)
        assert np.all(np.isfinite(xn)) and np.allclose(xn[:, 3], (lo + hi) / 2)
        assert np.allclose(n.inverse(xn), x, atol=1e-12)
        assert np.allclose(MinMaxNormalizer.from_dict(json.loads(json.dumps(n.to_dict()))).transform(x), xn)


def test_normaliser_fitted_on_training_episodes_only(episodes: list[Ep]) -> None:
    p = prepare(episodes, DCFG)
    train_eps = [e for e in episodes if e.name in p.train_names]
    s = np.concatenate([np.hstack([e.slave.theta, e.slave.dtheta, e.slave.tau]) for e in train_eps])
    assert np.allclose(p.x_norm.lo, s.min(0)) and np.allclose(p.x_norm.hi, s.max(0))


def test_bad_episode_fields_are_one_line() -> None:
    ep = synthetic_episodes(1, 1.0)[0]
    ep.slave.tau = ep.slave.tau[:, :5]
    with pytest.raises(LearningError, match=r"slave\.tau has shape"):
        prepare([ep, ep], DCFG)
    ep2 = synthetic_episodes(2, 1.0)
    ep2[0].master.theta[3, 2] = np.nan
    with pytest.raises(LearningError, match="NaN"):
        prepare(ep2, DCFG)
    with pytest.raises(LearningError, match="too short"):
        prepare(synthetic_episodes(2, 0.5), DataConfig(window=200, val_episodes=1))


# --- learning ------------------------------------------------------------------------------------------------------
def test_small_model_learns_the_causal_map(episodes: list[Ep], trained: tuple[Path, Any]) -> None:
    """Master = slave delayed 40 ms and low-passed (50 ms): exactly predictable 20 ms ahead from the slave's past.

    Bounds: the validation MSE must be under 1/4 of the MSE of the trivial predictor "master(t + 20 ms) = slave(t)"
    (which lags by 60 ms plus the filter) and under 5 % of the target's variance (a model that learnt nothing scores
    about the variance). Measured with this seed: about 0.004 vs baseline 0.032 and variance 0.127.
    """
    _, res = trained
    p = prepare(episodes, DCFG)
    assert p.val is not None
    baseline = float(np.mean((p.y_norm.transform(p.x_norm.inverse(p.val.x)) - p.val.y) ** 2))
    variance = float(np.mean(np.var(p.val.y, axis=0)))
    assert res.best_val < 0.25 * baseline, (res.best_val, baseline)
    assert res.best_val < 0.05 * variance, (res.best_val, variance)
    rows = (trained[0] / "metrics.csv").read_text().splitlines()
    assert rows[0].startswith("epoch,train_mse,val_mse") and len(rows) == 1 + res.epochs_run


def test_training_is_repeatable_and_resume_continues_the_same_run(episodes: list[Ep], tmp_path: Path) -> None:
    tiny = ModelConfig(hidden_size=16, num_layers=1)
    eps = episodes[:4]
    dcfg = DataConfig(window=50, stride=25, val_episodes=1)
    a = train(eps, tmp_path / "a", tiny, dcfg, TrainConfig(max_epochs=3, lr=1e-2, precision="float32"))
    b = train(eps, tmp_path / "b", tiny, dcfg, TrainConfig(max_epochs=3, lr=1e-2, precision="float32"))
    assert [r["train_mse"] for r in a.history] == [r["train_mse"] for r in b.history]
    assert [r["val_mse"] for r in a.history] == [r["val_mse"] for r in b.history]
    c = train(eps, tmp_path / "c", tiny, dcfg, TrainConfig(max_epochs=2, lr=1e-2, precision="float32"))
    assert c.epochs_run == 2
    c2 = train(eps, tmp_path / "c", tiny, dcfg, TrainConfig(max_epochs=3, lr=1e-2, precision="float32"), resume=True)
    assert c2.epochs_run == 1
    assert [r["val_mse"] for r in c2.history] == [r["val_mse"] for r in a.history]


def test_a_trainer_alone_writes_nothing_and_learns_what_train_does(tmp_path: Path,
                                                                    monkeypatch: pytest.MonkeyPatch) -> None:
    """A Trainer without callbacks leaves no file, and ends with the very weights train() saves in last.pt; a
    callback sees each hook in order: the start, per epoch its start, batch 0 (drawn) to n, its end; the end."""
    from kinova_bcil.learning.training import Callback, RunConfig, Trainer

    tiny, dcfg = ModelConfig(hidden_size=8, num_layers=1), DataConfig(window=20, stride=10, val_episodes=1)
    tcfg = TrainConfig(max_epochs=2, lr=1e-2, batch_size=30, precision="float32")
    eps = synthetic_episodes(3, 2.0)
    res = train(eps, tmp_path / "m", tiny, dcfg, tcfg)

    class Record(Callback):
        def __init__(self) -> None:
            self.seen: list[tuple[Any, ...]] = []

        def on_train_start(self, trainer: Trainer) -> None:
            self.seen.append(("start", trainer.epoch))

        def on_epoch_start(self, trainer: Trainer) -> None:
            self.seen.append(("epoch", trainer.epoch))

        def on_batch(self, trainer: Trainer, done: int, total: int) -> None:
            self.seen.append(("batch", done, total))

        def on_epoch_end(self, trainer: Trainer, row: dict[str, float], improved: bool) -> None:
            self.seen.append(("end", row["epoch"], row is trainer.history[-1]))

        def on_train_end(self, trainer: Trainer) -> None:
            self.seen.append(("done", trainer.epoch))

    empty = tmp_path / "cwd"
    empty.mkdir()
    monkeypatch.chdir(empty)
    data = prepare(eps, dcfg)
    rec = Record()
    t = Trainer(RunConfig(tiny, dcfg, tcfg, torch.device("cpu"), "float32"), data, callbacks=[rec])
    t.fit()
    assert list(empty.iterdir()) == []
    n = -(-len(data.train) // tcfg.batch_size)  # windows in batches of 30, the last one short
    per_epoch = [("batch", i, n) for i in range(n + 1)]
    assert rec.seen == [("start", 0), ("epoch", 1), *per_epoch, ("end", 1, True), ("epoch", 2), *per_epoch,
                        ("end", 2, True), ("done", 2)]
    last = load_checkpoint(tmp_path / "m" / "last.pt").model.state_dict()
    assert all(torch.equal(v, last[k]) for k, v in t.model.state_dict().items())
    assert [r["val_mse"] for r in t.history] == [r["val_mse"] for r in res.history]


@pytest.mark.skipif(bf16_unavailable("cpu") is not None,
                    reason=f"oneDNN cannot run a bf16 LSTM on this CPU: {bf16_unavailable('cpu')}")
def test_bf16_training_is_repeatable(episodes: list[Ep], tmp_path: Path) -> None:
    """Split from the float32 test above so that it runs where bf16 runs (AVX-512 bf16 or AMX) and only there."""
    tiny = ModelConfig(hidden_size=16, num_layers=1)
    dcfg = DataConfig(window=50, stride=25, val_episodes=1)
    bf = [train(episodes[:4], tmp_path / f"bf{i}", tiny, dcfg, TrainConfig(max_epochs=1, precision="bf16"))
          for i in (0, 1)]
    assert bf[0].history[0]["val_mse"] == bf[1].history[0]["val_mse"]
    assert bf[0].precision == "bf16" and load_checkpoint(tmp_path / "bf0").precision == "bf16"


# --- checkpoints ---------------------------------------------------------------------------------------------------
def _drive(pol: Policy, xs: np.ndarray) -> np.ndarray:
    pol.reset()
    return np.array([np.concatenate(pol.step(x[:6], x[6:12], x[12:])) for x in xs])


def test_checkpoint_predicts_the_same_in_a_new_process(trained: tuple[Path, Any], episodes: list[Ep]) -> None:
    out, _ = trained
    xs = np.hstack([episodes[0].slave.theta, episodes[0].slave.dtheta, episodes[0].slave.tau])[::20][:30]
    here = _drive(Policy.load(out, backend="torch"), xs)
    code = (
        "import sys, json, numpy as np\n"
        "from kinova_bcil.learning.policy import Policy\n"
        "xs = np.array(json.loads(sys.stdin.read()))\n"
        f"p = Policy.load({str(out)!r}, backend='torch')\n"
        "print(json.dumps([np.concatenate(p.step(x[:6], x[6:12], x[12:])).tolist() for x in xs]))\n"
    )
    r = subprocess.run(
        [sys.executable, "-c", code],
        input=json.dumps(xs.tolist()),
        capture_output=True,
        text=True,
        cwd=ROOT,
        timeout=60,
        check=True,
    )
    there = np.array(json.loads(r.stdout))
    assert np.array_equal(here, there)


def test_checkpoint_of_another_schema_is_one_line(trained: tuple[Path, Any], tmp_path: Path) -> None:
    blob = torch.load(trained[0] / "best.pt", weights_only=True)
    for key, value, msg in (("schema", "someone-else", "schema is 'someone-else'"), ("version", 99, "version 99")):
        bad = dict(blob, **{key: value})
        p = tmp_path / f"{key}.pt"
        torch.save(bad, p)
        with pytest.raises(LearningError, match=msg) as ei:
            load_checkpoint(p)
        assert "\n" not in str(ei.value)
    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"not a checkpoint")
    with pytest.raises(LearningError, match=r"not a torch checkpoint \(not the zip archive torch.save writes\)"):
        load_checkpoint(junk)  # the unpickler's words (weights only, invalid load key) would mislead
    with pytest.raises(LearningError, match="no such checkpoint"):
        load_checkpoint(tmp_path / "missing")


# --- policy backends -----------------------------------------------------------------------------------------------
def _paper_size_checkpoint() -> Checkpoint:
    """The paper-size network with seeded random weights: backend agreement is about arithmetic, not training."""
    torch.manual_seed(0)
    model = BcilLSTM(ModelConfig()).eval()
    rng = np.random.default_rng(0)
    lo = rng.uniform(-3, 0, 18)
    norm = MinMaxNormalizer(lo=lo, hi=lo + rng.uniform(0.5, 5, 18))
    return Checkpoint.untrained(model, norm)


def test_backends_agree_with_the_plain_model_within_1e_5() -> None:
    ck = _paper_size_checkpoint()
    rng = np.random.default_rng(2)
    xn = rng.uniform(-1, 1, (40, 18))
    xs = ck.x_norm.inverse(xn)
    with torch.no_grad():
        yn, _ = ck.model(torch.from_numpy(xn).float()[None])
    ref = ck.y_norm.inverse(yn[0].double().numpy())
    scale = ck.y_norm.hi - ck.y_norm.lo  # compare in normalised units: 1e-5 of the training range
    for backend, kw in (("torch", {}), ("fast", {}), ("fast", {"deferred": True}), ("onnx", {})):
        pol = Policy(ck, backend, **kw)  # type: ignore[arg-type]
        got = _drive(pol, xs)
        err = np.max(np.abs(got - ref) / scale)
        assert err < 1e-5, (backend, kw, err)
        if kw.get("deferred"):  # running the recurrent half early changes nothing
            pol.reset()
            early = []
            for x in xs:
                early.append(np.concatenate(pol.step(x[:6], x[6:12], x[12:])))
                pol.prepare_next()
            assert np.array_equal(np.array(early), got)


def test_exported_onnx_file_runs_in_onnxruntime(trained: tuple[Path, Any], tmp_path: Path) -> None:
    from kinova_bcil.learning.export import export_onnx

    path = export_onnx(trained[0], tmp_path / "p.onnx")
    import onnx

    meta = {p.key: p.value for p in onnx.load(str(path)).metadata_props}
    assert meta["schema"] == "kinova-bcil-lstm" and "x_norm" in meta
    xs = np.random.default_rng(3).uniform(-1, 1, (20, 18))
    a = _drive(Policy.load(trained[0], "torch"), xs)
    b = _drive(Policy.load(trained[0], "onnx", onnx_path=path), xs)
    assert np.max(np.abs(a - b)) < 1e-5


def test_policy_refuses_nan_and_counts_out_of_range(trained: tuple[Path, Any]) -> None:
    pol = Policy.load(trained[0], "fast", margin=0.5)
    z = np.zeros(6)
    with pytest.raises(LearningError, match="NaN"):
        pol.step(np.full(6, np.nan), z, z)
    ck = pol.checkpoint
    mid = 0.5 * (ck.x_norm.lo + ck.x_norm.hi)
    pol.step(mid[:6], mid[6:12], mid[12:])
    assert pol.out_of_range_count == 0
    far = mid.copy()
    far[0] = ck.x_norm.hi[0] + 10 * (ck.x_norm.hi[0] - ck.x_norm.lo[0])
    with pytest.warns(RuntimeWarning, match="beyond the training range"):
        out = pol.step(far[:6], far[6:12], far[12:])
    assert pol.out_of_range_count == 1 and all(np.all(np.isfinite(o)) for o in out)
    # a model whose weights produce NaN must not pass it on
    with torch.no_grad():
        ck.model.fc.bias[0] = float("nan")
    bad = Policy(ck, "torch")
    with pytest.raises(LearningError, match="output contains NaN"):
        bad.step(mid[:6], mid[6:12], mid[12:])


# --- files and CLI -------------------------------------------------------------------------------------------------
def test_loader_reads_the_recording_schema(tmp_path: Path) -> None:
    eps = synthetic_episodes(2, 1.0)
    got = load_episodes([write_h5(tmp_path / "d.h5", eps)])
    assert [e.name for e in got] == ["ep_0000", "ep_0001"]
    assert np.array_equal(got[1].slave.tau, eps[1].slave.tau)
    with pytest.raises(LearningError, match="has no dataset slave/dtheta"):
        load_episodes([write_h5(tmp_path / "bad.h5", eps, drop="slave/dtheta")])
    with pytest.raises(LearningError, match="no such file"):
        load_episodes([tmp_path / "none.h5"])


def test_cli_train_and_export(tmp_path: Path) -> None:
    from kinova_bcil.cli.train_cmd import export
    from kinova_bcil.cli.train_cmd import train as train_cmd

    data = write_h5(tmp_path / "d.h5", synthetic_episodes(3, 2.0))
    runner = CliRunner()
    args = [
        str(data),
        "--out",
        str(tmp_path / "m"),
        "--epochs",
        "2",
        "--window",
        "20",
        "--hidden",
        "8",
        "--layers",
        "1",
        "--val-episodes",
        "1",
        "--quiet",
    ]
    r = runner.invoke(train_cmd, [*args, "--input-noise", "0.05", "--input-noise-scale", "1", "0", "0.5",
                                  "--snapshot", "1"])
    assert r.exit_code == 0, r.output
    assert "best validation MSE" in r.output and (tmp_path / "m" / "best.pt").is_file()
    assert "validation RMS error of best.pt, joints 0-5: theta " in r.output  # quiet still gives the summary
    assert load_checkpoint(tmp_path / "m" / "epoch_001.pt").epoch == 1
    ck = load_checkpoint(tmp_path / "m")
    assert ck.train_cfg.input_noise == 0.05 and ck.train_cfg.snapshot_epochs == [1]
    assert tuple(ck.train_cfg.input_noise_scale) == (1.0, 0.0, 0.5)
    assert ck.files == [str(data)] and len(ck.fingerprint) == 64
    r = runner.invoke(train_cmd, [*args[:-1], "--epochs", "3", "--resume"])
    assert r.exit_code == 0, r.output
    assert r.output.count("validation RMS error of best.pt") == 1  # from the progress lines, not twice
    assert load_checkpoint(tmp_path / "m" / "last.pt").epoch == 3
    r = runner.invoke(export, [str(tmp_path / "m"), "--onnx", str(tmp_path / "m.onnx")])
    assert r.exit_code == 0 and (tmp_path / "m.onnx").is_file()

    # errors are one line each
    empty = write_h5(tmp_path / "empty.h5", [])
    missing = write_h5(tmp_path / "missing.h5", synthetic_episodes(2, 1.0), drop="master/tau")
    other = tmp_path / "other.pt"
    torch.save({"schema": "not-ours", "version": 1}, other)
    for cmd, argv, msg in (
        (train_cmd, [str(empty), "--out", str(tmp_path / "x")], "no episodes"),
        (train_cmd, [str(missing), "--out", str(tmp_path / "x")], "master/tau"),
        (train_cmd, [str(data), "--out", str(tmp_path / "x"), "--input-noise", "-1"], "input_noise"),
        (train_cmd, [str(data), "--out", str(tmp_path / "x"), "--input-noise-scale", "1", "-1", "1"],
         "input_noise_scale"),
        (export, [str(other), "--onnx", str(tmp_path / "o.onnx")], "schema is 'not-ours'"),
    ):
        r = runner.invoke(cmd, argv)
        assert r.exit_code == 1 and msg in r.output, r.output
        assert r.output.strip().count("\n") == 0, r.output


@pytest.mark.slow
def test_input_noise_is_repeatable_and_only_on_training_inputs(episodes: list[Ep], tmp_path: Path) -> None:
    """Input noise changes training (not the data, not validation) and is drawn from the epoch's seeded generator,
    so two runs with the same seed agree exactly; the noisy model still learns the causal map."""
    tcfg = TCFG.model_copy(update={"max_epochs": 3})
    noisy = tcfg.model_copy(update={"input_noise": 0.05})
    a = train(episodes, tmp_path / "a", SMALL, DCFG, noisy)
    b = train(episodes, tmp_path / "b", SMALL, DCFG, noisy)
    c = train(episodes, tmp_path / "c", SMALL, DCFG, tcfg)
    assert [r["train_mse"] for r in a.history] == [r["train_mse"] for r in b.history]
    assert a.history[0]["train_mse"] != c.history[0]["train_mse"]
    ck = load_checkpoint(tmp_path / "a" / "last.pt")
    assert ck.train_cfg.input_noise == 0.05
    p = prepare(episodes, DCFG)
    assert p.val is not None
    baseline = float(np.mean((p.y_norm.transform(p.x_norm.inverse(p.val.x)) - p.val.y) ** 2))
    assert a.best_val < 0.5 * baseline, (a.best_val, baseline)


def test_input_noise_scale_sets_each_channel_groups_std() -> None:
    """The noise's std is input_noise times its group's scale (theta, dtheta, tau), and the default scale draws the
    very numbers the unscaled noise drew, so trainings made before the scale existed repeat exactly."""
    from kinova_bcil.learning.trainer import _noisy

    x = np.zeros((40, 500, 18))
    t = TrainConfig(input_noise=0.1, input_noise_scale=(1.0, 0.0, 0.5))
    std = _noisy(x, t, np.random.default_rng(3)).reshape(-1, 3, 6).std(axis=0)
    np.testing.assert_allclose(std, np.repeat([[0.1], [0.0], [0.05]], 6, axis=1), rtol=0.02, atol=1e-12)
    plain = np.random.default_rng(3).normal(0.0, 0.1, x.shape)
    np.testing.assert_array_equal(_noisy(x, TrainConfig(input_noise=0.1), np.random.default_rng(3)), plain)


@pytest.mark.slow
def test_stateful_training_runs_whole_series_from_t0(episodes: list[Ep], tmp_path: Path) -> None:
    """Stateful mode: series batches are the series' own first steps, and the model learns the causal map when
    evaluated as play runs it (whole series from a zero state), under the same bounds as windowed training."""
    dcfg = DCFG.model_copy(update={"stateful": True})
    p = prepare(episodes, dcfg)
    ws = p.train
    assert ws.bounds is not None and ws.bounds.shape == (ws.n_series, 2)
    x, y = ws.series_batch(np.array([0, 3]), 10)
    np.testing.assert_array_equal(x[1], ws.x[ws.bounds[3, 0] : ws.bounds[3, 0] + 10])
    np.testing.assert_array_equal(y[0], ws.y[ws.bounds[0, 0] : ws.bounds[0, 0] + 10])
    # stride = window here (consecutive windows), a fifth of the windowed run's steps per epoch: more epochs
    res = train(episodes, tmp_path / "s", SMALL, dcfg, TCFG.model_copy(update={"max_epochs": 50, "patience": 10}))
    assert p.val is not None
    baseline = float(np.mean((p.y_norm.transform(p.x_norm.inverse(p.val.x)) - p.val.y) ** 2))
    variance = float(np.mean(np.var(p.val.y, axis=0)))
    assert res.best_val < 0.25 * baseline, (res.best_val, baseline)
    assert res.best_val < 0.05 * variance, (res.best_val, variance)


# --- per-channel error ---------------------------------------------------------------------------------------------
def test_channel_rms_is_in_channel_units_and_sums_to_the_mse(episodes: list[Ep], trained: tuple[Path, Any]) -> None:
    """A model that predicts the middle of every range misses each target by its distance from that middle: the
    RMS of that, times half the channel's span, is the error in the channel's unit (an analytic truth). For the
    trained model the mean of the squared normalised errors is evaluate()'s MSE, and TrainResult carries it."""
    p = prepare(episodes, DCFG)
    assert p.val is not None
    cpu = torch.device("cpu")

    def middle(x: torch.Tensor) -> tuple[torch.Tensor, None]:
        return torch.zeros(x.shape[0], x.shape[1], 18), None

    got = channel_rms(middle, p.val, p.y_norm, 7, cpu)
    rows = p.val.starts[:, None] + np.arange(p.val.window)[None, :]
    expected = np.sqrt(np.mean(p.val.y[rows].reshape(-1, 18) ** 2, axis=0)) * (p.y_norm.hi - p.y_norm.lo) / 2
    np.testing.assert_allclose(got, expected, rtol=1e-9)

    out, res = trained
    model = load_checkpoint(out).model
    rms = channel_rms(model, p.val, p.y_norm, 100, cpu)
    norm = rms * 2 / (p.y_norm.hi - p.y_norm.lo)
    assert np.mean(norm**2) == pytest.approx(evaluate(model, p.val, 100, cpu), rel=1e-5)
    assert res.val_rms is not None and np.allclose(res.val_rms, rms, rtol=1e-5)


def test_a_warm_start_begins_from_the_checkpoint_in_its_units(episodes: list[Ep], trained: tuple[Path, Any],
                                                            tmp_path: Path) -> None:
    out, _ = trained
    start = load_checkpoint(out / "best.pt")
    # other episodes, whose own min-max differs: the warm start must keep the checkpoint's units all the same
    other = synthetic_episodes(4, 8.0, seed=5)
    tcfg = TCFG.model_copy(update={"max_epochs": 1, "lr": 1e-9})
    res = train(other, tmp_path / "warm", SMALL, DCFG, tcfg, init=out / "best.pt")
    warm = load_checkpoint(res.out_dir / "last.pt")
    np.testing.assert_array_equal(warm.x_norm.lo, start.x_norm.lo)
    np.testing.assert_array_equal(warm.y_norm.hi, start.y_norm.hi)
    assert warm.epoch == 1 and len(warm.history) == 1  # its own epochs, not the checkpoint's
    # at a vanishing learning rate the weights are the checkpoint's: they started there
    for a, b in zip(warm.model.state_dict().values(), start.model.state_dict().values(), strict=True):
        np.testing.assert_allclose(a.numpy(), b.numpy(), atol=1e-5)
    fresh = load_checkpoint(train(other, tmp_path / "fresh", SMALL, DCFG, tcfg).out_dir / "last.pt")
    assert not np.allclose(fresh.x_norm.lo, start.x_norm.lo)
    w0 = next(iter(start.model.state_dict().values())).numpy()
    assert not np.allclose(next(iter(fresh.model.state_dict().values())).numpy(), w0, atol=1e-3)


def test_a_warm_start_refuses_what_it_cannot_start_from(trained: tuple[Path, Any], tmp_path: Path) -> None:
    from kinova_bcil.errors import LearningError

    out, _ = trained
    eps = synthetic_episodes(3, 4.0)
    with pytest.raises(LearningError, match="no such checkpoint"):
        train(eps, tmp_path / "a", SMALL, DCFG, TCFG, init=tmp_path / "missing.pt")
    with pytest.raises(LearningError, match=r"is not the one configured \(1 x 16\)"):
        train(eps, tmp_path / "b", ModelConfig(hidden_size=16, num_layers=1), DCFG, TCFG, init=out / "best.pt")
    with pytest.raises(LearningError, match="exclude each other"):
        train(eps, tmp_path / "c", SMALL, DCFG, TCFG, init=out / "best.pt", resume=True)
