"""The HDF5 episode file layout, version 1: names, shapes, units and attributes in one place.

docs/data-format.md is the prose version of this module; the writer, the reader and the tests all take their names
from here so the three cannot drift apart.

Layout (one file, many episodes):

    /                               attrs: format, format_version, created, software_version, notes
    /episodes/ep_0000/              attrs: see EPISODE_ATTRS
        time        (N,)   float64  s      loop time of each cycle
        k           (N,)   int64    1      cycle index from the start of the run
        master/theta    (N, 6) float64 rad
        master/dtheta   (N, 6) float64 rad/s
        master/tau      (N, 6) float64 Nm   gravity-free
        master/tau_raw  (N, 6) float64 Nm   gravity included (the sensor's reading)
        master/cmd      (N, 6) float64 cmd_unit (rad/s in velocity mode)
        master/tau_ref  (N, 6) float64 Nm
        slave/...       the same six
        extras/<name>   (N,)   float64 scalar task signals (e.g. contact_force, N)
"""

from __future__ import annotations

import json
from importlib import metadata
from typing import Any, Final

FORMAT_NAME: Final = "kinova-bcil-episodes"
FORMAT_VERSION: Final = 1
SUPPORTED_VERSIONS: Final = frozenset({1})

EPISODES_GROUP: Final = "episodes"
EPISODE_PREFIX: Final = "ep_"
ARMS: Final = ("master", "slave")
# Order matters: it is also the column order of the packed block buffer (writer.py).
ARM_FIELDS: Final = ("theta", "dtheta", "tau", "tau_raw", "cmd", "tau_ref")
EXTRAS_GROUP: Final = "extras"

# Unit of every dataset, stored as the dataset's `unit` attribute; `cmd` takes the episode's `cmd_unit`.
FIELD_UNITS: Final = {
    "theta": "rad",
    "dtheta": "rad/s",
    "tau": "Nm",
    "tau_raw": "Nm",
    "tau_ref": "Nm",
}
TIME_UNIT: Final = "s"

CHUNK_ROWS: Final = 1000  # 1 s at 1 kHz: one chunk per second keeps the chunk index small and reads fast

# Attributes every episode carries (name -> (unit or kind, meaning)). The writer fills every one (defaults below),
# the reader refuses an episode that lacks one of REQUIRED_EPISODE_ATTRS.
EPISODE_ATTRS: Final = {
    "control_period": ("s", "control period the samples were taken at"),
    "mop_length": ("m", "mop handle length from tip to grasp point; NaN when not a mopping run"),
    "operator": ("JSON or text", "simulated operator's parameters as JSON, or a person's name"),
    "seed": ("1", "random seed of the run; -1 when none"),
    "gains": ("JSON", "bilateral-control gains (config.GainsConfig) as JSON"),
    "calibration": ("JSON", "calibration used (J, friction, gravity) as JSON"),
    "loop": ("JSON", "loop configuration (config.LoopConfig) as JSON"),
    "cmd_unit": ("text", "unit of the cmd datasets: rad/s (velocity mode), rad or Nm"),
    "software_version": ("text", "kinova-bcil version that wrote the episode"),
    "start_time": ("ISO 8601", "wall-clock start of the episode, UTC"),
    "duration": ("s", "time[-1] - time[0] + control_period of the flushed samples; 0 when empty"),
    "n_samples": ("1", "number of rows flushed to disk so far; the readable length"),
    "completed": ("bool", "True only after end(completed=True) with no sample lost"),
    "dropped_samples": ("1", "samples lost because the writer could not keep up (0 in a good episode)"),
    "notes": ("text", "free-form notes"),
    "kind": ("text", "demonstration (teleoperation, the default) or play (an autonomous run of bcil play): "
             "training reads demonstrations only unless asked"),
    "write_error": ("text", "why the writer stopped early (e.g. the disk is full); the episode then ends at its "
                    "last block written in full and is incomplete; absent when none"),
    "json_attrs": ("JSON", "list of the attribute names whose values are JSON text"),
}
REQUIRED_EPISODE_ATTRS: Final = ("control_period", "n_samples", "completed")
JSON_DEFAULT_KEYS: Final = ("gains", "calibration", "loop")

