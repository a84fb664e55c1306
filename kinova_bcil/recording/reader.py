"""Reading episode files back: whole episodes as numpy arrays, or just their summaries.

Every failure is a RecordingError with one line naming the file and what is wrong. A cut episode reads up to its
last flushed block (`n_samples`), never past it.
"""

from __future__ import annotations

import json
import math
import os
import stat
import warnings
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import Any

import h5py
import numpy as np
import numpy.typing as npt

from kinova_bcil.errors import RecordingError, RecordingWarning, first_line
from kinova_bcil.recording import schema
from kinova_bcil.types import N_JOINTS

F64 = npt.NDArray[np.float64]


@dataclass(slots=True)
class ArmTrace:
    """One arm over an episode; every field (N, 6) float64 in SI units (rad, rad/s, Nm; cmd in cmd_unit)."""

    theta: F64
    dtheta: F64
    tau: F64
    tau_raw: F64
    cmd: F64
    tau_ref: F64


@dataclass(slots=True)
class EpisodeInfo:
    """An episode's summary, read without its data."""

    name: str
    n_samples: int
    duration: float  # s
    completed: bool
    mop_length: float  # m, NaN when not given
    attrs: dict[str, Any] = field(default_factory=dict)


@dataclass(slots=True)
class EpisodeData:
    name: str
    time: F64  # (N,) s
    master: ArmTrace
    slave: ArmTrace
    extras: dict[str, F64]  # name -> (N,)
    attrs: dict[str, Any]  # JSON attributes decoded
    completed: bool
    mop_length: float  # m, NaN when not given
    k: npt.NDArray[np.int64] = field(default_factory=lambda: np.zeros(0, dtype=np.int64))  # (N,) cycle index

    @property
    def n_samples(self) -> int:
        return int(self.time.shape[0])

    @property
    def control_period(self) -> float:
        return float(self.attrs["control_period"])


@contextmanager
def open_episode_file(path: str | os.PathLike[str]) -> Iterator[h5py.File]:
    """Open and validate an episode file for reading; RecordingError for anything that is not one."""
    p = os.fspath(path)
    if not os.path.exists(p):
        raise RecordingError(f"{p}: no such file")
    if os.path.isdir(p):
        raise RecordingError(f"{p}: is a folder, not an episode file")
    if not stat.S_ISREG(os.stat(p).st_mode):  # a FIFO or a device would block the open, or read without end
        raise RecordingError(f"{p}: not a regular file")
    try:
        f = h5py.File(p, "r")
    except OSError as exc:
        text = str(exc)
        # HDF5's own words for a file another process holds ("unable to lock file"); "sblock" or "block" in a
        # truncated file's message is not a lock
        if "unable to lock file" in text.lower():
            raise RecordingError(f"{p}: file is open for writing by another process") from None
        if not h5py.is_hdf5(p):
            raise RecordingError(f"{p}: not an HDF5 file") from None
        if "truncated" in text.lower() or "eof" in text.lower():
            raise RecordingError(f"{p}: the file is truncated (cut short on disk); it cannot be read") from None
        first = text.strip().splitlines()[0] if text.strip() else "unreadable"
        raise RecordingError(f"{p}: cannot open ({first})") from None
    try:
        schema.validate_file_attrs(f.attrs, p)
        if schema.EPISODES_GROUP not in f or not isinstance(f[schema.EPISODES_GROUP], h5py.Group):
            raise RecordingError(f"{p}: missing group /{schema.EPISODES_GROUP}")
        yield f
    finally:
        f.close()


def _plain(value: Any) -> Any:
    if isinstance(value, bytes):
        return value.decode("utf-8", "replace")
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    return value


def decode_attrs(raw: h5py.AttributeManager, where: str) -> dict[str, Any]:
    attrs = {key: _plain(raw[key]) for key in raw}
    try:
        json_keys = json.loads(attrs.get("json_attrs", "[]"))
    except (TypeError, ValueError):
        raise RecordingError(f"{where}: attribute json_attrs is not a JSON list") from None
    # valid JSON is not enough: "Infinity" or "3" decode to numbers, which name no attributes
    if not isinstance(json_keys, list) or not all(isinstance(k, str) for k in json_keys):
        raise RecordingError(f"{where}: attribute json_attrs is not a JSON list of attribute names")
    for key in json_keys:
        if key in attrs:
            try:
                attrs[key] = json.loads(attrs[key])
            except (TypeError, ValueError):
                raise RecordingError(f"{where}: attribute {key} is not valid JSON") from None
    return attrs


def half_made(g: h5py.Group) -> bool:
    """True for an episode whose write failed as it began: it lacks an attribute every begun episode has."""
    return any(key not in g.attrs for key in schema.REQUIRED_EPISODE_ATTRS)


