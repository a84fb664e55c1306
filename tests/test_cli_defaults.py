"""Each default of a `bcil` command that mirrors a config field is that field's default: one source, no drift."""

from __future__ import annotations

from typing import Any

import click
import pytest
from click.testing import CliRunner
from pydantic import BaseModel

from kinova_bcil.cli.common import FieldOption, field_option
from kinova_bcil.cli.main import cli
from kinova_bcil.cli.play_cmd import play
from kinova_bcil.cli.record_cmd import record
from kinova_bcil.cli.train_cmd import train
from kinova_bcil.config import MOP_LENGTH, DataConfig, ModelConfig, TrainConfig, TransportConfig
from kinova_bcil.tasks.demo.config import DemoConfig

# option (click's parameter name) -> the config fields it fills, written out here, not read from the command
TRAIN_MIRRORS: dict[str, list[tuple[type[BaseModel], str]]] = {
    "epochs": [(TrainConfig, "max_epochs")],
    "batch_size": [(TrainConfig, "batch_size")],
    "window": [(DataConfig, "window")],
    "stride": [(DataConfig, "stride")],
    "stateful": [(DataConfig, "stateful")],
    "hidden": [(ModelConfig, "hidden_size")],
    "layers": [(ModelConfig, "num_layers")],
    "lr": [(TrainConfig, "lr")],
    "patience": [(TrainConfig, "patience")],
    "seed": [(TrainConfig, "seed"), (DataConfig, "seed")],
    "val_episodes": [(DataConfig, "val_episodes")],
    "val_fraction": [(DataConfig, "val_fraction")],
    "device": [(TrainConfig, "device")],
    "precision": [(TrainConfig, "precision")],
    "threads": [(TrainConfig, "threads")],
    "clip_grad": [(TrainConfig, "clip_grad")],
    "lr_schedule": [(TrainConfig, "lr_schedule")],
    "input_noise": [(TrainConfig, "input_noise")],
    "input_noise_scale": [(TrainConfig, "input_noise_scale")],
    "snapshot_epochs": [(TrainConfig, "snapshot_epochs")],
}
TRAIN_OWN = {"data", "out_arg", "resume", "force", "quiet", "include_play"}  # the command's, no config field's


def _plain(v: Any) -> Any:
    return list(v) if isinstance(v, tuple | list) else v


def _parsed_defaults(command: click.Command, args: list[str]) -> dict[str, Any]:
    """The values the command gets when only `args` are given: click's defaults after its own conversion."""
    with command.make_context(command.name, args) as ctx:
        return dict(ctx.params)


def test_every_train_option_is_classified() -> None:
    """A new option of `bcil train` must be placed: a mirror of a config field (tested below) or the command's own."""
    names = {p.name for p in train.params}
    assert names == set(TRAIN_MIRRORS) | TRAIN_OWN


@pytest.mark.parametrize("option", sorted(TRAIN_MIRRORS))
def test_train_defaults_are_the_config_defaults(option: str) -> None:
    got = _parsed_defaults(train, ["demos.h5", "--out", "model"])[option]
    for model, field in TRAIN_MIRRORS[option]:
        want = model.model_fields[field].get_default(call_default_factory=True)
        assert _plain(got) == _plain(want), f"--{option.replace('_', '-')}: {got!r}, {model.__name__}.{field}: {want!r}"


def test_train_precision_is_auto_as_the_demos() -> None:
    """The probe picks bf16 only where the device runs a bf16 LSTM, so auto is safe everywhere; the demo agrees."""
    assert _parsed_defaults(train, ["demos.h5", "--out", "model"])["precision"] == "auto"
    assert TrainConfig().precision == "auto" == DemoConfig().train.precision


def test_help_shows_the_fields_description_and_default() -> None:
    r = CliRunner().invoke(cli, ["train", "--help"], terminal_width=1000)
    assert r.exit_code == 0, r.output
    line = next(ln for ln in r.output.splitlines() if ln.strip().startswith("--patience"))
    assert TrainConfig.model_fields["patience"].description in line and "[default: 10]" in line


def test_a_literal_field_is_a_choice() -> None:
    r = CliRunner().invoke(cli, ["train", "x.h5", "--out", "m", "--precision", "bf17"])
    assert r.exit_code == 2 and "'bf17' is not one of 'auto', 'float32', 'bf16'" in r.output


def test_field_option_refuses_a_default_of_its_own() -> None:
    with pytest.raises(TypeError, match=r"the default is TrainConfig\.lr's"):
        field_option("--lr", model=TrainConfig, field="lr", default=0.5)


# --- record and play: the transport of each arm, and record's simulated-demonstration settings -------------------
def _transport_mirrors(*roles: str) -> dict[str, tuple[type[BaseModel], str]]:
    return {f"{r}_{f}": (TransportConfig, f) for r in roles for f in ("interface", "bitrate", "fd")}


