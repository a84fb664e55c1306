"""`bcil train` as a user runs it: precision auto and its fallback, the model folder (occupied, locked, no side
effect on failure), a diverging run, --resume against its checkpoint, Ctrl-C, a read-only or full disk, and the
one-line report of an unexpected exception (traceback with --debug)."""

from __future__ import annotations

import fcntl
import os
import shutil
import signal
import subprocess
import sys
from pathlib import Path

import click
import numpy as np
import pytest
from click.testing import CliRunner
from test_learning import synthetic_episodes, write_h5

from kinova_bcil.cli.main import cli
from kinova_bcil.config import DataConfig, ModelConfig, TrainConfig
from kinova_bcil.errors import LearningError
from kinova_bcil.learning.trainer import bf16_unavailable, load_checkpoint, train

ROOT = Path(__file__).resolve().parent.parent
TINY = ["--epochs", "1", "--window", "20", "--hidden", "8", "--layers", "1", "--val-episodes", "1"]


@pytest.fixture(scope="module")
def data(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_h5(tmp_path_factory.mktemp("data") / "d.h5", synthetic_episodes(3, 2.0))


def _bcil(*args: str) -> tuple[int, str]:
    r = CliRunner().invoke(cli, list(args))
    return r.exit_code, r.output


def _one_line_error(rc: int, out: str, *words: str) -> None:
    assert rc != 0, out
    lines = out.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("Error: "), out
    assert "Traceback" not in out
    for w in words:
        assert w in out, out


def _env(**extra: str) -> dict[str, str]:
    return {**os.environ, "PYTHONPATH": str(ROOT), "OMP_NUM_THREADS": "1", **extra}


# --- precision ---------------------------------------------------------------------------------------------------
def test_precision_auto_records_what_ran(data: Path, tmp_path: Path) -> None:
    rc, out = _bcil("train", str(data), "--out", str(tmp_path / "m"), *TINY, "--precision", "auto")
    assert rc == 0, out
    expect = "bf16" if bf16_unavailable("cpu") is None else "float32"
    assert f"precision {expect}" in out
    ck = load_checkpoint(tmp_path / "m")
    assert ck.precision == expect and ck.train_cfg.precision == "auto"


@pytest.mark.slow
def test_without_bf16_auto_falls_back_and_explicit_bf16_is_refused(data: Path, tmp_path: Path) -> None:
    """ONEDNN_MAX_CPU_ISA=AVX2 (read when oneDNN starts, hence a new process) imitates a CPU without AVX-512 bf16
    or AMX: oneDNN's bf16 LSTM then fails, as on the AMD EPYC of issue 16."""
    env = _env(ONEDNN_MAX_CPU_ISA="AVX2")
    bcil = [sys.executable, "-m", "kinova_bcil.cli.main"]
    probe = subprocess.run([sys.executable, "-c", "from kinova_bcil.learning.trainer import bf16_unavailable as b;"
                            "print(b('cpu'))"], env=env, capture_output=True, text=True, check=True)
    assert "primitive descriptor" in probe.stdout, probe.stdout
    r = subprocess.run([*bcil, "train", str(data), "--out", str(tmp_path / "bf"), *TINY, "--precision", "bf16"],
                       env=env, capture_output=True, text=True, timeout=300)
    assert r.returncode == 1 and "Traceback" not in r.stderr, r.stderr
    assert r.stderr.strip().count("\n") == 0 and "--precision bf16: this cpu cannot train a bf16 LSTM" in r.stderr
    assert not (tmp_path / "bf").exists()  # refused before any work
    r = subprocess.run([*bcil, "train", str(data), "--out", str(tmp_path / "auto"), *TINY, "--precision", "auto"],
                       env=env, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    assert "precision float32 (auto: the cpu cannot run a bf16 LSTM)" in r.stderr
    assert load_checkpoint(tmp_path / "auto").precision == "float32"


# --- the model folder ----------------------------------------------------------------------------------------------
def test_an_occupied_folder_is_refused_unless_force_or_resume(data: Path, tmp_path: Path) -> None:
    out = tmp_path / "m"
    assert _bcil("train", str(data), "--out", str(out), *TINY)[0] == 0
    before = {p.name: p.read_bytes() for p in out.iterdir() if p.is_file()}
    rc, msg = _bcil("train", str(data), "--out", str(out), *TINY, "--lr", "0.01")
    _one_line_error(rc, msg, "is not empty", "--resume", "--force")
    assert {p.name: p.read_bytes() for p in out.iterdir() if p.is_file()} == before  # nothing replaced
    (out / "epoch_009.pt").write_bytes(b"an older run's snapshot")
    (out / "notes.txt").write_text("mine")
    rc, msg = _bcil("train", str(data), "--out", str(out), *TINY, "--lr", "0.01", "--force")
    assert rc == 0, msg
    assert load_checkpoint(out / "last.pt").train_cfg.lr == 0.01
    assert not (out / "epoch_009.pt").exists() and (out / "notes.txt").read_text() == "mine"
    _one_line_error(*_bcil("train", str(data), "--out", str(out), *TINY, "--force", "--resume"), "give one")


def test_a_folder_in_training_is_locked(data: Path, tmp_path: Path) -> None:
    out = tmp_path / "m"
    out.mkdir()
    fd = os.open(out, os.O_RDONLY)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)  # what a running `bcil train` holds
        _one_line_error(*_bcil("train", str(data), "--out", str(out), *TINY), "another training is writing")
        assert list(out.iterdir()) == []
    finally:
        os.close(fd)
    assert _bcil("train", str(data), "--out", str(out), *TINY)[0] == 0
    assert [p.name for p in out.iterdir() if p.name.startswith(".")] == []  # no lock file left behind


def test_a_failing_train_has_no_side_effects(data: Path, tmp_path: Path) -> None:
    empty = write_h5(tmp_path / "empty.h5", [])
    deep = tmp_path / "a" / "b" / "c"
    _one_line_error(*_bcil("train", str(empty), "--out", str(deep), *TINY), "no episodes")
    assert not (tmp_path / "a").exists()
    _one_line_error(*_bcil("train", str(data), "--out", str(deep), *TINY, "--resume"), "no last.pt")
    assert not (tmp_path / "a").exists()
    cwd = os.getcwd()
    os.chdir(tmp_path)
    try:
        _one_line_error(*_bcil("train", str(data), "--out", "", *TINY), "--out is empty")
    finally:
        os.chdir(cwd)
    assert not (tmp_path / "best.pt").exists()
    _one_line_error(*_bcil("train", str(data), "--out", str(data), *TINY), "exists and is not a folder")


@pytest.mark.parametrize("lr", ["inf", "nan", "1e30", "0", "-1"])
def test_an_absurd_learning_rate_is_refused(data: Path, tmp_path: Path, lr: str) -> None:
    _one_line_error(*_bcil("train", str(data), "--out", str(tmp_path / "m"), *TINY, "--lr", lr), "lr")
    assert not (tmp_path / "m").exists()


def test_a_diverging_run_stops_in_one_line_and_keeps_the_last_good_epoch(tmp_path: Path) -> None:
    """The API takes an unchecked config: lr 1e30 makes the first Adam step blow the weights up."""
    eps = synthetic_episodes(3, 2.0)
    tcfg = TrainConfig(max_epochs=3).model_copy(update={"lr": 1e30})
    with pytest.raises(LearningError, match=r"epoch 1: the .* became (nan|inf) .*nothing was saved.*lower --lr"):
        train(eps, tmp_path / "m", ModelConfig(hidden_size=8, num_layers=1), DataConfig(window=20, val_episodes=1),
              tcfg)
    assert not (tmp_path / "m" / "best.pt").exists() and not (tmp_path / "m" / "last.pt").exists()


def test_resume_refuses_options_that_contradict_the_checkpoint(data: Path, tmp_path: Path) -> None:
    out = str(tmp_path / "m")
    assert _bcil("train", str(data), "--out", out, *TINY)[0] == 0
    _one_line_error(*_bcil("train", str(data), "--out", out, "--epochs", "2", "--hidden", "64", "--layers", "2",
                           "--resume"), "--hidden 64 (checkpoint: 8)", "--layers 2 (checkpoint: 1)")
    _one_line_error(*_bcil("train", str(data), "--out", out, "--epochs", "2", "--lr", "0.5", "--resume"),
                    "--lr 0.5 (checkpoint: 0.001)")
    assert load_checkpoint(Path(out) / "last.pt").epoch == 1
    rc, msg = _bcil("train", str(data), "--out", out, "--epochs", "2", "--hidden", "8", "--resume")  # agrees
    assert rc == 0, msg
    assert load_checkpoint(Path(out) / "last.pt").epoch == 2


@pytest.mark.slow
def test_ctrl_c_in_train_does_not_speak_of_arms(data: Path, tmp_path: Path) -> None:
    p = subprocess.Popen([sys.executable, "-m", "kinova_bcil.cli.main", "train", str(data), "--out",
                          str(tmp_path / "m"), *TINY[2:], "--epochs", "100000", "--patience", "100000"],
                         env=_env(), stderr=subprocess.PIPE, text=True,
                         # a shell without job control starts background jobs with SIGINT ignored, and Python
                         # then never raises KeyboardInterrupt: give the child the default a terminal gives
                         preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    assert p.stderr is not None
    for line in p.stderr:
        if line.startswith("epoch 1/"):
            break
    p.send_signal(signal.SIGINT)
    rest = p.stderr.read()
    assert p.wait(timeout=60) == 130
    assert "interrupted" in rest and "arms" not in rest and "Traceback" not in rest, rest
    assert load_checkpoint(tmp_path / "m" / "last.pt").epoch >= 1


# --- the disk ------------------------------------------------------------------------------------------------------
def _mount_namespace() -> bool:
    if shutil.which("unshare") is None:
        return False
    r = subprocess.run(["unshare", "-m", "sh", "-c", "mount -t tmpfs -o size=1m none /mnt"], capture_output=True)
    return r.returncode == 0


needs_mounts = pytest.mark.skipif(not _mount_namespace(), reason="needs unshare -m and mount (root in a container)")


@pytest.mark.slow
@needs_mounts
@pytest.mark.parametrize(("opts", "why"), [("ro,size=1m", "Read-only file system"),
                                           ("size=4k", "No space left on device")])
def test_train_on_a_read_only_or_full_disk_is_one_line(data: Path, tmp_path: Path, opts: str, why: str) -> None:
    """A tmpfs of its own in a private mount namespace: read-only, or too small for one checkpoint."""
    mnt = tmp_path / "mnt"
    mnt.mkdir()
    cmd = f"mount -t tmpfs -o {opts} none {mnt} && exec {sys.executable} -m kinova_bcil.cli.main train {data} " \
          f"--out {mnt}/m {' '.join(TINY)}"
    r = subprocess.run(["unshare", "-m", "sh", "-c", cmd], env=_env(), capture_output=True, text=True, timeout=300)
    err = [ln for ln in r.stderr.splitlines() if ln.startswith("Error")]
    assert r.returncode == 1 and "Traceback" not in r.stderr and len(err) == 1, r.stderr
    assert why in err[0], r.stderr


# --- unexpected exceptions -----------------------------------------------------------------------------------------
def test_an_unexpected_exception_is_one_line_and_debug_shows_the_traceback(monkeypatch: pytest.MonkeyPatch) -> None:
    @click.command("boom")
    def boom() -> None:
        np.linalg.cholesky(-np.eye(2))  # a third-party library's own exception, no project error type

    cli.add_command(boom)
    try:
        r = CliRunner().invoke(cli, ["boom"])
        assert r.exit_code == 1 and r.output.count("\n") == 1, r.output
        assert r.output.startswith("Error: bcil boom: unexpected LinAlgError: Matrix is not positive definite")
        assert "--debug" in r.output
        r = CliRunner().invoke(cli, ["--debug", "boom"])
        assert isinstance(r.exception, np.linalg.LinAlgError)  # raised through: the traceback reaches the user
        monkeypatch.setenv("BCIL_DEBUG", "1")
        r = CliRunner().invoke(cli, ["boom"])
        assert isinstance(r.exception, np.linalg.LinAlgError)
    finally:
        cli.commands.pop("boom")


@pytest.mark.slow
def test_the_demo_names_its_stage_in_an_unexpected_error(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """A torch failure in the train stage (the oneDNN error of issue 16 had this shape) is one line naming it."""
    import kinova_bcil.learning.trainer as trainer

    def broken(*_a: object, **_k: object) -> None:
        raise RuntimeError("could not create a primitive descriptor for the LSTM forward propagation primitive")

    monkeypatch.setattr(trainer, "train", broken)
    r = CliRunner().invoke(cli, ["demo", "--quick", "--out", str(tmp_path / "r")])
    assert r.exit_code == 1, r.output
    last = r.output.strip().splitlines()[-1]
    assert last.startswith("Error: bcil demo (train): unexpected RuntimeError: could not create"), r.output
    assert "--precision float32" in last and "Traceback" not in r.output


# --- progress ------------------------------------------------------------------------------------------------------
def test_progress_bars_on_a_terminal_plain_lines_otherwise(data: Path, tmp_path: Path) -> None:
    import io

    from kinova_bcil.cli.common import ProgressBars
    from kinova_bcil.learning.dataset import load_episodes

    term = io.StringIO()
    bars = ProgressBars(enabled=True, file=term)
    lines: list[str] = []
    train(load_episodes([data]), tmp_path / "t", ModelConfig(hidden_size=8, num_layers=1),
          DataConfig(window=20, val_episodes=1), TrainConfig(max_epochs=2, batch_size=16), progress=lines.append,
          tick=bars.tick)
    bars.close()
    shown = term.getvalue()
    # tqdm redraws at most every 0.1 s and a closed bar is wiped: what is sure to show is each bar's first frame
    assert "epochs: " in shown and "/2 [" in shown and "batches: " in shown and "/5 [" in shown, shown
    assert "<" in shown and "it/s]" in shown, shown  # elapsed<remaining, and the rate
    assert lines[1].startswith("estimate: ") and " min for 2 epoch(s) of 5 batches" in lines[1], lines
    rc, out = _bcil("train", str(data), "--out", str(tmp_path / "p"), *TINY)  # CliRunner: not a terminal
    assert rc == 0 and "it/s" not in out and "%|" not in out and "epoch 1/1" in out, out


# --- torchrun ------------------------------------------------------------------------------------------------------
@pytest.mark.slow
def test_torchrun_two_processes_train_as_one(data: Path, tmp_path: Path) -> None:
    """Two gloo ranks, each with its shard of every batch (25 series: shards of 13 and 12, then 3 and 2), end one
    epoch (and Adam) with the weights of a single process on the same global batches."""
    args = ["train", str(data), *TINY, "--batch-size", "25", "--lr", "0.01", "--quiet"]
    one = subprocess.run([sys.executable, "-m", "kinova_bcil.cli.main", *args, "--out", str(tmp_path / "one")],
                         env=_env(), capture_output=True, text=True, timeout=300)
    assert one.returncode == 0, one.stderr
    two = subprocess.run([sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node=2",
                          "-m", "kinova_bcil.cli.main", *args, "--out", str(tmp_path / "two")],
                         env=_env(), capture_output=True, text=True, timeout=300)
    assert two.returncode == 0, two.stderr
    assert two.stdout.count("best validation MSE") == 1  # rank 0 alone reports
    a, b = load_checkpoint(tmp_path / "one" / "last.pt"), load_checkpoint(tmp_path / "two" / "last.pt")
    sa, sb = a.model.state_dict(), b.model.state_dict()
    assert max(float((sa[k] - sb[k]).abs().max()) for k in sa) < 1e-5
    assert abs(a.history[0]["train_mse"] - b.history[0]["train_mse"]) < 1e-6
    assert abs(a.history[0]["val_mse"] - b.history[0]["val_mse"]) < 1e-6
    assert sorted(p.name for p in (tmp_path / "two").iterdir()) == ["best.pt", "last.pt", "metrics.csv"]
