"""Issue 20: bad inputs, interruptions and faults, each tried as a user meets them (the CLI, a subprocess, h5py)."""

from __future__ import annotations

import errno
import os
import shutil
import signal
import stat
import subprocess
import sys
import time
from pathlib import Path

import h5py
import numpy as np
import pytest
from click.testing import CliRunner

from kinova_bcil.cli.main import cli
from kinova_bcil.config import (
    CUTOFF_CEILING,
    KP_CEILING,
    MAX_MISSED_CEILING,
    REPLY_TIMEOUT_CEILING,
    STOP_LATENCY_CEILING,
)

ROOT = Path(__file__).resolve().parent.parent
BCIL = [sys.executable, "-c", "import sys; from kinova_bcil.cli.main import cli; sys.argv[0] = \"bcil\"; cli()"]


def run(*args: str) -> tuple[int, str]:
    r = CliRunner().invoke(cli, list(args))
    if r.exception is not None and not isinstance(r.exception, SystemExit):
        raise AssertionError(f"traceback for {args}: {r.exception!r}")
    return r.exit_code, r.output


def one_line_error(code: int, out: str, *needles: str) -> None:
    lines = [x for x in out.strip().splitlines() if x.strip()]
    assert code != 0, out
    assert "Traceback" not in out, out
    assert lines and lines[-1].startswith("Error:"), out
    for n in needles:
        assert n in lines[-1], (n, out)


def env(extra: dict[str, str] | None = None, inject: bool = False) -> dict[str, str]:
    e = dict(os.environ)
    path = [str(ROOT / "tests" / "faultinject")] if inject else []
    e["PYTHONPATH"] = os.pathsep.join([*path, str(ROOT), e.get("PYTHONPATH", "")])
    e.update(extra or {})
    return e


def bcil(*args: str, cwd: Path, extra: dict[str, str] | None = None, inject: bool = False,
         timeout: float = 120) -> subprocess.CompletedProcess[str]:
    return subprocess.run([*BCIL, *args], cwd=cwd, env=env(extra, inject), capture_output=True, text=True,
                          timeout=timeout)


@pytest.fixture(scope="module")
def demo_file(tmp_path_factory: pytest.TempPathFactory) -> Path:
    d = tmp_path_factory.mktemp("rec")
    code, out = run("record", "--out", str(d / "a.h5"), "--episodes", "2", "--duration", "1", "--quiet")
    assert code == 0, out
    return d / "a.h5"


# --- 1. a full disk while recording ---------------------------------------------------------------------------

@pytest.mark.slow
def test_disk_full_ends_the_episode_at_its_last_block_written(tmp_path: Path) -> None:
    """The disk (simulated by tests/faultinject: another process takes all but 32 MiB once the file passes 1 MB)
    fills 1.4 s into the episode: the episode ends at its last block written in full, incomplete, with the reason,
    and the file stays readable; the replay of it runs on rows that were written."""
    out = tmp_path / "full.h5"
    spec = f"{out}:{300 * 2**20}:{10**6}:{32 * 2**20}"
    r = bcil("record", "--out", str(out), "--episodes", "3", "--duration", "5", "--quiet", cwd=tmp_path,
             extra={"BCIL_FAULT_DISK": spec}, inject=True)
    assert r.returncode == 1 and "Traceback" not in r.stderr, r.stderr
    assert "left on the disk" in r.stderr.strip().splitlines()[-1]
    with h5py.File(out, "r") as f:  # h5py itself, not the project's reader
        g = f["episodes/ep_0000"]
        n = int(g.attrs["n_samples"])
        assert 0 < n < 5000 and n % 100 == 0 and not g.attrs["completed"]
        assert "left on the disk" in str(g.attrs["write_error"])
        assert np.array_equal(g["k"][:n], np.arange(n)) and np.all(g["master/theta"][:n].any(axis=1))
        assert list(f["episodes"]) == ["ep_0000"]  # the run stopped there: no second episode begun
    p = bcil("play", "--replay", str(out), "--duration", "0.5", cwd=tmp_path)
    assert p.returncode == 0, p.stderr


