"""Issue 34: no command writes over what it did not make, and a full disk is one line, for every output path of
every command, tried as a user meets them (the CLI in process, or a subprocess where the disk must fill)."""

from __future__ import annotations

import hashlib
import json
import os
import resource
import shutil
import stat
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path

import h5py
import pytest
from click.testing import CliRunner
from test_learning import synthetic_episodes, write_h5

from kinova_bcil.cli.main import cli
from kinova_bcil.config import paper_calibration, paper_gains, save_yaml
from kinova_bcil.fileio import claim_folder, pseudo_filesystem
from kinova_bcil.learning.trainer import load_checkpoint

ROOT = Path(__file__).resolve().parent.parent
TINY = ["--epochs", "1", "--window", "20", "--hidden", "8", "--layers", "1", "--val-episodes", "1", "--quiet"]
PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def run(*args: object) -> tuple[int, str]:
    r = CliRunner().invoke(cli, [str(a) for a in args])
    if r.exception is not None and not isinstance(r.exception, SystemExit):
        raise AssertionError(f"traceback for {args}: {r.exception!r}")
    return r.exit_code, r.output


def one_line_error(code: int, out: str, *needles: str) -> str:
    lines = [x for x in out.strip().splitlines() if x.strip()]
    assert code != 0, out
    assert "Traceback" not in out and "unexpected" not in out, out
    assert len(lines) == 1 and lines[0].startswith("Error:"), out
    for n in needles:
        assert n in lines[0], (n, out)
    return lines[0]