def _half_made_line(path: str, name: str) -> str:
    return (f"{path}: episode {name} was never fully begun (its write failed before its attributes were stored); "
            "every reader skips it")


def _episode_names(f: h5py.File) -> list[str]:
    """The file's episodes in recording order; a half-made one is left out with one warning, so that one failed
    write never costs the episodes beside it."""
    root = f[schema.EPISODES_GROUP]
    for n in root:
        if not isinstance(root.get(n, getlink=True), h5py.HardLink):
            raise RecordingError(f"{f.filename}: /{schema.EPISODES_GROUP}/{n} is a link, not an episode; refused")
    names = []
    for n in sorted((n for n in root if schema.episode_index(n) >= 0), key=schema.episode_index):
        g = root[n]
        if isinstance(g, h5py.Group) and half_made(g):
            warnings.warn(_half_made_line(f.filename, n), RecordingWarning, stacklevel=3)
            continue
        names.append(n)
    return names


def _info(path: str, g: h5py.Group) -> EpisodeInfo:
    where = f"{path}: episode {g.name.rsplit('/', 1)[-1]}"
    attrs = decode_attrs(g.attrs, where)
    for key in schema.REQUIRED_EPISODE_ATTRS:
        if key not in attrs:
            raise RecordingError(f"{where} has no attribute {key!r}")
    mop = attrs.get("mop_length", math.nan)
    try:
        n_samples = int(attrs["n_samples"])
        duration = float(attrs.get("duration", 0.0))
        mop_length = float(mop) if mop is not None else math.nan
    except (TypeError, ValueError, OverflowError):
        raise RecordingError(
            f"{where}: attribute n_samples, duration or mop_length is not a number "
            f"({attrs.get('n_samples')!r}, {attrs.get('duration')!r}, {mop!r})"
        ) from None
    if n_samples < 0:
        raise RecordingError(f"{where}: negative n_samples {n_samples}")
    return EpisodeInfo(
        name=g.name.rsplit("/", 1)[-1],
        n_samples=n_samples,
        duration=duration,
        completed=bool(attrs["completed"]),
        mop_length=mop_length,
        attrs=attrs,
    )


def list_episodes(path: str | os.PathLike[str]) -> list[EpisodeInfo]:
    """Summaries of every episode in the file (complete or not), in recording order."""
    p = os.fspath(path)
    with open_episode_file(p) as f, _damage(p):
        root = f[schema.EPISODES_GROUP]
        return [_info(p, root[name]) for name in _episode_names(f)]


def file_attrs(path: str | os.PathLike[str]) -> dict[str, Any]:
    """The file's own attributes (format, format_version, created, software_version, notes)."""
    with open_episode_file(path) as f:
        return {key: _plain(f.attrs[key]) for key in f.attrs}


def _own_storage(where: str, g: h5py.Group, name: str) -> None:
    """Refuse a link to another file, and a dataset whose data lives in other files (external storage, a virtual
    dataset): an episode file must not make the reader read any other file of the machine as joint angles."""
    parent = g
    for part in name.split("/"):
        link = parent.get(part, getlink=True)
        if isinstance(link, h5py.ExternalLink):
            raise RecordingError(f"{where}: {name} is a link to another file ({link.filename}); refused")
        if isinstance(link, h5py.SoftLink):
            raise RecordingError(f"{where}: {name} is a soft link; an episode file holds its own data")
        if link is None:
            return
        parent = parent[part]
    if isinstance(parent, h5py.Dataset) and (
        parent.external is not None or parent.is_virtual
    ):
        raise RecordingError(f"{where}: dataset {name} keeps its data in other files; refused")


def _dataset(where: str, g: h5py.Group, name: str, n: int, width: int) -> Any:
    _own_storage(where, g, name)
    if name not in g or not isinstance(g[name], h5py.Dataset):
        raise RecordingError(f"{where} has no dataset {name}")
    ds = g[name]
    expect_tail = (width,) if width else ()
    if ds.shape[1:] != expect_tail:
        raise RecordingError(f"{where}: dataset {name} has shape {ds.shape}, expected (N, {width or ''})")
    if ds.shape[0] < n:
        raise RecordingError(f"{where}: dataset {name} has {ds.shape[0]} rows but n_samples is {n}")
    return ds[:n]


