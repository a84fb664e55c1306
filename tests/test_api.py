"""`import kinova_bcil` as a script uses it: the names of __all__, the version, and a cheap import."""

from __future__ import annotations

import ast
import importlib
import subprocess
import sys
import tomllib
from pathlib import Path

import numpy as np
import pytest

import kinova_bcil as kb

REPO = Path(__file__).resolve().parents[1]
HEAVY = ("torch", "mujoco")


def _python(code: str) -> str:
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, cwd=REPO,
                       check=False)
    assert r.returncode == 0, r.stderr
    return r.stdout.strip()


def test_import_loads_neither_torch_nor_mujoco() -> None:
    probe = f"import sys; print(sorted(m for m in {HEAVY!r} if m in sys.modules))"
    assert _python(f"import kinova_bcil; {probe}") == "[]"


def test_every_exported_name_is_the_object_of_its_module() -> None:
    names = [n for n in kb.__all__ if n != "__version__"]
    assert len(names) == len(set(names)) and set(kb.__all__) <= set(dir(kb))
    for name in names:
        home = importlib.import_module(kb._LAZY[name])
        assert getattr(kb, name) is getattr(home, name), name
        assert getattr(home, name).__doc__, f"{name} has no docstring"
    star: dict[str, object] = {}
    exec("from kinova_bcil import *", star)
    assert star["Policy"] is kb.Policy and star["__version__"] == kb.__version__
    with pytest.raises(AttributeError, match="no attribute 'Polciy'"):
        kb.Polciy  # noqa: B018 -- the attribute access is the test


def test_type_checkers_see_the_same_names() -> None:
    """The `if TYPE_CHECKING` imports (what editors and mypy see) name exactly _LAZY's names and modules."""
    tree = ast.parse(Path(kb.__file__).read_text(encoding="utf-8"))
    block = next(n for n in tree.body if isinstance(n, ast.If) and ast.unparse(n.test) == "TYPE_CHECKING")
    seen = {a.name: n.module for n in block.body if isinstance(n, ast.ImportFrom) for a in n.names}
    assert seen == kb._LAZY


def test_version_is_the_installed_distributions() -> None:
    declared = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]["version"]
    assert kb.__version__ == declared
    # a source tree that is not installed: a version that still parses, no error at import or on access
    code = ("import importlib.metadata as m\n"
            "def missing(name): raise m.PackageNotFoundError(name)\n"
            "m.version = missing\n"
            "import kinova_bcil; print(kinova_bcil.__version__)")
    assert _python(code) == "0+unknown"


def test_a_script_reads_its_recording_through_the_package(tmp_path: Path) -> None:
    """Episodes written by the recorder come back through kb.list_episodes / kb.read_episodes sample for sample."""
    from kinova_bcil.recording import RecordingFile
    from kinova_bcil.types import ArmSample, ArmState, CycleSample

    dt, lengths = 1e-3, [300, 200]
    rng = np.random.default_rng(0)
    written = [rng.standard_normal((n, 2, 6)) for n in lengths]  # (sample, master/slave, joint) angles, rad
    path = tmp_path / "demos.h5"
    with RecordingFile(path, writer="thread") as rf:
        for theta in written:
            rec = rf.begin_episode({"control_period": dt})
            z = np.zeros(6)
            for k in range(len(theta)):
                arms = [ArmSample(ArmState(theta[k, a], z, z, z, k * dt), z, z) for a in range(2)]
                rec(CycleSample(k, k * dt, arms[0], arms[1], {}))
            rec.end(completed=True)

    assert [e.n_samples for e in kb.list_episodes(path)] == lengths
    read = kb.read_episodes(path)
    assert len(read) == 2
    for ep, theta in zip(read, written, strict=True):
        assert np.array_equal(ep.master.theta, theta[:, 0]) and np.array_equal(ep.slave.theta, theta[:, 1])
    assert np.array_equal(kb.read_episode(path, 1).slave.theta, written[1][:, 1])