@pytest.mark.parametrize(("command", "args", "mirrors"), [
    (record, ["--out", "x.h5"], _transport_mirrors("master", "slave")),
    (play, [], _transport_mirrors("slave")),
])
def test_transport_defaults_are_the_configs(command: click.Command, args: list[str],
                                            mirrors: dict[str, tuple[type[BaseModel], str]]) -> None:
    got = _parsed_defaults(command, args)
    for option, (model, field) in mirrors.items():
        assert got[option] == model.model_fields[field].default, option


def test_record_demonstration_defaults_are_the_demos() -> None:
    """--reach-gap and --slave-push are text a range type parses: parsed, they are the demo's fields' defaults."""
    got = _parsed_defaults(record, ["--out", "x.h5"])
    demo = DemoConfig()
    assert got["reach_gap"] == demo.posture_clearance == (0.005, 0.04)
    assert got["slave_push"] == demo.slave_push == (12.0, 1.0)


# --- every command: each option that fills a config has the config's default ------------------------------------
# (command, option) -> why its default is the command's own: no config field, nor any function's parameter, holds
# the value. Every other option with a default must be a field_option. A new option must be placed here or there.
OWN_DEFAULTS: dict[tuple[str, str], str] = {
    **{(c, f"{r}channel"): "the role's arm in the simulated world (master, slave, identify's own)"
       for c, r in [("info", ""), ("identify", ""), ("teleop", "master_"), ("teleop", "slave_"), ("record", "master_"),
                    ("record", "slave_"), ("play", "slave_")]},
    ("identify", "joints"): "all joints: what identification is for",
    ("identify", "tool"): "identification starts from the bare arm; the simulator's arm holds a mop by default",
    ("identify", "noise"): "a simulated torque sensor that is noisy unless asked otherwise (SimConfig's is exact)",
    ("record", "episodes"): "one episode a call; RecordPlan has no default",
    ("plot", "what"): "the plot's own choice of signals",
    ("play", "backend"): "Policy.load's, whose module imports torch (3 s on every command's start); tested below",
    ("demo", "out"): "the report folder's name",
    ("evaluate", "out"): "the evaluation folder's name",
    ("export-dataset", "fmt"): "LeRobot's format first",
    ("hw jog", "angle"): "the first jog's size; tasks.hw.jog takes it without a default",
    ("hw jog", "speed"): "the first jog's speed; tasks.hw.jog takes it without a default",
    ("hw jog", "realtime"): "a real arm is paced by the wall clock",
    ("hw check", "tool"): "the master's bare hand",
}


def _commands(group: click.Group = cli, path: str = "") -> list[tuple[str, click.Command]]:
    out: list[tuple[str, click.Command]] = []
    for name, c in sorted(group.commands.items()):
        full = f"{path} {name}".strip()
        out += _commands(c, full) if isinstance(c, click.Group) else [(full, c)]
    return out


def _field_default(source: Any, field: str) -> Any:
    """The default where the value goes, looked up here: a pydantic field's, a dataclass field's, a parameter's."""
    import dataclasses
    import inspect

    if isinstance(source, type) and issubclass(source, BaseModel):
        return source.model_fields[field].get_default(call_default_factory=True)
    if dataclasses.is_dataclass(source):
        return {f.name: f.default for f in dataclasses.fields(source)}[field]
    return inspect.signature(source).parameters[field].default


def _given(default: Any) -> bool:
    """A default that is a value (not none, off, empty, or click's "not given")."""
    return default is not getattr(click.core, "UNSET", None) and default not in (None, False, (), [])


def _options_with_defaults(commands: list[tuple[str, click.Command]]) -> list[tuple[str, click.Command, Any]]:
    found = []
    for name, command in commands:
        ctx = click.Context(command)
        found += [(name, command, p) for p in command.params
                  if isinstance(p, FieldOption) or _given(p.get_default(ctx))]
    return found


CASES = _options_with_defaults(_commands())


def _loose(cases: list[tuple[str, click.Command, Any]]) -> list[str]:
    """The options among `cases` whose default is written by hand and not known to be the command's own."""
    return sorted(f"bcil {n} --{p.name}" for n, _, p in cases
                  if not isinstance(p, FieldOption) and (n, p.name) not in OWN_DEFAULTS)


def _drift(name: str, command: click.Command, option: FieldOption) -> str | None:
    """How the value the command gets without the option (click's own conversion of the default, e.g. the text
    "0.005:0.04" parsed) differs from its field's default; None when it is the field's."""
    ctx = click.Context(command)
    got = option.to_field(option.type_cast_value(ctx, option.get_default(ctx)))
    source, field = option.source
    want = _field_default(source, field)
    if _plain(got) == _plain(want):
        return None
    return f"bcil {name} --{option.name}: {got!r}, {source.__qualname__}.{field}: {want!r}"


