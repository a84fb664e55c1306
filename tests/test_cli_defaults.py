"""Each default of a `bcil` command that mirrors a config field is that field's default: one source, no drift."""

from __future__ import annotations

from typing import Any

import click
import pytest
from click.testing import CliRunner
from pydantic import BaseModel

from kinova_bcil.cli.common import field_option
from kinova_bcil.cli.main import cli
from kinova_bcil.cli.play_cmd import play
from kinova_bcil.cli.record_cmd import record
from kinova_bcil.cli.train_cmd import train
from kinova_bcil.config import DataConfig, ModelConfig, TrainConfig, TransportConfig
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
    """--reach-gap and --slave-push are text the command parses: parsed, they are the demo's fields' defaults."""
    from kinova_bcil.cli.record_cmd import _parse_gap, _parse_push

    got = _parsed_defaults(record, ["--out", "x.h5"])
    demo = DemoConfig()
    assert _parse_gap(got["reach_gap"]) == demo.posture_clearance == (0.005, 0.04)
    assert _parse_push(got["slave_push"]) == demo.slave_push == (12.0, 1.0)