def sha(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


@pytest.fixture(scope="module")
def files(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """A recording (3 episodes of 2 s), a tiny model trained on it, a calibration and a gains YAML."""
    d = tmp_path_factory.mktemp("inputs")
    demos = write_h5(d / "demos.h5", synthetic_episodes(3, 2.0))
    code, out = run("train", demos, "--out", d / "model", *TINY)
    assert code == 0, out
    save_yaml(paper_calibration(), d / "cal.yaml")
    save_yaml(paper_gains(), d / "gains.yaml")
    return {"demos": demos, "model": d / "model", "cal": d / "cal.yaml", "gains": d / "gains.yaml"}


# --- 1. an output is never one of the command's inputs -------------------------------------------------------

def _cases(f: dict[str, Path], tmp: Path) -> dict[str, tuple[list[object], Path]]:
    """(arguments, the input they would overwrite) per case."""
    d, m, cal = f["demos"], f["model"], f["cal"]
    alias, hard = tmp / "alias.png", tmp / "hard.png"
    alias.symlink_to(d)
    os.link(d, hard)
    inside = tmp / "mf"
    inside.mkdir()
    shutil.copy(d, inside / "best.pt")
    return {
        "export onto the checkpoint": (["export", m, "--onnx", m / "best.pt"], m / "best.pt"),
        "export onto the checkpoint, --force": (["export", m / "last.pt", "--onnx", m / "last.pt", "--force"],
                                                m / "last.pt"),
        "plot onto its recording": (["plot", d, "--out", d, "--force"], d),
        "plot through a symlink": (["plot", d, "--out", alias, "--force"], d),
        "plot through a hard link": (["plot", d, "--out", hard, "--force"], d),
        "robomimic onto a demonstration": (["export-dataset", d, "--format", "robomimic", "--out", d], d),
        "play --record the --replay file": (["play", "--replay", d, "--record", d, "--duration", "0.1"], d),
        "play --record the checkpoint": (["play", m, "--record", m / "best.pt", "--duration", "0.1"], m / "best.pt"),
        "record onto --calibration": (["record", "--out", cal, "--calibration", cal, "--resume", "--duration", "0.1"],
                                      cal),
        "identify onto --calibration": (["identify", "--out", cal, "--calibration", cal, "--force"], cal),
        "teleop --view-save onto --gains": (["teleop", "--view-save", f["gains"], "--gains", f["gains"], "--duration",
                                            "0.1"], f["gains"]),
        "train with a training file in --out": (["train", inside / "best.pt", "--out", inside, "--force", *TINY],
                                                inside / "best.pt"),
    }


CASES = ["export onto the checkpoint", "export onto the checkpoint, --force", "plot onto its recording",
         "plot through a symlink", "plot through a hard link", "robomimic onto a demonstration",
         "play --record the --replay file", "play --record the checkpoint", "record onto --calibration",
         "identify onto --calibration", "teleop --view-save onto --gains", "train with a training file in --out"]


@pytest.mark.parametrize("case", CASES)
def test_an_output_is_never_one_of_the_inputs(files: dict[str, Path], tmp_path: Path, case: str) -> None:
    args, victim = _cases(files, tmp_path)[case]
    before = sha(victim)
    one_line_error(*run(*args), "never writes into its own input")
    assert sha(victim) == before


# --- 2. an existing file of another kind: refused, replaced with --force only --------------------------------

def test_export_onto_a_checkpoint_or_a_csv_is_refused_and_play_still_reads_it(files: dict[str, Path],
                                                                             tmp_path: Path) -> None:
    m = tmp_path / "model"
    shutil.copytree(files["model"], m)
    for name, looks in (("last.pt", "a PyTorch checkpoint"), ("metrics.csv", "a text file")):
        before = sha(m / name)
        one_line_error(*run("export", m, "--onnx", m / name), f"exists and is {looks}, not an ONNX model",
                       "--force")
        assert sha(m / name) == before
    assert load_checkpoint(m / "last.pt").epoch == 1  # the tester's `bcil play model` failed here


def test_force_replaces_a_file_of_another_kind_with_a_complete_one(files: dict[str, Path], tmp_path: Path) -> None:
    import onnx
    from PIL import Image

    target = tmp_path / "notes.onnx"
    shutil.copy(files["demos"], target)  # an HDF5 file under an ONNX name
    one_line_error(*run("export", files["model"], "--onnx", target), "is an HDF5 file, not an ONNX model")
    code, out = run("export", files["model"], "--onnx", target, "--force")
    assert code == 0, out
    onnx.checker.check_model(onnx.load(str(target)))
    fig = tmp_path / "fig.png"
    shutil.copy(files["demos"], fig)
    one_line_error(*run("plot", files["demos"], "--out", fig), "is an HDF5 file, not a PNG image", "--force")
    assert h5py.is_hdf5(fig)
    code, out = run("plot", files["demos"], "--out", fig, "--force")
    assert code == 0, out
    assert fig.read_bytes().startswith(PNG_SIGNATURE) and Image.open(fig).size[0] > 100
    assert sorted(p.name for p in tmp_path.iterdir()) == ["fig.png", "notes.onnx"]  # no temporary file left


def test_an_output_of_its_own_kind_is_replaced_as_before(files: dict[str, Path], tmp_path: Path) -> None:
    for _ in range(2):
        assert run("export", files["model"], "--onnx", tmp_path / "p.onnx")[0] == 0
        assert run("plot", files["demos"], "--out", tmp_path / "f.png")[0] == 0
    (tmp_path / "empty.png").touch()  # an empty file holds nothing to lose
    assert run("plot", files["demos"], "--out", tmp_path / "empty.png")[0] == 0
    assert (tmp_path / "empty.png").read_bytes().startswith(PNG_SIGNATURE)


@pytest.mark.parametrize(("option", "kind"), [("--video", "an MP4 video"), ("--view-save", "a rerun recording")])
def test_a_run_never_films_over_another_file(files: dict[str, Path], tmp_path: Path, option: str, kind: str) -> None:
    target = tmp_path / ("v.mp4" if option == "--video" else "v.rrd")
    shutil.copy(files["demos"], target)
    before = sha(target)
    for cmd in (["play", "--replay", files["demos"]], ["teleop"], ["record", "--out", tmp_path / "r.h5"]):
        one_line_error(*run(*cmd, option, target, "--duration", "0.1"), f"is an HDF5 file, not {kind}")
    assert sha(target) == before and not (tmp_path / "r.h5").exists()


def test_identify_refuses_a_yaml_that_is_not_a_calibration_before_moving(files: dict[str, Path]) -> None:
    before = sha(files["gains"])
    one_line_error(*run("identify", "--out", files["gains"], "--channel", "ident-kind"),
                   "is a text file, not a calibration YAML", "--force")
    assert sha(files["gains"]) == before


def test_two_outputs_of_one_run_at_one_path(tmp_path: Path) -> None:
    one_line_error(*run("record", "--out", tmp_path / "v.gif", "--video", tmp_path / "v.gif", "--duration", "0.1"),
                   "both name")
    assert not (tmp_path / "v.gif").exists()


def test_a_device_or_a_folder_is_never_an_output(files: dict[str, Path], tmp_path: Path) -> None:
    one_line_error(*run("plot", files["demos"], "--out", "/dev/null", "--force"), "not a regular file")
    assert stat.S_ISCHR(os.stat("/dev/null").st_mode)  # the rename would have replaced the device node
    one_line_error(*run("export", files["model"], "--onnx", tmp_path, "--force"), "is a folder")


# --- 3. /proc and /sys: "cannot write there", never "unexpected" or "0 MiB free" ------------------------------

PSEUDO: list[Callable[[dict[str, Path]], list[object]]] = [
    lambda f: ["record", "--out", "/proc/x.h5", "--duration", "0.1"],
    lambda f: ["play", "--replay", f["demos"], "--record", "/proc/x.h5", "--duration", "0.1"],
    lambda f: ["play", "--replay", f["demos"], "--video", "/proc/v.mp4", "--duration", "0.1"],
    lambda f: ["teleop", "--view-save", "/sys/v.rrd", "--duration", "0.1"],
    lambda f: ["export-dataset", f["demos"], "--out", "/proc/ds"],
    lambda f: ["export-dataset", f["demos"], "--format", "robomimic", "--out", "/sys/x.hdf5"],
    lambda f: ["export", f["model"], "--onnx", "/proc/p.onnx"],
    lambda f: ["plot", f["demos"], "--out", "/sys/f.png"],
    lambda f: ["train", f["demos"], "--out", "/proc/m", *TINY],
    lambda f: ["identify", "--out", "/proc/c.yaml"],
    lambda f: ["demo", "--quick", "--out", "/proc/r"],
    lambda f: ["evaluate", "--quick", "--out", "/sys/e"],
]


@pytest.mark.skipif(pseudo_filesystem("/proc") is None or pseudo_filesystem("/sys") is None,
                    reason="needs /proc and /sys mounted (Linux)")
@pytest.mark.parametrize("args", PSEUDO, ids=[f"{i}" for i in range(len(PSEUDO))])
def test_a_pseudo_filesystem_is_named_as_such(files: dict[str, Path], args: Callable[..., list[object]]) -> None:
    line = one_line_error(*run(*args(files)), "cannot write there", "filesystem, not a disk")
    assert "MiB free" not in line


# --- 4. train --force: the earlier model survives until the new one is complete -------------------------------

def test_train_force_keeps_the_earlier_model_through_an_interruption(files: dict[str, Path], tmp_path: Path,
                                                                     monkeypatch: pytest.MonkeyPatch) -> None:
    from kinova_bcil.cli.common import ProgressBars

    mf = tmp_path / "mf"
    shutil.copytree(files["model"], mf)
    (mf / "notes.txt").write_text("mine")
    before = {p.name: sha(p) for p in mf.iterdir()}
    args = ["train", files["demos"], "--out", mf, "--force", *TINY[2:-1], "--epochs", "3", "--lr", "0.01"]
    real_line = ProgressBars.line

    def ctrl_c_after_epoch_2(self: ProgressBars, text: str) -> None:  # the epoch's files are written by then
        real_line(self, text)
        if text.startswith("epoch 2/"):
            raise KeyboardInterrupt

    with monkeypatch.context() as mp:
        mp.setattr(ProgressBars, "line", ctrl_c_after_epoch_2)
        code, out = run(*args)
    assert code == 130 and "its earlier model is kept" in out, out
    assert {p.name: sha(p) for p in mf.iterdir()} == before  # hidden staging folder gone too
    assert load_checkpoint(mf).epoch == 1
    code, out = run(*args)  # uninterrupted: the complete new model replaces it
    assert code == 0, out
    assert load_checkpoint(mf / "last.pt").epoch == 3 and load_checkpoint(mf).train_cfg.lr == 0.01
    assert sorted(p.name for p in mf.iterdir() if p.name != "tb") == ["best.pt", "last.pt", "metrics.csv", "notes.txt"]


# --- 5. a full disk is one line, with no temporary file left, for every writer --------------------------------

# each writer in turn, in one process (one import of torch): (code, output, files left under OUT) as JSON
_WRITERS = r"""
import json, sys
from pathlib import Path
from click.testing import CliRunner
from kinova_bcil.cli.main import cli
demos, model, out = sys.argv[1:4]
tiny = json.loads(sys.argv[4])
cases = {"robomimic": ["export-dataset", demos, "--format", "robomimic", "--out", f"{out}/rm.hdf5"],
         "lerobot": ["export-dataset", demos, "--out", f"{out}/lr"],
         "onnx": ["export", model, "--onnx", f"{out}/p.onnx"],
         "plot": ["plot", demos, "--out", f"{out}/f.png"],
         "train": ["train", demos, "--out", f"{out}/m", *tiny]}
got = {}
for name, args in cases.items():
    r = CliRunner().invoke(cli, args)
    crashed = r.exception is not None and not isinstance(r.exception, SystemExit)
    got[name] = [r.exit_code, r.output, repr(r.exception) if crashed else "",
                 sorted(str(p.relative_to(out)) for p in Path(out).rglob("*") if not p.is_dir())]
print(json.dumps(got))
"""


def _check_writers(r: subprocess.CompletedProcess[str], why: str) -> None:
    assert r.returncode == 0, r.stderr[-3000:]  # a segfault (-11, or 139 from a shell) was issue 34's robomimic
    assert "Traceback" not in r.stderr and "Can't decrement" not in r.stderr, r.stderr[-3000:]
    got = json.loads(r.stdout.strip().splitlines()[-1])
    for name, (code, out, crash, left) in got.items():
        assert not crash, (name, crash)
        one_line_error(code, out, why)
        assert left == [], (name, left)  # no temporary file, nothing half-written


def _writers_env() -> dict[str, str]:
    return {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT / "tests"), str(ROOT)]), "OMP_NUM_THREADS": "1"}