@pytest.mark.slow
def test_disk_full_mid_write_leaves_a_file_the_reader_refuses_in_one_line(tmp_path: Path) -> None:
    """No room left at all (ENOSPC inside a block's write): HDF5's metadata points past the end of the file; the
    reader says so in one line instead of a traceback, and nothing is replayed from it."""
    out = tmp_path / "full.h5"
    r = bcil("record", "--out", str(out), "--duration", "5", "--quiet", cwd=tmp_path,
             extra={"BCIL_FAULT_DISK": f"{out}:{300 * 2**20}:{10**6}:0"}, inject=True)
    assert r.returncode == 1 and r.stderr.strip().splitlines()[-1].startswith("Error:"), r.stderr
    for args in (("inspect", str(out)), ("play", "--replay", str(out), "--duration", "0.5")):
        p = bcil(*args, cwd=tmp_path)
        assert p.returncode == 1 and "Traceback" not in p.stderr, p.stderr
        assert p.stderr.strip().splitlines()[-1].startswith("Error:")


def _copy_with(demo_file: Path, tmp_path: Path, edit: object) -> Path:
    p = tmp_path / "edited.h5"
    shutil.copy(demo_file, p)
    with h5py.File(p, "r+") as f:
        edit(f["episodes/ep_0000"])  # type: ignore[operator]
    return p


def test_reader_never_trusts_rows_that_were_not_written(demo_file: Path, tmp_path: Path) -> None:
    def zero_tail(g: h5py.Group) -> None:  # what a failed write leaves: n_samples ahead of rows still zero
        for name in ("time", "k", "master/theta", "slave/theta"):
            g[name][-100:] = 0
    p = _copy_with(demo_file, tmp_path, zero_tail)
    from kinova_bcil.recording.reader import read_episode
    ep = read_episode(p, 0)
    assert ep.n_samples == 900 and not ep.completed and ep.attrs["unwritten_rows"] == 100
    assert np.all(ep.master.theta.any(axis=1))


def test_replay_refuses_a_jump_no_demonstration_could_contain(demo_file: Path, tmp_path: Path) -> None:
    def jump(g: h5py.Group) -> None:
        g["master/theta"][500:, 1] = 0.0  # 3.4 rad in one millisecond
    p = _copy_with(demo_file, tmp_path, jump)
    one_line_error(*run("play", "--replay", str(p), "--duration", "0.5"), "jumps by", "refused for replay")


# --- 2, 8. bounds of the configs ------------------------------------------------------------------------------

@pytest.mark.parametrize(("option", "text", "field"), [
    ("--gains", "kp: [1.0e308, 16, 16, 4, 9, 16]", "field 'kp'"),
    ("--gains", "kf: [1.0e6, 0.05, 0.05, 0.1, 0.2, 0.2]", "field 'kf'"),
    ("--gains", "kp: [true, true, true, true, true, true]", "field 'kp'"),
    ("--gains", "omega: .inf", "field 'omega'"), ("--gains", "g: .inf", "field 'g'"),
    ("--gains", f"g_dob: {CUTOFF_CEILING * 2}", "field 'g_dob'"),
    ("--gains", f"kp: [{KP_CEILING * 2}, 16, 16, 4, 9, 16]", "field 'kp'"),
    ("--calibration", "coulomb: [.inf, 0, 0, 0, 0, 0]", "field 'coulomb"),
    ("--calibration", "viscous: [-100, 0, 0, 0, 0, 0]", "field 'viscous'"),
    ("--arm", "velocity_limit: [100, 0.6, 0.6, 0.8, 0.8, 0.8]", "field 'velocity_limit'"),
    ("--arm", "joint_margin: 1.0e9", "field 'joint_margin'"),
    ("--loop", "max_missed_cycles: 1000000000", "field 'max_missed_cycles'"),
    ("--loop", f"max_missed_cycles: {MAX_MISSED_CEILING + 1}", "field 'max_missed_cycles'"),
    ("--loop", "max_missed_cycles: true", "field 'max_missed_cycles'"),
    ("--loop", "reply_timeout: .inf", "field 'reply_timeout'"),
    ("--loop", "reply_timeout: 2.0", "field 'reply_timeout'"),
    ("--loop", f"reply_timeout: {REPLY_TIMEOUT_CEILING}\nmax_missed_cycles: {MAX_MISSED_CEILING}", "ms"),
])
def test_a_config_cannot_switch_a_safety_bound_off(tmp_path: Path, option: str, text: str, field: str) -> None:
    f = tmp_path / "c.yaml"
    f.write_text(text + "\n")
    for cmd in ("teleop", "play"):
        extra = ["--replay", "x.h5"] if cmd == "play" else []
        code, out = run(cmd, option, str(f), "--duration", "0.1", *extra)
        if cmd == "play" and "x.h5" in out:
            continue  # play checks its --replay file first
        one_line_error(code, out, field)


