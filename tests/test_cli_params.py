"""The CLI's parameter types (cli/params.py): a transport interface, a range LO:HI and a sweep LO:HI:STEP that cannot
be used are refused while the command line is parsed, in click's one usage line (exit status 2), before any work;
a good one reaches the command as the numbers it says."""

from __future__ import annotations

import pytest
from click.testing import CliRunner

from kinova_bcil.cli.main import cli
from kinova_bcil.cli.record_cmd import record
from kinova_bcil.tasks.record import spread_lengths


def usage_error(args: list[str], option: str) -> str:
    """The one line click prints for a bad value of `option`; the run must not have started."""
    r = CliRunner().invoke(cli, args)
    lines = [ln for ln in r.output.splitlines() if ln.startswith("Error:")]
    assert r.exit_code == 2, r.output
    assert "Traceback" not in r.output and len(lines) == 1, r.output
    assert lines[0].startswith(f"Error: Invalid value for '{option}': "), r.output
    return lines[0]


@pytest.mark.parametrize("args", [
    ["teleop", "--master-interface", "bogus"], ["record", "--out", "x.h5", "--slave-interface", "can"],
    ["play", "--slave-interface", "Kinova-Sim"], ["identify", "--out", "c.yaml", "--interface", ""],
    ["info", "--interface", "nope"],
])
def test_an_unknown_interface_is_a_usage_error(args: list[str]) -> None:
    option = next(a for a in args if a.endswith("interface"))
    line = usage_error(args, option)
    assert "unknown CAN interface" in line and "available: " in line and "kinova-sim" in line and "virtual" in line


def test_known_interfaces_pass() -> None:
    """The project's three, and python-can's own (virtual), reach the command unchanged."""
    for name in ("kinova-sim", "kinova-usb", "kinova-api", "virtual"):
        with record.make_context("record", ["--out", "x.h5", "--master-interface", name]) as ctx:
            assert ctx.params["master_interface"] == name


@pytest.mark.parametrize(("option", "value"), [
    ("--mop-length", v) for v in ["x", "0.2", "0.4:nan", "0.5:0.4", "0.4:0.5:0.6", ":", "inf", "0.4:0.8"]
] + [
    ("--reach-gap", v) for v in ["nan", "-1", "0.05:0.01", "1", "0:0.2", "a:b"]
] + [
    ("--slave-push", v) for v in ["nan:1", "12", "12:0", "-1:1", "100:1", "0:0", "1:2:3", ""]
])
def test_a_bad_range_is_a_usage_error(option: str, value: str) -> None:
    line = usage_error(["record", "--out", "x.h5", option, value], option)
    assert repr(value) in line and ": give " in line


@pytest.mark.parametrize(("option", "value", "want"), [
    ("--mop-length", "0.5", (0.5, 0.5)), ("--mop-length", "0.46:0.55", (0.46, 0.55)),
    ("--reach-gap", "0.02", (0.02, 0.02)), ("--reach-gap", "0.01:0.03", (0.01, 0.03)),
    ("--slave-push", "0", None), ("--slave-push", "0.0", None), ("--slave-push", "8:2.5", (8.0, 2.5)),
    ("--slave-push", "0:1", (0.0, 1.0)),
])
def test_a_good_range_reaches_the_command(option: str, value: str, want: tuple[float, float] | None) -> None:
    with record.make_context("record", ["--out", "x.h5", option, value]) as ctx:
        assert ctx.params[option[2:].replace("-", "_")] == want


def test_lengths_spread_over_the_episodes_as_before() -> None:
    """One length is every episode's; LO:HI spreads from LO to HI, and one episode takes the middle."""
    assert spread_lengths(0.48, 0.48, 3) == [0.48] * 3
    assert spread_lengths(0.46, 0.55, 3) == pytest.approx([0.46, 0.505, 0.55])
    assert spread_lengths(0.46, 0.56, 1) == pytest.approx([0.51])


@pytest.mark.parametrize(("value", "says"), [
    ("0.5:0.4:0.01", "LO <= HI"), ("wide", "LO:HI:STEP"), ("0.4:0.5", "LO:HI:STEP"), ("0.4:0.5:0", "0 < STEP"),
    ("0.1:0.6:0.0001", "at most 1000"), ("nan:0.5:0.1", "0 < LO"),
])
def test_a_bad_sweep_is_a_usage_error(value: str, says: str) -> None:
    line = usage_error(["evaluate", "--lengths", value], "--lengths")
    assert says in line


def test_a_sweep_reaches_evaluate_as_its_lengths() -> None:
    from kinova_bcil.cli.evaluate_cmd import evaluate

    with evaluate.make_context("evaluate", ["--lengths", "0.44:0.48:0.02"]) as ctx:
        assert ctx.params["lengths"] == [0.44, 0.46, 0.48]
    with evaluate.make_context("evaluate", []) as ctx:  # not given: the config's (or --quick's) sweep
        assert ctx.params["lengths"] is None


def test_the_help_names_the_forms() -> None:
    r = CliRunner().invoke(cli, ["record", "--help"], terminal_width=1000)
    assert r.exit_code == 0
    lines = {ln.split()[0]: ln for ln in r.output.splitlines() if ln.strip().startswith("--")}
    assert "LO:HI" in lines["--mop-length"] and "LO:HI" in lines["--reach-gap"]
    assert "STD:TIME" in lines["--slave-push"] and "INTERFACE" in lines["--master-interface"]
