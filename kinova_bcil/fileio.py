"""Writing files so that a crash never leaves a half-written one: a temporary file, then a rename. And the checks
of an output path before a command starts: never one of its inputs, never a file of another kind unasked, never a
place with no disk behind it."""

from __future__ import annotations

import contextlib
import errno
import fnmatch
import json
import os
import re
import secrets
import tempfile
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path

from kinova_bcil.errors import OutputError, first_line

# a write that fails for want of room: a full disk, a quota, a file-size limit
DISK_FULL_ERRNOS = frozenset({errno.ENOSPC, errno.EDQUOT, errno.EFBIG})
# the kernel's views, no disk behind them: a file "created" there fails, or writes a kernel setting
PSEUDO_FILESYSTEMS = frozenset({"proc", "sysfs", "cgroup", "cgroup2", "debugfs", "tracefs", "securityfs", "pstore",
                                "bpf", "configfs", "efivarfs", "fusectl", "devpts", "mqueue", "binfmt_misc",
                                "selinuxfs", "nsfs", "autofs"})


@contextlib.contextmanager
def atomic_path(target: Path) -> Iterator[Path]:
    """Yield a temporary path beside `target`; on success it is renamed onto `target`, on failure removed.

    The name is chosen before the file is made, so a Ctrl-C or SIGTERM (raised anywhere in the main thread) at any
    point, even inside the call that creates it, leaves no temporary file behind."""
    target = Path(target)
    directory = target.parent if str(target.parent) else Path(".")
    tmp_path: Path | None = None
    try:
        for _ in range(100):
            tmp_path = directory / f".{target.name}.{secrets.token_hex(4)}.tmp"
            try:  # O_EXCL: never someone else's file; the mode is 0666 less the umask, as open() gives
                fd = os.open(tmp_path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666)
            except FileExistsError:
                tmp_path = None
                continue
            os.close(fd)
            break
        else:
            raise FileExistsError(errno.EEXIST, "no free temporary name", str(directory))
        assert tmp_path is not None
        yield tmp_path
        # the data on disk before the name points at it: a crash after the rename never leaves an empty file
        with open(tmp_path, "rb+") as f:
            os.fsync(f.fileno())
        os.replace(tmp_path, target)
        with contextlib.suppress(OSError):  # the rename itself on disk (not every filesystem opens folders)
            dfd = os.open(directory, os.O_RDONLY)
            try:
                os.fsync(dfd)
            finally:
                os.close(dfd)
    except BaseException:
        if tmp_path is not None:
            with contextlib.suppress(OSError):
                tmp_path.unlink()
        raise


def atomic_write_text(target: Path, text: str) -> None:
    with atomic_path(target) as tmp:
        tmp.write_text(text, encoding="utf-8")


def atomic_write_bytes(target: Path, data: bytes) -> None:
    with atomic_path(target) as tmp:
        tmp.write_bytes(data)


def write_error(e: BaseException) -> str:
    """Why a write failed, in a few words: the system's text ("No space left on device"), found also inside the
    long messages of the libraries that wrap it (pyarrow's "[errno 28] ...", HDF5's "error message = '...'")."""
    if isinstance(e, OSError) and isinstance(e.errno, int) and e.errno > 0:
        return os.strerror(e.errno)  # not e.strerror: pyarrow puts its whole message there
    text = str(e)
    m = re.search(r"\[errno \d+\] ([^;\n]+)", text) or re.search(r"error message = '([^']+)'", text)
    return m.group(1).strip() if m else first_line(e)


def _mounts() -> list[tuple[str, str]]:
    """(mount point, filesystem type) of every mount, in mount order; empty where /proc/self/mounts is missing."""
    try:
        text = Path("/proc/self/mounts").read_text(encoding="utf-8", errors="replace")
    except OSError:
        return []
    out = []
    for line in text.splitlines():
        parts = line.split()
        if len(parts) >= 3:  # spaces in a mount point are written as octal escapes (\040)
            out.append((re.sub(r"\\([0-7]{3})", lambda m: chr(int(m.group(1), 8)), parts[1]), parts[2]))
    return out


def pseudo_filesystem(path: str | os.PathLike[str]) -> str | None:
    """"MOUNT is the kernel's TYPE filesystem, not a disk" when `path` lies on /proc, /sys or the like, else None.

    By the mount table, not by free space: such filesystems report 0 bytes free, which would read as a full disk."""
    real = os.path.realpath(os.path.abspath(path))
    best = ("", "")
    for mount, fstype in _mounts():  # the longest mount point holding the path; the later of two on one point
        inside = real == mount or real.startswith(mount.rstrip("/") + "/")
        if inside and len(mount) >= len(best[0]):
            best = (mount, fstype)
    if best[1] in PSEUDO_FILESYSTEMS:
        return f"{best[0]} is the kernel's {best[1]} filesystem, not a disk"
    return None