def test_every_ceiling_is_documented() -> None:
    text = (ROOT / "docs" / "safety.md").read_text()
    section = text[text.index("## Bounds of the configs"):]
    for field in ("max_missed_cycles", "reply_timeout", "velocity_limit", "torque_limit", "joint_margin", "kp",
                  "kd", "kf", "omega", "g_dob", "inertia", "viscous", "coulomb", "bitrate", "--mop-length",
                  "--duration", "pad force"):
        assert f"`{field}`" in section, field
    assert f"{STOP_LATENCY_CEILING * 1000:.0f} ms" in section


# --- 4, 7, 8. options of the commands that move an arm ---------------------------------------------------------

BAD_RUN_OPTIONS = [
    *[("--mop-length", v) for v in ("0", "-1", "10", "nan", "inf", "0.2", "1")],
    *[("--duration", v) for v in ("nan", "inf", "-1", "0")],
    ("--master-bitrate", "0"), ("--slave-bitrate", "-5"),
]


@pytest.mark.parametrize(("cmd", "option", "value"), [
    (cmd, o, v) for cmd in ("teleop", "record", "play") for o, v in BAD_RUN_OPTIONS
    if not (cmd == "play" and o == "--master-bitrate")  # play drives the slave only
])
def test_bad_run_options_are_one_line(tmp_path: Path, cmd: str, option: str, value: str) -> None:
    args = [cmd, option, value]
    if cmd == "record":
        args += ["--out", str(tmp_path / "r.h5")]
    if cmd == "play":
        args += ["--replay", str(ROOT / "pyproject.toml")]
    one_line_error(*run(*args), option)
    assert not (tmp_path / "r.h5").exists()


@pytest.mark.parametrize("args", [
    ["record", "--mop-length", "0.4:nan"], ["record", "--mop-length", "0.5:0.4"],
    ["play", "--change-length", "nan:0.5"], ["play", "--change-length", "0.1:0.5:nan"],
    ["play", "--blend-in", "nan"], ["play", "--blend-in", "-1"], ["play", "--episode", "-1"],
])
def test_more_bad_values_are_refused(tmp_path: Path, args: list[str]) -> None:
    if args[0] == "record":
        args = [*args, "--out", str(tmp_path / "r.h5")]
    else:
        args = [*args, "--replay", str(ROOT / "pyproject.toml")]
    one_line_error(*run(*args), args[1])


@pytest.mark.parametrize("cmd", ["teleop", "record"])
def test_one_arm_cannot_be_master_and_slave(tmp_path: Path, cmd: str) -> None:
    extra = ["--out", str(tmp_path / "r.h5")] if cmd == "record" else []
    one_line_error(*run(cmd, "--master-channel", "slave", "--slave-channel", "slave", "--duration", "0.1", *extra),
                   "one arm cannot be master and slave")
    assert not (tmp_path / "r.h5").exists()


@pytest.mark.parametrize(("args", "needle"), [
    (["--cutoff", "-5"], "--cutoff"), (["--cutoff", "nan"], "--cutoff"), (["--noise", "nan"], "--noise"),
    (["--duration", "nan"], "--duration: Input should be a finite number"),
])
def test_identify_checks_before_moving(tmp_path: Path, args: list[str], needle: str) -> None:
    t0 = time.perf_counter()
    code, out = run("identify", "--out", str(tmp_path / "c.yaml"), "--channel", "ident-bad", *args)
    one_line_error(code, out, needle)
    assert "pydantic" not in out and time.perf_counter() - t0 < 5  # refused before the excitation ran
    assert not (tmp_path / "c.yaml").exists()


