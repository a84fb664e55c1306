"""The `bcil` command group. Each command lives in its own module; this file only gathers them."""

from __future__ import annotations

import importlib

import click

from kinova_bcil.cli.common import BcilGroup


@click.group(cls=BcilGroup)
@click.version_option(package_name="kinova-bcil")
@click.option("--debug", is_flag=True, envvar="BCIL_DEBUG",
              help="show the traceback of an unexpected error (also BCIL_DEBUG=1)")
def cli(debug: bool) -> None:
    """Bilateral control-based imitation learning for velocity-controlled Kinova Gen2 arms."""


# (module, attribute) of every command; a module still missing (being written) is skipped, not fatal
_COMMANDS = [
    ("kinova_bcil.cli.info_cmd", "info"),
    ("kinova_bcil.cli.identify_cmd", "identify"),
    ("kinova_bcil.cli.teleop_cmd", "teleop"),
    ("kinova_bcil.cli.record_cmd", "record"),
    ("kinova_bcil.cli.inspect_cmd", "inspect"),
    ("kinova_bcil.cli.inspect_cmd", "plot"),
    ("kinova_bcil.cli.train_cmd", "train"),
    ("kinova_bcil.cli.train_cmd", "export"),
    ("kinova_bcil.cli.play_cmd", "play"),
    ("kinova_bcil.cli.demo_cmd", "demo"),
    ("kinova_bcil.cli.evaluate_cmd", "evaluate"),
    ("kinova_bcil.cli.export_cmd", "export_dataset"),
    ("kinova_bcil.cli.hw_cmd", "hw"),
]

for _mod, _attr in _COMMANDS:
    try:
        _m = importlib.import_module(_mod)
    except ModuleNotFoundError as _e:
        if _e.name != _mod:
            raise
        continue
    cli.add_command(getattr(_m, _attr))

if __name__ == "__main__":  # `python -m kinova_bcil.cli.main`, as `bcil`
    cli()
