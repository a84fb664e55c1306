"""The demo's plan and its ETA: what each stage does, and how long it will take on this machine, before any work.

`measure` times the machine in a few seconds (training batches of the demo's network at its shapes and precision,
a short simulated recording and replay, the policy's step); `plan` turns a DemoConfig into stages with their sizes
and estimates; `Progress` refreshes the ETA as stages finish and keeps the estimate beside the actual for the report.
"""

from __future__ import annotations

import math
import os
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

from kinova_bcil.tasks.demo.config import DemoConfig
from kinova_bcil.tasks.spec import TaskSpec

Kind = Literal["train", "sim", "other"]
_REPORT_S = 5.0  # the report's figures and tables (s)


@dataclass(frozen=True)
class Rates:
    """What this machine does in a second, measured by `measure`.

    batch_full / batch_part: wall s of one training step (forward, backward, Adam) over `window` steps of
    batch_size / part_size series; forward: wall s of a validation pass over a full batch; record / replay: wall s
    per simulated s in one process; policy_step: wall s of one step of the policy's network (every network period)."""

    batch_full: float
    batch_part: float
    part_size: int
    forward: float
    record: float
    replay: float
    policy_step: float
    precision: str
    cores: int
    seconds: float  # how long the measurement took

    def batch(self, series: int, batch_size: int) -> float:
        """Wall s of one training step over `series` series: linear between the two measured sizes."""
        if batch_size == self.part_size:
            return self.batch_full
        slope = (self.batch_full - self.batch_part) / (batch_size - self.part_size)
        return max(self.batch_part + slope * (series - self.part_size), 0.2 * self.batch_full)


@dataclass(frozen=True)
class Stage:
    """One step of the plan: its name as the progress lines and the report name it, what it does, its estimate."""

    name: str
    kind: Kind
    what: str
    estimate: float  # wall s


