"""Configs: the shipped files are the paper's numbers, and bad files are refused with one line."""

from __future__ import annotations

from pathlib import Path

import pytest

from kinova_bcil.config import (
    ArmConfig,
    CalibrationConfig,
    GainsConfig,
    LoopConfig,
    TransportConfig,
    default_arm,
    default_loop,
    load_yaml,
    paper_calibration,
    paper_gains,
    save_yaml,
)
from kinova_bcil.errors import ConfigError


def test_shipped_files_hold_the_paper_tables() -> None:
    g = paper_gains()
    assert g.kp == [9, 16, 16, 4, 9, 16] and g.kd == [6, 8, 8, 4, 6, 8]
    assert g.kf == [0.13, 0.05, 0.05, 0.10, 0.2, 0.2] and g.M == [0.2, 0.5, 0.5, 0.3, 0.1, 0.1]
    assert (g.omega, g.g, g.g_dob) == (30.0, 20.0, 10.0)
    assert paper_calibration().inertia == [0.939, 1.32, 1.32, 0.363, 0.196, 0.246]
    loop = default_loop()
    assert loop.control_period == 0.001 and loop.decimation == 20
    assert default_arm().torque_limit == [40, 80, 40, 20, 20, 20]
    # the pydantic defaults and the shipped files agree
    assert GainsConfig() == g and CalibrationConfig().inertia == paper_calibration().inertia


def test_every_field_documents_its_unit() -> None:
    for model in (ArmConfig, CalibrationConfig, GainsConfig, LoopConfig, TransportConfig):
        for name, f in model.model_fields.items():
            assert f.description, f"{model.__name__}.{name} has no description"


@pytest.mark.parametrize(
    ("text", "needle"),
    [
        ("kp: [1, 2, 3]\n", "field 'kp'"),
        ("omega: -3\n", "field 'omega'"),
        ("kp: [1, 2, 3, 4, 5, .nan]\n", "NaN"),
        ("Kp: [1, 2, 3, 4, 5, 6]\n", "field 'Kp'"),
        ("kp: [1, 2\n", "not valid YAML"),
        ("- 1\n- 2\n", "expected a mapping"),
    ],
)
def test_bad_gains_file_gives_one_line(tmp_path: Path, text: str, needle: str) -> None:
    p = tmp_path / "gains.yaml"
    p.write_text(text)
    with pytest.raises(ConfigError) as e:
        load_yaml(p, GainsConfig)
    msg = str(e.value)
    assert "\n" not in msg and str(p) in msg and needle in msg


def test_network_period_must_be_a_multiple(tmp_path: Path) -> None:
    p = tmp_path / "loop.yaml"
    p.write_text("control_period: 0.001\nnetwork_period: 0.0215\n")
    with pytest.raises(ConfigError, match="whole multiple"):
        load_yaml(p, LoopConfig)


def test_missing_file(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="no such file"):
        load_yaml(tmp_path / "nope.yaml", GainsConfig)


def test_save_round_trip(tmp_path: Path) -> None:
    c = CalibrationConfig(inertia=[1, 2, 3, 4, 5, 6], source="test")
    p = tmp_path / "cal.yaml"
    save_yaml(c, p)
    assert load_yaml(p, CalibrationConfig) == c
    assert not list(tmp_path.glob(".*tmp"))
