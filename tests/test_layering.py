"""The house plan's layers (docs: /work/shared/DESIGN.md "The layers"), checked on the source itself.

Every module of the package is parsed with `ast` (nothing is imported), every import statement in it -- at module
level, inside a function or under `if TYPE_CHECKING` alike -- becomes an edge to the deepest module of the package it
names (relative imports resolved against the importing module's package). Then:

- the graph has no cycle (a cycle is named module by module, with the line of each import);
- imports point down only: cli -> tasks -> export -> calibration -> control/learning/recording -> runtime -> drivers
  -> config -> types/fileio/interrupt -> errors, within a top-level package anything goes (the cycle check still holds);
- control/ and learning/ know no driver; above drivers/ only tasks/ (the Rig builds its world) touches the
  simulator's registry.

A rule the code breaks today is not weakened: the import is listed in KNOWN_EXCEPTIONS with its reason, so the list
is the to-do, and an entry that no longer matches an import fails too (the list cannot go stale).
"""

from __future__ import annotations

import ast
from dataclasses import dataclass
from pathlib import Path

import pytest

import kinova_bcil

PACKAGE = "kinova_bcil"
ROOT = Path(kinova_bcil.__file__).resolve().parent

# Top to bottom. Each entry is a top-level package (or module) of kinova_bcil; one level may hold peers, which do
# not import each other unless SIDEWAYS says so. The package's own __init__ (its Python API) is above them all.
LEVELS: list[tuple[str, ...]] = [
    ("cli",),
    ("tasks",),
    ("export",),
    ("calibration",),
    ("control", "learning", "recording"),
    ("runtime",),
    ("drivers",),
    ("config",),
    ("types", "fileio", "interrupt"),  # interrupt: signals as Ctrl-C, and worker pools that never outlive us
    ("errors",),  # the typed errors every layer raises, fileio's one-line write errors among them
]
# Peer imports the plan itself describes (DESIGN lists these in this order, one above the other).
SIDEWAYS: dict[tuple[str, str], str] = {
    ("learning", "recording"): "learning/'s dataset is read from the HDF5 episodes through recording/'s reader",
}
# Packages that must not import a package below them all the same (DESIGN's "rules that keep the house easy").
KNOWS_NO_DRIVER = ("control", "learning")
SIM_REGISTRY = f"{PACKAGE}.drivers.sim.registry"
MAY_TOUCH_SIM_REGISTRY = ("tasks", "drivers")

# (importer, imported module, rule) -> why it is there today. Each is a known breach of the plan, to be fixed.
KNOWN_EXCEPTIONS: dict[tuple[str, str, str], str] = {
    (f"{PACKAGE}.cli.identify_cmd", SIM_REGISTRY, "sim-registry"):
        "`bcil identify --interface kinova-sim` builds the bare arm's world in the command, not in a task",
}


@dataclass(frozen=True)
class Edge:
    src: str
    dst: str
    line: int

    def __str__(self) -> str:
        return f"{self.src} -> {self.dst} ({_path(self.src)}:{self.line})"


def _modules() -> dict[str, tuple[Path, bool]]:
    """Every module of the package by dotted name: (file, is a package's __init__)."""
    out: dict[str, tuple[Path, bool]] = {}
    for p in sorted(ROOT.rglob("*.py")):
        parts = [PACKAGE, *p.relative_to(ROOT).with_suffix("").parts]
        is_pkg = parts[-1] == "__init__"
        out[".".join(parts[:-1] if is_pkg else parts)] = (p, is_pkg)
    return out


MODULES = _modules()


def _path(module: str) -> str:
    return str(MODULES[module][0].relative_to(ROOT.parent))


def _deepest(name: str) -> str | None:
    """The deepest module of the package that `name` (a module, or a module's attribute) lies in."""
    while name and name not in MODULES:
        name = name.rpartition(".")[0]
    return name or None


def _imports(module: str) -> list[Edge]:
    path, is_pkg = MODULES[module]
    here = module if is_pkg else module.rpartition(".")[0]
    edges: list[Edge] = []
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"), str(path))):
        targets: list[str] = []
        if isinstance(node, ast.Import):
            targets = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = here.split(".")[: len(here.split(".")) - (node.level - 1)]
                assert base, f"{path}:{node.lineno}: relative import beyond the package"
                frm = ".".join(base + ([node.module] if node.module else []))
            else:
                frm = node.module or ""
            # `from a import b`: b is a module when a/b.py exists, else a name defined in a
            targets = [f"{frm}.{a.name}" if f"{frm}.{a.name}" in MODULES else frm for a in node.names]
        for t in targets:
            if t == PACKAGE or t.startswith(PACKAGE + "."):
                dst = _deepest(t)
                if dst is not None and dst != module:
                    edges.append(Edge(module, dst, node.lineno))
    return edges


GRAPH: dict[str, list[Edge]] = {m: _imports(m) for m in MODULES}


def _component(module: str) -> str:
    """The top-level package (or module) `module` belongs to; "" for the package's own __init__."""
    parts = module.split(".")
    return parts[1] if len(parts) > 1 else ""


def _level(component: str) -> int:
    if component == "":
        return -1  # the package's API face, above everything
    for i, level in enumerate(LEVELS):
        if component in level:
            return i
    raise AssertionError(f"{component!r} is in no layer of LEVELS: place it in the plan")