def measure(cfg: DemoConfig, emit: Callable[[str], None] | None = None) -> Rates:
    """Time this machine at the demo's shapes: three training steps of each size (after one that sets oneDNN's
    kernels up), a validation pass, a 2 s simulated demonstration, its replay, and 200 policy steps."""
    t_all = time.perf_counter()
    import numpy as np
    import torch

    from kinova_bcil.learning.model import BcilLSTM
    from kinova_bcil.learning.precision import mkldnn, pick_device, resolve_precision

    tcfg, mcfg, dcfg = cfg.train, cfg.model, cfg.data
    if tcfg.threads is not None:
        torch.set_num_threads(tcfg.threads)
    device = pick_device(tcfg.device)
    precision = resolve_precision(tcfg.precision, device)
    torch.manual_seed(0)
    model = BcilLSTM(mcfg).to(device)
    opt = torch.optim.Adam(model.parameters(), lr=tcfg.lr)
    loss_fn = torch.nn.MSELoss()
    part = max(1, tcfg.batch_size * 2 // 5)

    def step_time(series: int, repeats: int) -> float:
        x = torch.rand(series, dcfg.window, mcfg.input_size, device=device)
        y = torch.rand(series, dcfg.window, mcfg.output_size, device=device)
        times = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            opt.zero_grad(set_to_none=True)
            with torch.autocast(device.type, dtype=torch.bfloat16, enabled=precision == "bf16"):
                pred, _ = model(x, None)
            loss = loss_fn(pred.float(), y)
            loss.backward()
            opt.step()
            times.append(time.perf_counter() - t0)
        return float(np.median(times))

    with mkldnn(True):
        model.train()
        step_time(tcfg.batch_size, 1)  # oneDNN sets its kernels up on the first step of a shape
        full = step_time(tcfg.batch_size, 3)
        step_time(part, 1)
        partial = step_time(part, 3)
        model.eval()
        x = torch.rand(tcfg.batch_size, dcfg.window, mcfg.input_size, device=device)
        with torch.no_grad(), torch.autocast(device.type, dtype=torch.bfloat16, enabled=precision == "bf16"):
            model(x, None)
            t0 = time.perf_counter()
            model(x, None)
            forward = time.perf_counter() - t0
    record, replay = _simulated_rates(cfg)
    step = _policy_step(model.cpu())
    return Rates(full, partial, part, forward, record, replay, step, precision, os.cpu_count() or 1,
                 time.perf_counter() - t_all)


def _simulated_rates(cfg: DemoConfig) -> tuple[float, float]:
    """Wall s per simulated s of a demonstration recorded by the demo's operator, and of its master replayed open
    loop on the slave (a play run without the network), each in this process: 2 s of each, less for a short demo."""
    seconds = min(2.0, 0.05 * cfg.operator.duration)
    from kinova_bcil.config import TransportConfig, paper_calibration
    from kinova_bcil.tasks.experiment import play_run, replay_arrays
    from kinova_bcil.tasks.record import RecordPlan, record_simulated
    from kinova_bcil.tasks.session import ControlSetup

    setup = ControlSetup.demo(paper_calibration())
    lengths, operators = cfg.demonstrations(n=2)
    with tempfile.TemporaryDirectory(prefix="bcil-plan-") as tmp:
        path = Path(tmp) / "rate.h5"
        plan = RecordPlan(out=path, episodes=1, mop_lengths=lengths[:1], duration=seconds, seed=cfg.seed,
                          operators=operators[:1])
        marks: list[float] = []  # from the episode's start to its end: the writer's process starts once a file
        record_simulated(plan, setup, TransportConfig(channel="master"), TransportConfig(channel="slave"),
                         on_episode=lambda _i, _l: marks.append(time.perf_counter()),
                         on_done=lambda _r: marks.append(time.perf_counter()))
        record = (marks[-1] - marks[0]) / seconds
        theta, dtheta, tau, _ = replay_arrays(path, 0)
        t0 = time.perf_counter()
        play_run(setup, lengths[0], seconds, replay=(theta, dtheta, tau), window=(0.0, seconds))
        replay = (time.perf_counter() - t0) / seconds
    return record, replay


def _policy_step(model: object) -> float:
    """Wall s of one step of the demo's network as play runs it (the fast backend, batch 1)."""
    import numpy as np

    from kinova_bcil.learning.checkpoint import Checkpoint
    from kinova_bcil.learning.normalize import MinMaxNormalizer
    from kinova_bcil.learning.policy import Policy

    norm = MinMaxNormalizer(np.full(18, -10.0), np.full(18, 10.0))
    policy = Policy(Checkpoint.untrained(model, norm), backend="fast")  # type: ignore[arg-type]
    z = np.zeros(6)
    policy.step(z, z, z)
    t0 = time.perf_counter()
    for _ in range(200):
        policy.step(z, z, z)
    return (time.perf_counter() - t0) / 200


def _windows(duration: float, cfg: DemoConfig) -> int:
    """Whole windows in the shortest phase series of a recording `duration` s long (learning.dataset.phase_series:
    series p holds the steps p, p + factor, ... whose target, one network period on, exists)."""
    d = cfg.data
    n, f = round(duration / d.control_period), d.factor
    shortest = max(math.ceil((n - f - (f - 1)) / f), 0)
    return shortest // d.window


def _as_filed(durations: list[float], cfg: DemoConfig) -> list[float]:
    """The recordings in the order training reads them: the stage deals them round-robin over its worker processes,
    each into its own file, and the files are read one after the other (tasks.demo.workers.deal)."""
    n = min(cfg.workers, len(durations))
    return [durations[i] for w in range(n) for i in range(w, len(durations), n)]


def _epoch(cfg: DemoConfig, durations: list[float]) -> tuple[list[int], int, list[int], int]:
    """An epoch on recordings of these durations (s), split as learning.dataset.split_episodes splits them: the
    series of each training batch, its windows, and the same for validation. A batch of series is as long as its
    shortest, here the shortest training recording's (the usual case with 100-series batches of 20 phases of a dozen
    recordings)."""
    from kinova_bcil.learning.dataset import split_episodes

    d, bs = cfg.data, cfg.train.batch_size
    tr, va = split_episodes(len(durations), d.val_fraction, d.val_episodes, d.seed)

    def groups(n_series: int) -> list[int]:
        return [min(bs, n_series - i) for i in range(0, n_series, bs)]

    w_train = min(_windows(durations[i], cfg) for i in tr)
    w_val = min((_windows(durations[i], cfg) for i in va), default=0)
    return groups(len(tr) * d.factor), w_train, groups(len(va) * d.factor), w_val


def _training(cfg: DemoConfig, rates: Rates, durations: list[float], epochs: int) -> tuple[float, int]:
    """(wall s, batches an epoch) of a training of `epochs` on recordings of these durations (s)."""
    bs = cfg.train.batch_size
    g_train, w_train, g_val, w_val = _epoch(cfg, durations)
    train_s = sum(rates.batch(g, bs) for g in g_train) * w_train
    val_s = sum(rates.forward * g / bs for g in g_val) * w_val
    return epochs * (train_s + val_s), len(g_train) * w_train


def trainings(cfg: DemoConfig) -> list[tuple[str, int, int]]:
    """The demo's trainings: (stage, epochs, series-windows of training an epoch), for the work they add up to."""
    durations = _as_filed([op.duration for op in cfg.demonstrations()[1]], cfg)

    def windows(ds: list[float]) -> int:
        g_train, w_train, _, _ = _epoch(cfg, ds)
        return sum(g_train) * w_train

    out = [("train", cfg.train.max_epochs, windows(durations))]
    if cfg.conventional_il:
        out.append(("train conventional IL", cfg.il_max_epochs(), windows(durations)))
    for r in range(1, cfg.dagger_rounds + 1):
        durations = durations + _as_filed([op.duration for op in cfg.dagger_demonstrations(r)[1]], cfg)
        out.append((f"DAgger {r}: train", cfg.dagger_epochs(), windows(durations)))
    return out


def plan(cfg: DemoConfig, task: TaskSpec, rates: Rates) -> list[Stage]:
    """The demo's stages under cfg, each with its estimate on a machine with `rates`."""
    cores, play = max(rates.cores, 1), task.play_duration
    policy_s = rates.policy_step / cfg.data.network_period  # the network's share of a simulated second

    def sim(seconds: list[float], per_s: float) -> float:  # items dealt round-robin over the worker processes
        par = max(min(cfg.workers, len(seconds), cores), 1)
        return max(sum(seconds[w::par]) for w in range(par)) * per_s

    durations = [op.duration for op in cfg.demonstrations()[1]]
    out = [Stage("identify", "sim", f"joints {cfg.identify_joints}, {cfg.identify_duration:g} s each",
                 sim([len(cfg.identify_joints) * cfg.identify_duration], rates.record))]
    out.append(Stage("record", "sim", f"{cfg.n_demos} demonstrations of {min(durations):.0f}-{max(durations):.0f} s",
                     sim(durations, rates.record)))
    filed = _as_filed(durations, cfg)
    e = cfg.train.max_epochs
    t, b = _training(cfg, rates, filed, e)
    out.append(Stage("train", "train", f"policy: {e} epochs of {b} batches", t))
    if cfg.conventional_il:
        e = cfg.il_max_epochs()
        t, b = _training(cfg, rates, filed, e)
        out.append(Stage("train conventional IL", "train", f"{e} epochs of {b} batches", t))
    n_sel = len(cfg.selection_runs())
    per_run = rates.replay + policy_s
    cands = len([x for x in sorted(set(cfg.select_epochs)) if x <= cfg.train.max_epochs])
    selects = [cands * n_sel if cands >= 2 else 0]
    recorded = list(filed)
    for r in range(1, cfg.dagger_rounds + 1):
        more = [op.duration for op in cfg.dagger_demonstrations(r)[1]]
        out.append(Stage(f"DAgger {r}: record", "sim", f"{len(more)} demonstrations led "
                         f"{100 * cfg.dagger_share:.0f}% by the policy", sim(more, rates.record + policy_s)))
        recorded += _as_filed(more, cfg)
        e = cfg.dagger_epochs()
        t, b = _training(cfg, rates, recorded, e)
        warm = "warm-started, " if cfg.dagger_warm_epochs is not None else ""
        out.append(Stage(f"DAgger {r}: train", "train",
                         f"{warm}{e} epochs of {b} batches on {len(recorded)} recordings", t))
        c = len([x for x in cfg.dagger_candidates() if x <= e])
        selects.append(c * n_sel if c >= 2 else 0)
    runs = sum(selects)
    if runs:
        out.append(Stage("select", "sim", f"{runs} closed-loop runs of {play:g} s", sim([play] * runs, per_run)))
    n_play = 3 * (3 if cfg.conventional_il else 2)
    out.append(Stage("play", "sim", f"{n_play} runs of {play:g} s", sim([play] * n_play, per_run)))
    out.append(Stage("report", "other", "figures and tables", _REPORT_S))
    return out


def total(stages: list[Stage]) -> float:
    return sum(s.estimate for s in stages)


def describe(stages: list[Stage], rates: Rates, recipe: str) -> list[str]:
    """The plan as progress lines: one a stage, then the ETA and what it rests on."""
    lines = [f"      plan ({recipe} recipe, precision {rates.precision}, {rates.cores} core(s)):"]
    lines += [f"        {s.name:24s} {s.what:58s} {s.estimate / 60:6.1f} min" for s in stages]
    lines.append(f"      ETA {total(stages) / 60:.0f} min (measured in {rates.seconds:.0f} s: {rates.batch_full:.2f} s "
                 f"a training batch, {rates.record:.2f} s a simulated second recorded, {rates.replay:.2f} played)")
    return lines


@dataclass
class Progress:
    """The plan as it runs: each finished stage's actual time beside its estimate, and the ETA of the rest, its
    estimates scaled by how the finished stages of the same kind ran against theirs."""

    stages: list[Stage]
    actual: dict[str, float] = field(default_factory=dict)
    t0: float = field(default_factory=time.perf_counter)

    def done(self, name: str, seconds: float) -> None:
        self.actual[name] = self.actual.get(name, 0.0) + seconds

    def scale(self, kind: Kind) -> float:
        mine = [s for s in self.stages if s.kind == kind and s.name in self.actual and s.estimate > 0]
        est = sum(s.estimate for s in mine)
        return sum(self.actual[s.name] for s in mine) / est if est > 0 else 1.0

    def remaining(self) -> float:
        return sum(s.estimate * self.scale(s.kind) for s in self.stages if s.name not in self.actual)

    def eta_line(self) -> str:
        left = self.remaining()
        spent = time.perf_counter() - self.t0
        return f"      ETA: {left / 60:.0f} min to go, {(spent + left) / 60:.0f} min in all"

    def table(self) -> list[tuple[str, float, float | None]]:
        """(stage, estimate s, actual s or None) for the report."""
        return [(s.name, s.estimate, self.actual.get(s.name)) for s in self.stages]