def _read(path: str, g: h5py.Group) -> EpisodeData:
    info = _info(path, g)
    where = f"{path}: episode {info.name}"
    n = info.n_samples
    time = np.asarray(_dataset(where, g, "time", n, 0), dtype=np.float64)
    k = np.asarray(_dataset(where, g, "k", n, 0), dtype=np.int64) if "k" in g else np.arange(n, dtype=np.int64)
    # rows a failed write left unwritten (zeros, or old bytes) break the cycle count: read only up to the first
    # row that does not follow its predecessor, and call such an episode incomplete
    good = _written_rows(time, k)
    if good < n:
        info.attrs["unwritten_rows"] = n - good
        info.completed = False
        n = good
        time, k = time[:n], k[:n]
    arms: list[ArmTrace] = []
    for arm in schema.ARMS:
        fields = {
            fld: np.asarray(_dataset(where, g, f"{arm}/{fld}", n, N_JOINTS), dtype=np.float64)
            for fld in schema.ARM_FIELDS
        }
        arms.append(ArmTrace(**fields))
    # a chunk never written reads as HDF5's fill value, 0: a row in which both arms sit at exactly 0 rad on every
    # joint, after rows that did not, is such a hole (a real arm never reads twelve exact zeros)
    zero = np.all(arms[0].theta == 0.0, axis=1) & np.all(arms[1].theta == 0.0, axis=1)
    if n and not zero[0] and zero.any():
        cut = int(np.argmax(zero))
        info.attrs["unwritten_rows"] = int(info.attrs.get("unwritten_rows", 0)) + n - cut
        info.completed = False
        n = cut
        time, k = time[:n], k[:n]
        arms = [ArmTrace(**{f: getattr(a, f)[:n] for f in schema.ARM_FIELDS}) for a in arms]
    extras: dict[str, F64] = {}
    if schema.EXTRAS_GROUP in g:
        eg = g[schema.EXTRAS_GROUP]
        for name in eg:
            extras[name] = np.asarray(_dataset(where, eg, name, n, 0), dtype=np.float64)
    return EpisodeData(
        name=info.name,
        time=time,
        master=arms[0],
        slave=arms[1],
        extras=extras,
        attrs=info.attrs,
        completed=info.completed,
        mop_length=info.mop_length,
        k=k,
    )


def _written_rows(time: F64, k: npt.NDArray[np.int64]) -> int:
    """Length of the prefix whose cycle index counts up by one per row and whose time is finite and increasing."""
    if time.size == 0:
        return 0
    bad = (np.diff(k) != 1) | ~(np.diff(time) > 0)
    first_bad = int(np.argmax(bad)) + 1 if bad.any() else time.size
    finite = np.isfinite(time)
    if not finite.all():
        first_bad = min(first_bad, int(np.argmin(finite)))
    return first_bad


@contextmanager
def _damage(p: str) -> Iterator[None]:
    """HDF5's errors inside a damaged file (an object past the end of a file cut by a full disk) as one line."""
    try:
        yield
    except RecordingError:
        raise
    except (KeyError, OSError, RuntimeError, ValueError) as exc:
        first = first_line(exc).strip("'\"")
        raise RecordingError(f"{p}: the file is damaged and cannot be read ({first})") from None


def verify_file(path: str | os.PathLike[str]) -> None:
    """Check a file about to be appended to, without reading its samples: every episode's attributes, and no link
    or dataset that reaches into another file. RecordingError naming the first problem."""
    p = os.fspath(path)
    with open_episode_file(p) as f, _damage(p):
        root = f[schema.EPISODES_GROUP]
        for name in _episode_names(f):
            g = root[name]
            where = f"{p}: episode {name}"
            _info(p, g)
            names: list[str] = []
            g.visit_links(names.append)  # links too, unlike visit()
            for sub in names:
                _own_storage(where, g, sub)


def read_episodes(path: str | os.PathLike[str], include_incomplete: bool = False) -> list[EpisodeData]:
    """Every completed episode of the file (and the incomplete ones too when asked), in recording order."""
    p = os.fspath(path)
    with open_episode_file(p) as f, _damage(p):
        root = f[schema.EPISODES_GROUP]
        out = []
        for name in _episode_names(f):
            if include_incomplete or _info(p, root[name]).completed:
                out.append(_read(p, root[name]))
        return out


def read_episode(path: str | os.PathLike[str], episode: int | str) -> EpisodeData:
    """One episode by index (0 is ep_0000) or by name, complete or not."""
    p = os.fspath(path)
    name = schema.episode_name(episode) if isinstance(episode, int) else episode
    with open_episode_file(p) as f, _damage(p):
        root = f[schema.EPISODES_GROUP]
        if name not in root:
            have = _episode_names(f)
            span = f"{have[0]}..{have[-1]}" if have else "none"
            raise RecordingError(f"{p}: no episode {name} (episodes: {span})")
        if isinstance(root[name], h5py.Group) and half_made(root[name]):
            raise RecordingError(_half_made_line(p, name))
        return _read(p, root[name])