FILE_ATTRS: Final = ("format", "format_version", "created", "software_version", "notes")


def episode_name(index: int) -> str:
    """Name of the index-th episode: ep_0000, ep_0001, ... (sorts correctly up to 10000 episodes, and beyond by
    the reader's numeric sort)."""
    return f"{EPISODE_PREFIX}{index:04d}"


def episode_index(name: str) -> int:
    """Inverse of episode_name; -1 for a name that is not an episode's."""
    if not name.startswith(EPISODE_PREFIX):
        return -1
    digits = name[len(EPISODE_PREFIX) :]
    return int(digits) if digits.isdigit() else -1


def software_version() -> str:
    try:
        return metadata.version("kinova-bcil")
    except metadata.PackageNotFoundError:
        return "unknown"


def _jsonable(value: Any) -> Any:
    """Pydantic models and numpy values to plain JSON types, so configs can be passed as they are."""
    dump = getattr(value, "model_dump", None)
    if callable(dump):
        return dump(mode="json")
    tolist = getattr(value, "tolist", None)
    if callable(tolist):
        return tolist()
    raise TypeError(f"cannot store {type(value).__name__} as JSON")


INT64_MIN: Final = -(2**63)
INT64_MAX: Final = 2**63 - 1


def encode_attrs(attrs: dict[str, Any]) -> tuple[dict[str, Any], list[str]]:
    """User attributes to HDF5-storable values: dicts, lists and pydantic models become JSON text.

    Returns the encoded mapping and the names that hold JSON (stored as `json_attrs` so the reader decodes exactly
    those and never guesses from a string's look). Raises TypeError for a value HDF5 cannot hold.
    """
    out: dict[str, Any] = {}
    json_keys: list[str] = []
    for key, value in attrs.items():
        if value is None:
            continue
        if isinstance(value, int) and not isinstance(value, bool) and not INT64_MIN <= value <= INT64_MAX:
            # HDF5 stores a Python int as int64 at most; a larger one fails only once the episode has begun
            raise TypeError(f"attribute {key!r}: {value} does not fit a 64-bit integer")
        if isinstance(value, bool | int | float | str):
            out[key] = value
        elif isinstance(value, dict | list | tuple) or hasattr(value, "model_dump"):
            out[key] = json.dumps(value, default=_jsonable, sort_keys=True)
            json_keys.append(key)
        elif hasattr(value, "item") and getattr(value, "ndim", 1) == 0:
            out[key] = value.item()  # numpy scalar
        else:
            raise TypeError(f"attribute {key!r}: cannot store a {type(value).__name__} (use str, number, dict)")
    return out, json_keys


def validate_file_attrs(attrs: Any, path: object) -> int:
    """Check a file's `format` and `format_version`; return the version. Raises RecordingError (one line)."""
    from kinova_bcil.errors import RecordingError

    fmt = attrs.get("format")
    if isinstance(fmt, bytes):
        fmt = fmt.decode("utf-8", "replace")
    if fmt is None:
        raise RecordingError(f"{path}: an HDF5 file but not a {FORMAT_NAME} file (no 'format' attribute)")
    if fmt != FORMAT_NAME:
        raise RecordingError(f"{path}: an HDF5 file of format {fmt!r}, not {FORMAT_NAME!r}")
    version = attrs.get("format_version")
    try:
        v = int(version)
    except (TypeError, ValueError):
        raise RecordingError(f"{path}: {FORMAT_NAME} file with an unreadable format_version {version!r}") from None
    if v not in SUPPORTED_VERSIONS:
        known = ", ".join(str(x) for x in sorted(SUPPORTED_VERSIONS))
        raise RecordingError(
            f"{path}: {FORMAT_NAME} schema version {v} is not supported by this software (knows {known})"
        )
    return v


def json_dumps_list(names: list[str]) -> str:
    return json.dumps(sorted(names))
