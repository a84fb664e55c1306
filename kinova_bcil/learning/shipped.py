"""Policies shipped with the package (data/policies/NAME/): a trained checkpoint a new user can play at once.

A shipped policy is a folder with `best.pt` (the checkpoint, without its optimiser state), `provenance.json`
(what made it: the command, recipe, seed, task spec and the verdicts of its report) and `references.json` (the
figures of the demonstrations it was trained on, under each profile of the task spec, so that `bcil play` judges
it without the demonstrations' files).
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

from kinova_bcil.config import DATA_DIR
from kinova_bcil.errors import LearningError

SHIPPED_DIR = DATA_DIR / "policies"
CHECKPOINT, PROVENANCE, REFERENCES = "best.pt", "provenance.json", "references.json"


def names() -> list[str]:
    """The shipped policies' names."""
    if not SHIPPED_DIR.is_dir():
        return []
    return sorted(p.name for p in SHIPPED_DIR.iterdir() if (p / CHECKPOINT).is_file())


def folder(name: str) -> Path | None:
    """The folder of the shipped policy `name`, or None when there is none of that name."""
    return SHIPPED_DIR / name if name in names() else None


def provenance(path: Path) -> dict[str, Any]:
    """A shipped policy folder's provenance.

    :raises LearningError: the file is missing or not JSON"""
    try:
        data = json.loads((path / PROVENANCE).read_text())
    except (OSError, ValueError) as e:
        raise LearningError(f"{path / PROVENANCE}: cannot read the shipped policy's provenance ({e})") from None
    if not isinstance(data, dict):
        raise LearningError(f"{path / PROVENANCE}: not a JSON object")
    return data


def describe(path: Path) -> str:
    """One line on where a shipped policy comes from."""
    p = provenance(path)
    met = p.get("meets", {})
    said = ", ".join(f"{c} {'meets' if ok else 'misses'}" for c, ok in met.items()) or "no verdicts recorded"
    return (f"shipped policy '{path.name}': `{p.get('command', '?')}` (recipe {p.get('recipe', '?')}, seed "
            f"{p.get('seed', '?')}, task spec version {p.get('task_version', '?')}); its report: {said}")


def references_of(path: Path) -> dict[str, Any]:
    """The demonstrations' figures a shipped policy is judged against, per profile (tasks.spec.Reference fields).

    :raises LearningError: the file is missing or malformed"""
    try:
        data = json.loads((path / REFERENCES).read_text())
    except (OSError, ValueError) as e:
        raise LearningError(f"{path / REFERENCES}: cannot read the shipped policy's references ({e})") from None
    if not isinstance(data, dict) or not all(isinstance(v, dict) for v in data.values()):
        raise LearningError(f"{path / REFERENCES}: not one object per profile")
    return data


def jsonable(x: Any) -> Any:
    """Floats that JSON can hold: NaN and infinities as None."""
    if isinstance(x, float) and not math.isfinite(x):
        return None
    if isinstance(x, (list, tuple)):
        return [jsonable(v) for v in x]
    if isinstance(x, dict):
        return {k: jsonable(v) for k, v in x.items()}
    return x