def check_writable(target: Path) -> None:
    """Raise OSError with a clear message when `target` cannot be created or replaced."""
    target = Path(target)
    parent = target.parent if str(target.parent) else Path(".")
    if (why := pseudo_filesystem(parent)) is not None:
        raise OSError(f"{target}: cannot write there: {why}; choose a path on a disk")
    if not parent.is_dir():
        raise OSError(f"{target}: folder {parent} does not exist")
    if not os.access(parent, os.W_OK):
        raise OSError(f"{target}: folder {parent} is not writable")
    if target.exists() and not os.access(target, os.W_OK):
        raise OSError(f"{target}: file is not writable")


def prepare_folder(folder: Path) -> None:
    """Create `folder` (with parents) and prove a file can be written in it; OSError with a clear message if not.

    A real write, not os.access: access() says yes to root on a folder a read-only mount or a quota still refuses."""
    folder = Path(folder)
    if (why := pseudo_filesystem(folder)) is not None:
        raise OSError(f"{folder}: cannot write there: {why}; choose a folder on a disk")
    try:
        folder.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryFile(dir=folder):
            pass
    except OSError as e:
        raise OSError(f"{folder}: cannot write in this folder ({e.strerror or e})") from None


# --- what an output path may be -----------------------------------------------------------------------------------

HEAD_BYTES = 4096  # enough for every signature below (HDF5 may sit after a user block of 512, 1024 or 2048 bytes)


@dataclass(frozen=True)
class FileKind:
    """A kind of file a command writes: its name in messages, and a test of an existing file (path, first bytes)."""

    what: str
    test: Callable[[Path, bytes], bool]


def _is_onnx(path: Path, head: bytes) -> bool:
    # every ONNX file begins with field 1 (ir_version, a varint): checked first so that no large file is parsed
    if not head.startswith(b"\x08"):
        return False
    try:
        import onnx
    except ImportError:  # cannot look inside: a file that begins as ONNX does is taken for one
        return True
    try:
        model = onnx.load(str(path), load_external_data=False)
    except Exception:  # not a protobuf, or not a model: either way not an ONNX file
        return False
    return model.ir_version > 0 and len(model.graph.node) > 0


HDF5 = FileKind("an HDF5 file", lambda _p, h: any(h[o : o + 8] == b"\x89HDF\r\n\x1a\n" for o in (0, 512, 1024, 2048)))
PNG = FileKind("a PNG image", lambda _p, h: h.startswith(b"\x89PNG\r\n\x1a\n"))
GIF = FileKind("a GIF image", lambda _p, h: h[:6] in (b"GIF87a", b"GIF89a"))
MP4 = FileKind("an MP4 video", lambda _p, h: h[4:8] == b"ftyp")
RRD = FileKind("a rerun recording", lambda _p, h: h.startswith(b"RRF"))
ONNX = FileKind("an ONNX model", _is_onnx)
ZIP = FileKind("a zip archive", lambda _p, h: h.startswith(b"PK\x03\x04"))


def _head(path: Path) -> bytes:
    with open(path, "rb") as f:
        return f.read(HEAD_BYTES)


def looks_like(path: Path, head: bytes | None = None) -> str:
    """What an existing file is, for a message: one of the kinds above, a checkpoint, text, or "a file"."""
    head = _head(path) if head is None else head
    if not head:
        return "an empty file"
    for kind in (HDF5, PNG, GIF, MP4, RRD):
        if kind.test(path, head):
            return kind.what
    if ZIP.test(path, head):  # torch.save writes a zip
        return "a PyTorch checkpoint" if path.suffix == ".pt" else ZIP.what
    if b"\x00" not in head:
        with contextlib.suppress(UnicodeDecodeError):
            head.decode("utf-8")
            return "a text file"
    return "a file of another kind"


def same_file(a: str | os.PathLike[str], b: str | os.PathLike[str]) -> bool:
    """Whether two paths name one file: the same inode (a hard link, a symlink), or the same resolved path."""
    try:
        return os.path.samefile(a, b)
    except OSError:  # one of them missing
        return os.path.realpath(a) == os.path.realpath(b)


Inputs = Iterable[tuple[str, str | os.PathLike[str] | None]]