def test_a_file_size_limit_is_one_line_for_every_writer(files: dict[str, Path], tmp_path: Path) -> None:
    """RLIMIT_FSIZE (no root needed): each write past 4 KiB fails with EFBIG, as one past a full disk does."""
    out = tmp_path / "out"
    out.mkdir()

    def limit() -> None:
        resource.setrlimit(resource.RLIMIT_FSIZE, (4096, 4096))

    r = subprocess.run([sys.executable, "-c", _WRITERS, str(files["demos"]), str(files["model"]), str(out),
                        json.dumps(TINY)], env=_writers_env(), capture_output=True, text=True, timeout=600,
                       preexec_fn=limit)
    _check_writers(r, "File too large")


def _mount_namespace() -> bool:
    if shutil.which("unshare") is None:
        return False
    r = subprocess.run(["unshare", "-m", "sh", "-c", "mount -t tmpfs -o size=4k none /mnt"], capture_output=True)
    return r.returncode == 0


@pytest.mark.skipif(not _mount_namespace(), reason="needs unshare -m and mount (root, or a container that allows it)")
def test_a_full_disk_is_one_line_for_every_writer(files: dict[str, Path], tmp_path: Path) -> None:
    """A 4 KiB tmpfs of its own, in a private mount namespace (nothing stays mounted): ENOSPC, as the tester's
    2 MB tmpfs gave, where robomimic died of a segfault."""
    out = tmp_path / "out"
    out.mkdir()
    script = tmp_path / "writers.py"
    script.write_text(_WRITERS)
    cmd = (f"mount -t tmpfs -o size=4k none {out} && exec {sys.executable} {script} {files['demos']} "
           f"{files['model']} {out} '{json.dumps(TINY)}'")
    r = subprocess.run(["unshare", "-m", "sh", "-c", cmd], env=_writers_env(), capture_output=True, text=True,
                       timeout=600)
    _check_writers(r, "No space left on device")


