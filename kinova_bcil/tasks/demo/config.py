"""The demo's sizes: `DemoConfig`, the paper's experiment by default and a small version for the tests.

What a run must do to pass, and how long it lasts, is not here: it is the task spec's (tasks.spec, --task)."""

from __future__ import annotations

from pydantic import BaseModel, ConfigDict, Field

from kinova_bcil.config import DataConfig, ModelConfig, TrainConfig
from kinova_bcil.tasks.cycles import ShareSchedule
from kinova_bcil.tasks.mopping import MOP_RANGE, demo_operators, spread_lengths
from kinova_bcil.tasks.operator import OperatorConfig


class DemoConfig(BaseModel):
    """Sizes of the demo; the defaults are the paper's experiment, `quick()` a small version for the tests."""

    model_config = ConfigDict(extra="forbid")

    seed: int = Field(default=0, description="seed of operators, training and noise (1)")
    identify_joints: list[int] = Field(default=[0, 1, 2, 3, 4, 5], description="joints to identify (index)")
    identify_duration: float = Field(default=20.0, gt=0, description="excitation per joint (s)")
    n_demos: int = Field(default=15, ge=2, description="demonstrations to record (1)")
    demo_lengths: tuple[float, float] = Field(default=MOP_RANGE, description="mop lengths spread over demos (m)")
    operator: OperatorConfig = Field(default_factory=OperatorConfig, description="the simulated demonstrator")
    posture_clearance: tuple[float, float] | None = Field(
        default=(0.005, 0.04),
        description="where each demonstrator ends its reach: the pad this far above the desk, drawn per "
        "demonstration between the two (m); None: the operator's own posture_clearance. A drawn gap shows the "
        "search for the desk that a short mop needs in play (docs/demo.md, record)",
    )
    slave_push: tuple[float, float] | None = Field(
        default=(12.0, 1.0),
        description="a random push on the slave's grasp point while each demonstration is recorded: standard "
        "deviation (N, per axis) and correlation time (s); None: no push. Noise injected into the demonstrations "
        "(DART), so that they show the way back that a policy's drifting slave needs in play (figures per push "
        "size: docs/demo.md)",
    )
    model: ModelConfig = Field(default_factory=ModelConfig, description="LSTM sizes (paper: 4 x 200)")
    data: DataConfig = Field(
        default_factory=lambda: DataConfig(window=200, stride=200, stateful=True),
        description="whole series from t=0, 4 s windows with the state carried (as the policy runs in play)",
    )
    train: TrainConfig = Field(
        default_factory=lambda: TrainConfig(
            max_epochs=24, patience=8, precision="auto", clip_grad=1.0, lr_schedule="cosine", input_noise=0.1
        ),
        description="training: batches of 100 series; bf16 autocast (float32 weights) where the CPU runs it "
        "(auto: a probe at start; float32 elsewhere); clipped gradients and a cosine decay, so that the "
        "closed-loop policy does not vary from run to run; Gaussian input noise (std 0.1 in normalised units), so "
        "that the network does not learn to copy its input (figures: docs/demo.md, settings)",
    )
    select_epochs: list[int] = Field(
        default=[20, 21, 22, 23, 24],
        description="checkpoints to choose from by closed-loop runs before play (epochs); [] plays best.pt. "
        "The validation MSE of 20 ms predictions does not rank policies by how they mop (docs/demo.md, settings)",
    )
    select_lengths: list[float] = Field(
        default=[0.46, 0.49, 0.505, 0.52, 0.55],
        description="mop lengths of the selection runs (m): across the range, none of the reported play lengths; "
        "one run is a noisy draw, so a checkpoint has to do well on many (docs/demo.md, settings)",
    )
    select_change: tuple[float, float] | None = Field(
        default=(0.47, 0.52),
        description="one more selection run whose mop changes between these lengths (m) at change_time, as the "
        "reported change does, but between other lengths; None: no such run",
    )
    conventional_il: bool = Field(
        default=True,
        description="train and play the paper's second baseline: the same network trained on the slave's "
        "responses alone, predicting its own next response, played in position form (no force channel)",
    )
    dagger_rounds: int = Field(
        default=1, ge=0, le=5,
        description="rounds of DAgger after the first training: each records dagger_episodes demonstrations in "
        "which the selected policy leads dagger_share of the slave's reference while the operator keeps the master "
        "(tasks.cycles.SharedCycle), then trains on every recording so far (anew, or warm-started: "
        "dagger_warm_epochs) and selects again. The "
        "demonstrations alone never show a slave that lags at the turns; these show the operator's answer to it "
        "(figures: docs/demo.md, DAgger) (1)",
    )
    dagger_share: float = Field(
        default=0.3, gt=0, le=1, description="the policy's share of the slave's reference in DAgger's recordings "
        "after the reach: at 0.5 the master's lead at the wrist lifts the pad at long mops (docs/demo.md) (1)"
    )
    dagger_reach_share: float | None = Field(
        default=0.0, ge=0, le=1, description="the policy's share while the arm reaches the desk (the operator's "
        "approach_time), ramping to dagger_share over 2 s after it: with a share while reaching the master leads "
        "the slave there, and a network trained on that lead runs away in its reach (docs/demo.md); None: "
        "dagger_share throughout (1)"
    )
    dagger_warm_epochs: int | None = Field(
        default=None, ge=1, description="DAgger's training: None trains anew (train.max_epochs, as the first); a "
        "number warm-starts from the policy that led the round, for this many epochs, keeping its normalisers"
    )
    dagger_warm_lr: float = Field(
        default=0.3, gt=0, le=1, description="a warm start's learning rate as a share of train.lr: it refines "
        "weights that already mop instead of learning them anew (1)"
    )
    dagger_select_epochs: list[int] | None = Field(
        default=None, description="the DAgger round's selection candidates (epochs of its own training); None: "
        "select_epochs"
    )
    il_epochs: int | None = Field(
        default=None, ge=1, description="conventional IL's epochs (None: train.max_epochs)"
    )
    recipe: str = Field(default="paper", description="the name of the recipe these sizes are (tasks.demo.recipes)")
    dagger_episodes: int | None = Field(
        default=None, ge=1, description="DAgger demonstrations a round (None: n_demos), at the demonstrations' "
        "mop lengths, with operators drawn from seed + 100 x round"
    )
    play_lengths: tuple[float, float] = Field(default=(0.48, 0.53), description="the paper's two lengths (m)")
    change_time: float = Field(
        default=36.0, ge=0, description="when the mop changes 480 -> 530 mm in play (s); before the end of the task "
        "spec's play run (TaskSpec.check_demo)")
    change_ramp: float = Field(
        default=3.0, ge=0, description="how long the telescopic handle takes to extend, as a person does it (s)"
    )
    workers: int = Field(
        default=2, ge=1, le=8,
        description="simulator processes for the record and play stages: lock-step episodes are independent (1)",
    )

    def demonstrations(self, seed_offset: int = 0, n: int | None = None) -> tuple[list[float], list[OperatorConfig]]:
        """The mop length (m) and the operator of each of n demonstrations (None: n_demos), spread over demo_lengths
        and drawn from seed + seed_offset (`tasks.mopping.demo_operators`)."""
        k = self.n_demos if n is None else n
        return (spread_lengths(k, *self.demo_lengths),
                demo_operators(k, self.seed + seed_offset, self.operator, self.posture_clearance))

    def dagger_demonstrations(self, round_: int) -> tuple[list[float], list[OperatorConfig]]:
        """DAgger round `round_`'s demonstrations: dagger_episodes of them, operators drawn from seed + 100 round."""
        return self.demonstrations(100 * round_, self.dagger_episodes)

    def dagger_candidates(self) -> list[int]:
        """The epochs the DAgger round's selection chooses among."""
        return sorted(set(self.select_epochs if self.dagger_select_epochs is None else self.dagger_select_epochs))

    def dagger_epochs(self) -> int:
        """How many epochs the DAgger round's training runs."""
        return self.train.max_epochs if self.dagger_warm_epochs is None else self.dagger_warm_epochs

    def il_max_epochs(self) -> int:
        """How many epochs conventional IL's training runs."""
        return self.train.max_epochs if self.il_epochs is None else self.il_epochs

    def dagger_schedule(self) -> ShareSchedule:
        """The policy's share of the slave's reference over a DAgger recording."""
        return ShareSchedule(self.dagger_share, self.dagger_reach_share, self.operator.approach_time)

    def selection_runs(self) -> list[tuple[str, float, tuple[float, ...] | None]]:
        """The selection plan: (name, mop length m, change or None) of each closed-loop run a candidate plays."""
        runs: list[tuple[str, float, tuple[float, ...] | None]] = [
            (f"{1000 * L:.0f} mm", L, None) for L in self.select_lengths
        ]
        if self.select_change is not None:
            a, b = self.select_change
            runs.append((f"{1000 * a:.0f} -> {1000 * b:.0f} mm", a, (self.change_time, b, self.change_ramp)))
        return runs

    @staticmethod
    def quick() -> DemoConfig:
        op = OperatorConfig(approach_time=4.0, settle_time=2.0, n_strokes=1, stroke_period=5.0)
        return DemoConfig(
            identify_joints=[0],
            identify_duration=4.0,
            n_demos=2,
            operator=op,
            model=ModelConfig(hidden_size=16, num_layers=1),
            data=DataConfig(window=50, stride=50, stateful=True),
            train=TrainConfig(max_epochs=2, patience=2),
            select_epochs=[1, 2],
            select_lengths=[0.5],
            change_time=6.0,
        )