def test_identify_on_a_full_disk_is_one_line(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """ENOSPC simulated at the calibration's write (the atomic helper's write)."""
    import kinova_bcil.fileio as fileio

    def full(target: Path, text: str) -> None:
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
    monkeypatch.setattr(fileio, "atomic_write_text", full)
    code, out = run("identify", "--out", str(tmp_path / "c.yaml"), "--joints", "5", "--duration", "4",
                    "--channel", "ident-full", "--quiet")
    one_line_error(code, out, "No space left on device")


@pytest.mark.parametrize("args", [["--demos", "0"], ["--demos", "-1"], ["--epochs", "0"],
                                  ["--out", "/proc/no/such"]])
def test_demo_refuses_before_running(args: list[str]) -> None:
    code, out = run("demo", "--quick", *args)
    one_line_error(code, out)
    assert "[1/5]" not in out  # refused before the first stage, not at the play stage


def test_a_failed_record_leaves_no_empty_file(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    import kinova_bcil.tasks.rig as rig
    from kinova_bcil.errors import BcilError

    def broken(*a: object, **k: object) -> None:
        raise BcilError("the simulated world failed")
    out = tmp_path / "r.h5"
    with monkeypatch.context() as m:
        m.setattr(rig, "build_world", broken)
        one_line_error(*run("record", "--out", str(out), "--duration", "0.1"), "the simulated world failed")
    assert not out.exists()
    assert run("record", "--out", str(out), "--duration", "0.1", "--quiet")[0] == 0


# --- 5. SIGTERM and SIGHUP -----------------------------------------------------------------------------------

@pytest.mark.slow
@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGHUP])
def test_sigterm_stops_the_arms_and_closes_the_file(tmp_path: Path, sig: signal.Signals) -> None:
    out = tmp_path / "r.h5"
    p = subprocess.Popen([*BCIL, "record", "--out", str(out), "--duration", "600", "--quiet"], cwd=tmp_path,
                         env=env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        _terminate_when_recording(p, out, sig)
    finally:
        if p.poll() is None:  # a failed check must not leave a 600 s recording behind
            p.kill()
            p.wait()
    with h5py.File(out, "r") as f:
        g = f["episodes/ep_0000"]
        assert g.attrs["n_samples"] > 0 and not g.attrs["completed"]
        assert "Terminated" in str(g.attrs["end_reason"])


def _terminate_when_recording(p: subprocess.Popen[str], out: Path, sig: signal.Signals) -> None:
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:
        try:  # the writer may be creating the file right now: its first bytes not written yet
            with h5py.File(out, "r", locking=False) as f:
                if "episodes/ep_0000" in f and f["episodes/ep_0000"].attrs["n_samples"] > 0:
                    break
        except (OSError, KeyError):
            pass
        time.sleep(0.2)
    p.send_signal(sig)
    _, err = p.communicate(timeout=60)
    assert p.returncode == 128 + sig, err
    assert f"{sig.name}: arms stopped" in err and "Traceback" not in err


# --- 6. force above the safe force --------------------------------------------------------------------------

@pytest.mark.slow
def test_excess_force_is_warned_counted_and_recorded(tmp_path: Path) -> None:
    from kinova_bcil.cli.teleop_cmd import setup_from
    from kinova_bcil.config import TransportConfig
    from kinova_bcil.tasks.operator import OperatorConfig
    from kinova_bcil.tasks.record import RecordPlan, record_simulated

    op = OperatorConfig(press_force=150.0)  # the hand's 70 N strength: the pad peaks between safe and stop force
    plan = RecordPlan(tmp_path / "f.h5", 1, [0.48], 25.0, operators=[op])
    reports = record_simulated(plan, setup_from(None, None, None, None), TransportConfig(channel="master"),
                               TransportConfig(channel="slave"))
    with h5py.File(tmp_path / "f.h5", "r") as f:
        import json
        faults = json.loads(f["episodes/ep_0000"].attrs["faults"])
        force = f["episodes/ep_0000/extras/pad_force"][:]
    above = int(np.count_nonzero(force > 60.0))
    assert above > 0 and faults["excess_force_samples"] == above
    assert faults["excess_force_events"] >= 1 and reports[0].faults["excess_force_events"] >= 1


@pytest.mark.slow
def test_force_above_the_stop_force_stops_the_run(tmp_path: Path) -> None:
    import json
    from types import SimpleNamespace

    from kinova_bcil.cli.teleop_cmd import setup_from
    from kinova_bcil.config import TransportConfig
    from kinova_bcil.errors import SafetyError
    from kinova_bcil.tasks.operator import OperatorConfig
    from kinova_bcil.tasks.record import RecordPlan, record_simulated
    from kinova_bcil.tasks.session import STOP_FORCE, ForceGuard

    said: list[str] = []
    g = ForceGuard(said.append)
    for t, f in enumerate([10.0, 70.0, 75.0, 10.0, 65.0]):
        g(SimpleNamespace(t=t, extras={"pad_force": f}))  # type: ignore[arg-type]
    assert g.fault_counts() == {"excess_force_events": 2, "excess_force_samples": 3, "excess_force_peak_N": 75}
    assert len(said) == 2 and "70.0 N, 10.00 N above the safe 60 N" in said[0]
    with pytest.raises(SafetyError, match="stop force"):
        g(SimpleNamespace(t=9, extras={"pad_force": STOP_FORCE + 1}))  # type: ignore[arg-type]
    # a hand strong enough to press the pad past the stop force: the recording run stops there
    op = OperatorConfig(press_force=150.0, max_force=300.0)
    plan = RecordPlan(tmp_path / "f.h5", 1, [0.48], 25.0, operators=[op])
    with pytest.raises(SafetyError, match="stop force"):
        record_simulated(plan, setup_from(None, None, None, None), TransportConfig(channel="master"),
                         TransportConfig(channel="slave"))
    with h5py.File(tmp_path / "f.h5", "r") as f:
        g5 = f["episodes/ep_0000"]
        force = g5["extras/pad_force"][:]
        assert not g5.attrs["completed"] and "stop force" in str(g5.attrs["end_reason"])
        assert json.loads(g5.attrs["faults"])["excess_force_events"] >= 1
    assert force.max() <= STOP_FORCE < force.max() + 5.0  # stopped in the sample after the one that passed it


# --- 10. training data hygiene -------------------------------------------------------------------------------

def test_training_refuses_duplicates_and_leaves_play_runs_out(demo_file: Path, tmp_path: Path) -> None:
    one_line_error(*run("train", str(demo_file), str(demo_file), "--out", str(tmp_path / "m")), "given twice")
    copy = tmp_path / "b.h5"
    shutil.copy(demo_file, copy)
    one_line_error(*run("train", str(demo_file), str(copy), "--out", str(tmp_path / "m")), "same samples")
    played = tmp_path / "p.h5"
    code, out = run("play", "--replay", str(demo_file), "--duration", "0.5", "--record", str(played))
    assert code == 0, out
    with h5py.File(played, "r") as f:
        assert f["episodes/ep_0000"].attrs["kind"] == "play"
    one_line_error(*run("train", str(played), "--out", str(tmp_path / "m")), "play run(s) left out")


# --- 12, 16, wording: files the reader refuses ---------------------------------------------------------------

def test_truncated_file_is_not_called_locked(demo_file: Path, tmp_path: Path) -> None:
    cut = tmp_path / "cut.h5"
    cut.write_bytes(demo_file.read_bytes()[:3000])
    for args in (["inspect", str(cut)], ["play", "--replay", str(cut)],
                 ["record", "--out", str(cut), "--resume", "--duration", "0.1"]):
        code, out = run(*args)
        one_line_error(code, out, "truncated")
        assert "another process" not in out


def test_inspect_refuses_a_fifo(tmp_path: Path) -> None:
    fifo = tmp_path / "f.h5"
    os.mkfifo(fifo)
    r = bcil("inspect", str(fifo), cwd=tmp_path, timeout=30)  # hung until killed before
    assert r.returncode == 1 and "not a regular file" in r.stderr


def test_reader_refuses_external_links_and_storage(demo_file: Path, tmp_path: Path) -> None:
    secret = tmp_path / "secret.bin"
    secret.write_bytes(np.arange(6000, dtype=np.float64).tobytes())

    def link(g: h5py.Group) -> None:
        del g["master/theta"]
        g["master/theta"] = h5py.ExternalLink(str(secret), "/x")

    def external(g: h5py.Group) -> None:
        del g["master/theta"]
        g["master"].create_dataset("theta", shape=(1000, 6), dtype=np.float64, external=[(str(secret), 0, 48000)])
    for edit, needle in ((link, "link to another file"), (external, "in other files")):
        p = _copy_with(demo_file, tmp_path, edit)
        one_line_error(*run("inspect", str(p)), needle)
        one_line_error(*run("play", "--replay", str(p)), needle)
        one_line_error(*run("record", "--out", str(p), "--resume", "--duration", "0.1"), needle)
        one_line_error(*run("play", "--replay", str(demo_file), "--duration", "0.1", "--record", str(p)), needle)


def test_play_record_into_a_file_that_is_not_hdf5_is_refused_at_once(demo_file: Path, tmp_path: Path) -> None:
    text = tmp_path / "t.h5"
    text.write_text("not hdf5\n")
    t0 = time.perf_counter()
    one_line_error(*run("play", "--replay", str(demo_file), "--duration", "0.1", "--record", str(text)),
                   "not an HDF5 file")
    assert time.perf_counter() - t0 < 20  # waited out the writer's 60 s reply timeout before


def test_a_fifo_as_a_config_is_refused(tmp_path: Path) -> None:
    fifo = tmp_path / "g.yaml"
    os.mkfifo(fifo)
    r = bcil("teleop", "--gains", str(fifo), "--duration", "0.1", cwd=tmp_path, timeout=30)  # hung before
    assert r.returncode == 1 and "not a regular file" in r.stderr


def test_wording_names_the_option_and_never_weights_only_false(demo_file: Path, tmp_path: Path) -> None:
    from kinova_bcil.errors import RecordingError
    from kinova_bcil.recording.writer import RecordingFile

    with pytest.raises(RecordingError) as e:
        RecordingFile(demo_file)
    assert "--resume" in str(e.value) and "resume=True" not in str(e.value)
    import argparse

    import torch
    bad = tmp_path / "bad.pt"
    torch.save({"schema": argparse.Namespace(a=1)}, bad)
    code, out = run("play", str(bad), "--duration", "0.1")
    one_line_error(code, out, "never loaded")
    assert "weights_only" not in out


# --- 15. the atomic helper ---------------------------------------------------------------------------------

@pytest.mark.parametrize("mask", [0o022, 0o027])
def test_atomic_files_honour_the_umask_and_are_fsynced(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                                         mask: int) -> None:
    import kinova_bcil.fileio as fileio
    calls: list[str] = []
    real_fsync, real_replace = os.fsync, os.replace
    monkeypatch.setattr(fileio.os, "fsync", lambda fd: (calls.append("fsync"), real_fsync(fd))[1])
    monkeypatch.setattr(fileio.os, "replace", lambda a, b: (calls.append("replace"), real_replace(a, b))[1])
    old = os.umask(mask)
    try:
        from kinova_bcil.config import GainsConfig, save_yaml
        save_yaml(GainsConfig(), tmp_path / "g.yaml")
    finally:
        os.umask(old)
    assert stat.S_IMODE((tmp_path / "g.yaml").stat().st_mode) == 0o666 & ~mask
    assert calls[:2] == ["fsync", "replace"]


@pytest.mark.parametrize("where", ["open", "close"])
def test_an_interrupt_while_the_temporary_file_is_made_leaves_none(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                                                    where: str) -> None:
    """SIGTERM raises in the main thread wherever it lands (seen: `bcil train` stopped in a checkpoint's save left
    `.best.pt.XXXX.tmp`): an interrupt just after the temporary file exists, inside the call that made it or the
    next one, leaves neither it nor the target."""
    import kinova_bcil.fileio as fileio
    real = getattr(os, where)

    def interrupted(*a: object, **k: object) -> object:
        real(*a, **k)  # the file is made (or its descriptor closed), then the signal lands
        monkeypatch.setattr(fileio.os, where, real)
        raise KeyboardInterrupt

    monkeypatch.setattr(fileio.os, where, interrupted)
    with pytest.raises(KeyboardInterrupt):
        fileio.atomic_write_text(tmp_path / "t.yaml", "a: 1\n")
    assert list(tmp_path.iterdir()) == []