# --- 6. demo and evaluate never replace files they did not write ---------------------------------------------

def test_demo_refuses_a_folder_holding_a_users_recording(files: dict[str, Path], tmp_path: Path) -> None:
    mine = tmp_path / "demos.h5"
    shutil.copy(files["demos"], mine)
    before = sha(mine)
    one_line_error(*run("demo", "--quick", "--out", tmp_path), "holds demos.h5", "did not write")
    assert sha(mine) == before and sorted(p.name for p in tmp_path.iterdir()) == ["demos.h5"]  # not even marked


def test_evaluate_refuses_a_demo_report_whose_calibration_it_would_replace(tmp_path: Path) -> None:
    claim_folder(tmp_path, "demo", ("calibration.yaml",))  # what `bcil demo` leaves: its mark
    save_yaml(paper_calibration(), tmp_path / "calibration.yaml")
    before = sha(tmp_path / "calibration.yaml")
    one_line_error(*run("evaluate", "--quick", "--out", tmp_path), "holds calibration.yaml", "bcil evaluate")
    assert sha(tmp_path / "calibration.yaml") == before


def test_a_folder_the_command_wrote_is_its_own(tmp_path: Path) -> None:
    from kinova_bcil.errors import OutputError

    new = tmp_path / "a" / "b"
    claim_folder(new, "demo", ("report.md",))
    assert (new / ".bcil-demo").is_file()
    (new / "report.md").write_text("an earlier run's")
    claim_folder(new, "demo", ("report.md",))  # marked: its report.md is its own
    (tmp_path / "c").mkdir()
    (tmp_path / "c" / "report.md").write_text("mine")
    (tmp_path / "c" / "other.txt").write_text("mine")
    with pytest.raises(OutputError, match=r"holds report\.md"):
        claim_folder(tmp_path / "c", "demo", ("report.md",))
    claim_folder(tmp_path / "c", "demo", ("report.md",), made_by=lambda p: True)  # a report from before the mark
    (tmp_path / "d").mkdir()
    (tmp_path / "d" / "other.txt").write_text("mine")
    claim_folder(tmp_path / "d", "demo", ("report.md",))  # nothing it would replace: other files are left alone
    assert (tmp_path / "d" / "other.txt").read_text() == "mine"