def check_output(target: str | os.PathLike[str], kind: FileKind, option: str, inputs: Inputs = (),
                 force: bool | None = None) -> Path:
    """`target` as a Path if a command may write its output there; else OutputError, one line naming `option`.

    Refused: one of the command's `inputs` ((what it is, path) pairs; None paths skipped), however named; a
    folder, a device, a FIFO or a socket (the rename onto it would replace the node); a folder that cannot take a
    file (check_writable); and an existing file that is not `kind` unless `force` (None: the command has no --force,
    so the hint says to remove it). An existing file of the kind, or an empty one, is replaced: the command's own
    output from an earlier run.
    """
    p = Path(target)
    for what, src in inputs:
        if src is not None and same_file(p, src):
            named = "" if os.fspath(src) == os.fspath(p) else f" ({os.fspath(src)})"
            raise OutputError(f"{option} {p} is {what}{named}: a command never writes into its own input; "
                              "choose another name")
    try:
        check_writable(p)
    except OSError as e:
        raise OutputError(f"{option} {e}") from None
    if p.is_dir():
        raise OutputError(f"{option} {p}: is a folder; give a file name")
    if p.exists() and not p.is_file():
        raise OutputError(f"{option} {p}: is not a regular file (a device, a FIFO or a socket); choose a file name")
    if p.is_file() and not force:
        try:
            head = _head(p)
        except OSError as e:
            raise OutputError(f"{option} {p}: exists and cannot be read ({write_error(e)})") from None
        if head and not kind.test(p, head):
            hint = "pass --force to replace it" if force is False else "remove it"
            raise OutputError(f"{option} {p}: exists and is {looks_like(p, head)}, not {kind.what}; {hint}, or "
                              "choose another name")
    return p


def check_outputs_differ(outputs: Inputs) -> None:
    """Refuse two outputs of one command at the same path ((option, path) pairs; None skipped): one would
    overwrite the other."""
    seen: list[tuple[str, str | os.PathLike[str]]] = []
    for option, path in outputs:
        if path is None:
            continue
        for other, earlier in seen:
            if same_file(path, earlier):
                raise OutputError(f"{option} and {other} both name {path}: give each its own file")
        seen.append((option, path))


def check_output_folder(folder: str | os.PathLike[str], option: str, inputs: Inputs = (),
                        writes: Sequence[str] = ()) -> Path:
    """`folder` as a Path if a command may write its output folder there; else OutputError, one line.

    Refused: a place with no disk (/proc, /sys), an existing file, and a folder holding one of the command's
    `inputs` under a name it writes there (`writes`: glob patterns of the names)."""
    p = Path(folder)
    if (why := pseudo_filesystem(p)) is not None:
        raise OutputError(f"{option} {p}: cannot write there: {why}; choose a folder on a disk")
    if p.exists() and not p.is_dir():
        raise OutputError(f"{option} {p}: exists and is not a folder")
    for what, src in inputs:
        if src is None:
            continue
        s = Path(src)
        if p.is_dir() and same_file(s.parent, p) and any(fnmatch.fnmatch(s.name, g) for g in writes):
            raise OutputError(f"{option} {p}: the command writes {s.name} there, and {s} is {what}: a command never "
                              "writes into its own input; choose another folder")
    return p


OWNER_MARK = ".bcil-{owner}"  # an empty hidden file: this folder is the named command's output


def claim_folder(folder: str | os.PathLike[str], owner: str, replaces: Sequence[str], option: str = "--out",
                 made_by: Callable[[Path], bool] | None = None) -> Path:
    """Make `folder` the output folder of `bcil OWNER`, whose files (`replaces`: glob patterns) it may replace.

    A new or empty folder is created and marked (OWNER_MARK); a marked one, or one `made_by` recognises as an
    earlier run's (from before the mark), is the command's own. A folder that holds files of those names the
    command did not write is refused (OutputError): a user's recordings there must never be replaced.
    """
    p = check_output_folder(folder, option)
    mark = p / OWNER_MARK.format(owner=owner)
    if p.is_dir() and not mark.exists() and not (made_by is not None and made_by(p)):
        theirs = sorted(e.name for e in p.iterdir() if any(fnmatch.fnmatch(e.name, g) for g in replaces))
        if theirs:
            more = ", ..." if len(theirs) > 4 else ""
            raise OutputError(f"{option} {p} holds {', '.join(theirs[:4])}{more}, which `bcil {owner}` replaces "
                              "but did not write there: choose a new or empty folder")
    try:
        prepare_folder(p)
        if not mark.exists():
            atomic_write_text(mark, f"written by bcil {owner}: the files it writes here are replaced by its next "
                              "run\n")
    except OSError as e:
        raise OutputError(f"{option} {e}") from None
    return p


def json_keys(path: Path, keys: Sequence[str]) -> bool:
    """Whether `path` is a JSON object holding every one of `keys` (how a report an earlier run wrote is known)."""
    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return False
    return isinstance(doc, dict) and all(k in doc for k in keys)