def _cycles(graph: dict[str, list[Edge]]) -> list[list[Edge]]:
    """One cycle through each strongly connected component of more than one module (Tarjan's algorithm)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    sccs: list[list[str]] = []

    def visit(v: str) -> None:  # the package's graph is a few hundred edges deep at most: recursion is fine
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for e in graph[v]:
            if e.dst not in index:
                visit(e.dst)
                low[v] = min(low[v], low[e.dst])
            elif e.dst in on_stack:
                low[v] = min(low[v], index[e.dst])
        if low[v] == index[v]:
            scc = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                scc.append(w)
                if w == v:
                    break
            if len(scc) > 1:
                sccs.append(sorted(scc))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    out = []
    for scc in sccs:  # the shortest way back to the component's first module, breadth first
        members, start = set(scc), scc[0]
        prev: dict[str, Edge] = {}
        frontier = [start]
        while frontier and start not in prev:
            nxt = []
            for v in frontier:
                for e in graph[v]:
                    if e.dst in members and e.dst not in prev:
                        prev[e.dst] = e
                        nxt.append(e.dst)
            frontier = nxt
        path, v = [], start
        while True:
            e = prev[v]
            path.append(e)
            v = e.src
            if v == start:
                break
        out.append(path[::-1])
    return out


def _breaches() -> dict[tuple[str, str, str], Edge]:
    """Every import that breaks a layering rule, keyed (importer, imported, rule); the first line if several."""
    out: dict[tuple[str, str, str], Edge] = {}
    for edges in GRAPH.values():
        for e in edges:
            a, b = _component(e.src), _component(e.dst)
            rules = []
            if a != b:
                la, lb = _level(a), _level(b)
                if lb < la:
                    rules.append("up")
                elif lb == la and (a, b) not in SIDEWAYS:
                    rules.append("sideways")
                if a in KNOWS_NO_DRIVER and b == "drivers":
                    rules.append("knows-a-driver")
            if e.dst == SIM_REGISTRY and a not in MAY_TOUCH_SIM_REGISTRY:
                rules.append("sim-registry")
            for r in rules:
                out.setdefault((e.src, e.dst, r), e)
    return out


def test_the_graph_is_read_from_the_source() -> None:
    """The parse sees what the modules are known to import, relative and in-function imports included."""
    assert f"{PACKAGE}.cli.common" in MODULES and f"{PACKAGE}.drivers.sim" in MODULES
    dsts = {e.dst for e in GRAPH[f"{PACKAGE}.tasks.session"]}
    assert {f"{PACKAGE}.drivers.arms", f"{PACKAGE}.config"} <= dsts
    # `from kinova_bcil.drivers.sim import registry` inside a function names the module registry, not sim/__init__
    assert SIM_REGISTRY in {e.dst for e in GRAPH[f"{PACKAGE}.tasks.demo.chain"]}  # identify, in the function
    assert sum(len(v) for v in GRAPH.values()) > 200


def test_cycle_finder_names_a_cycle() -> None:
    """The finder itself, on a made-up graph with one cycle of three and a tail: it names exactly that cycle."""
    g = {"a": [Edge("a", "b", 1)], "b": [Edge("b", "c", 2)], "c": [Edge("c", "a", 3), Edge("c", "d", 4)], "d": []}
    (cycle,) = _cycles(g)
    assert [(e.src, e.dst) for e in cycle] == [("a", "b"), ("b", "c"), ("c", "a")]
    assert _cycles({"a": [Edge("a", "b", 1)], "b": []}) == []


def test_no_import_cycle() -> None:
    cycles = _cycles(GRAPH)
    assert not cycles, "import cycle(s):\n" + "\n".join("  " + "\n  ".join(map(str, c)) + "\n" for c in cycles)


def test_every_package_has_a_layer() -> None:
    for m in MODULES:
        _level(_component(m))


def test_imports_point_down_only() -> None:
    found = _breaches()
    new = [f"{k[2]}: {e}" for k, e in sorted(found.items()) if k not in KNOWN_EXCEPTIONS]
    assert not new, "imports against the house plan's layers (fix, or list in KNOWN_EXCEPTIONS with a reason):\n  " \
        + "\n  ".join(new)
    stale = [k for k in KNOWN_EXCEPTIONS if k not in found]
    assert not stale, f"KNOWN_EXCEPTIONS no longer match an import (remove them): {stale}"


@pytest.mark.parametrize(("src", "dst", "rule"), [
    ("kinova_bcil.drivers.arms", "kinova_bcil.tasks.session", "up"),
    ("kinova_bcil.control.bilateral", "kinova_bcil.drivers.model", "knows-a-driver"),
    ("kinova_bcil.recording.reader", "kinova_bcil.learning.dataset", "sideways"),
    ("kinova_bcil.cli.main", SIM_REGISTRY, "sim-registry"),
])
def test_a_breach_is_caught(monkeypatch: pytest.MonkeyPatch, src: str, dst: str, rule: str) -> None:
    """Each rule, on one import added to the real graph, is reported under its name."""
    monkeypatch.setitem(GRAPH, src, [*GRAPH[src], Edge(src, dst, 1)])
    assert (src, dst, rule) in _breaches()