def test_every_default_is_a_config_fields_or_the_commands_own() -> None:
    """An option whose default copies a value by hand would drift from it: each is a field_option or listed above."""
    loose = _loose(CASES)
    assert not loose, f"defaults written by hand: make them field_option()s, or list them in OWN_DEFAULTS: {loose}"
    stale = set(OWN_DEFAULTS) - {(n, p.name) for n, _, p in CASES if not isinstance(p, FieldOption)}
    assert not stale, f"OWN_DEFAULTS names options that have no own default: {sorted(stale)}"


@pytest.mark.parametrize(("name", "command", "option"), [c for c in CASES if isinstance(c[2], FieldOption)],
                         ids=lambda x: x if isinstance(x, str) else "")
def test_every_field_option_default_is_its_fields(name: str, command: click.Command, option: FieldOption) -> None:
    assert _drift(name, command, option) is None


def test_a_copy_that_drifts_is_caught() -> None:
    """The two checks above on a command with the drift `train --precision` had (float32, the config auto), once
    as a field option whose default was edited and once as a plain option."""
    edited = FieldOption(["--precision"], source=(TrainConfig, "precision"), default="float32")
    by_hand = click.Command("drifted", params=[click.Option(["--precision"], default="float32")])
    cmd = click.Command("drifted", params=[edited])
    assert _drift("drifted", cmd, edited) == "bcil drifted --precision: 'float32', TrainConfig.precision: 'auto'"
    assert _loose(_options_with_defaults([("drifted", by_hand)])) == ["bcil drifted --precision"]


def test_the_mop_length_has_one_source() -> None:
    """Every command's --mop-length and every function's default is config.MOP_LENGTH, through SimConfig's field."""
    import inspect

    from kinova_bcil.drivers.gravity import ArmGravity
    from kinova_bcil.drivers.sim.config import SimConfig
    from kinova_bcil.tasks.mopping import build_world
    from kinova_bcil.tasks.rig import Rig

    assert SimConfig().mop_length == MOP_LENGTH == 0.48
    mops = [(n, p) for n, _, p in CASES if p.name == "mop_length"]
    assert {n for n, _ in mops} == {"teleop", "record", "play", "identify", "hw check"}
    assert all(isinstance(p, FieldOption) and p.source == (SimConfig, "mop_length") for _, p in mops)
    for f in (ArmGravity, ArmGravity.from_calibration, build_world, Rig, Rig.simulated, Rig.real):
        assert inspect.signature(f).parameters["mop_length"].default == MOP_LENGTH, f


def test_no_module_writes_the_mop_length_again() -> None:
    """The number 0.48 appears in the package only where config.MOP_LENGTH is set, and in the paper's conditions
    (its two lengths, 0.48 and 0.53 m, which are conditions of the experiment, not a default)."""
    import ast
    from pathlib import Path

    import kinova_bcil

    root = Path(kinova_bcil.__file__).parent
    paper = {"tasks/demo/config.py", "tasks/evaluate.py"}  # the demo's play lengths, evaluate's length changes
    found = {p.relative_to(root).as_posix() for p in root.rglob("*.py") for n in ast.walk(ast.parse(p.read_text()))
             if isinstance(n, ast.Constant) and isinstance(n.value, float) and n.value == MOP_LENGTH}
    assert found - paper == {"config.py"}


def test_play_backend_is_the_policys() -> None:
    from kinova_bcil.learning.policy import Policy

    assert _parsed_defaults(play, [])["backend"] == _field_default(Policy.load, "backend")


def test_help_defaults_of_options_the_config_decides() -> None:
    """Options whose None means "the config's" (it depends on --quick or the task spec): --help says the default
    the config gives, not a copy."""
    from kinova_bcil.cli.params import Sweep
    from kinova_bcil.tasks.evaluate import EvaluateConfig
    from kinova_bcil.tasks.spec import load_task

    ev = CliRunner().invoke(cli, ["evaluate", "--help"], terminal_width=1000).output
    cfg = EvaluateConfig()
    assert f"[default: {cfg.seeds}]" in ev and f"[default: {Sweep.text(cfg.lengths)}]" in ev
    assert Sweep().convert(Sweep.text(cfg.lengths), None, None) == cfg.lengths  # the text gives the same sweep
    pl = CliRunner().invoke(cli, ["play", "--help"], terminal_width=1000).output
    assert f"play_duration, {load_task().play_duration:g} s]" in pl


def test_a_real_arm_runs_length_has_one_source() -> None:
    """Without --duration a run on real arms lasts REAL_ARM_DURATION (no operator's script ends it); --help says so."""
    from kinova_bcil.tasks.rig import REAL_ARM_DURATION

    for command in ("teleop", "record"):
        out = CliRunner().invoke(cli, [command, "--help"], terminal_width=1000).output
        assert f"on real arms {REAL_ARM_DURATION:g} s" in out, command
