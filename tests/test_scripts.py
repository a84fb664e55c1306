"""scripts/ and examples/ use the package as a user does: through its public names only. A name with a leading
underscore is the module's own, free to change or go without notice, and a script reaching for it breaks silently.

Every file is parsed with `ast` (nothing is run): `from kinova_bcil... import _x`, `import kinova_bcil._m`, and any
`obj._x` (a module's or an object's private attribute; `self._x` and `cls._x` inside a script's own class aside)
are refused, with the file and line.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
FOLDERS = ("scripts", "examples")
# (file, line's name) -> why it is there today; an entry no longer matching a use fails too (the list cannot go stale)
KNOWN: dict[tuple[str, str], str] = {}


def _private(name: str) -> bool:
    return name.startswith("_") and not (name.startswith("__") and name.endswith("__"))


def private_uses(source: str) -> list[tuple[int, str]]:
    """(line, name) of each private name of another module or object that `source` uses."""
    found: list[tuple[int, str]] = []
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.ImportFrom) and (node.module or "").split(".")[0] == "kinova_bcil":
            found += [(node.lineno, part) for part in (node.module or "").split(".") if _private(part)]
            found += [(node.lineno, a.name) for a in node.names if _private(a.name)]
        elif isinstance(node, ast.Import):
            found += [(node.lineno, part) for a in node.names if a.name.split(".")[0] == "kinova_bcil"
                      for part in a.name.split(".") if _private(part)]
        elif isinstance(node, ast.Attribute) and _private(node.attr) and not (
                isinstance(node.value, ast.Name) and node.value.id in ("self", "cls")):
            found.append((node.lineno, node.attr))
    return sorted(found)


def _files() -> list[Path]:
    return sorted(p for d in FOLDERS for p in (ROOT / d).glob("*.py"))


def test_the_scan_finds_each_form() -> None:
    src = ("from kinova_bcil.tasks.evaluate import EvaluateConfig, _conditions\n"
           "import kinova_bcil.drivers._hidden\n"
           "from kinova_bcil.drivers import arms\n"
           "x = arms._private_helper()\n"
           "y = world.slave._tau_raw\n"
           "class A:\n    def f(self):\n        return self._own, cls._own, self.__dict__, len.__name__\n"
           "from os import _exit\n")  # another package's import: not the package's private name
    assert private_uses(src) == [(1, "_conditions"), (2, "_hidden"), (4, "_private_helper"), (5, "_tau_raw")]


@pytest.mark.parametrize("path", _files(), ids=lambda p: f"{p.parent.name}/{p.name}")
def test_scripts_and_examples_use_public_names_only(path: Path) -> None:
    rel = path.relative_to(ROOT).as_posix()
    bad = [f"{rel}:{line}: {name}" for line, name in private_uses(path.read_text())
           if (rel, name) not in KNOWN]
    assert not bad, f"private names of the package used (make them public, or use the public API): {bad}"


def test_the_known_uses_are_still_there() -> None:
    for rel, name in KNOWN:
        path = ROOT / rel
        assert path.is_file() and name in {n for _, n in private_uses(path.read_text())}, (
            f"{rel} no longer uses {name}: drop its entry from KNOWN")
