"""Recording: round trip against plain h5py, survival of SIGKILL, resume, clear errors, the CLI, queue-full counting."""

from __future__ import annotations

import math
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import h5py
import numpy as np
import pytest
from click.testing import CliRunner
from pydantic import BaseModel

from kinova_bcil.cli.inspect_cmd import inspect_command, plot_command
from kinova_bcil.errors import RecordingError
from kinova_bcil.recording import (
    FORMAT_NAME,
    RecordingFile,
    list_episodes,
    plot_episode,
    read_episode,
    read_episodes,
)
from kinova_bcil.recording.schema import ARM_FIELDS, ARMS
from kinova_bcil.types import ArmSample, ArmState, CycleSample

REPO = Path(__file__).resolve().parent.parent
DT = 1e-3


def make_data(n: int, seed: int = 0) -> np.ndarray:
    """(n, 2 arms, 6 fields, 6 joints) of random float64: every value distinct, so any mix-up shows."""
    return np.random.default_rng(seed).standard_normal((n, 2, 6, 6))


def sample_of(data: np.ndarray, k: int, extras: dict[str, float] | None = None) -> CycleSample:
    arms = []
    for a in range(2):
        d = data[k, a]
        arms.append(ArmSample(ArmState(d[0], d[1], d[2], d[3], k * DT), d[4], d[5]))
    return CycleSample(k, k * DT, arms[0], arms[1], extras if extras is not None else {"contact_force": 0.5 * k})


def record(path: Path, data: np.ndarray, attrs: dict | None = None, **kw: object) -> None:
    with RecordingFile(path, **kw) as rf:  # type: ignore[arg-type]
        rec = rf.begin_episode({"control_period": DT, **(attrs or {})})
        for k in range(data.shape[0]):
            rec(sample_of(data, k))
        rec.end()


class Operator(BaseModel):
    stiffness: float = 120.0
    name: str = "sim"


@pytest.mark.slow
@pytest.mark.parametrize("writer", ["process", "thread"])
def test_60s_round_trip_exact_against_h5py(tmp_path: Path, writer: str) -> None:
    n = 60_000  # 60 s at 1 ms
    data = make_data(n)
    path = tmp_path / "demo.h5"
    # The 60 s of samples arrive here in about half a second, a hundred times the control rate; on a loaded machine
    # the writer may then fall 64 blocks behind and the drop policy (tested on its own below) would rightly drop
    # one. This test is about exactness, so the producer waits for room instead.
    record(
        path,
        data,
        {"mop_length": 0.48, "operator": Operator(), "seed": 7, "gains": {"kp": [1.0] * 6}, "notes": "hello"},
        writer=writer,
        put_timeout=30.0,
    )
    with h5py.File(path, "r") as f:
        assert f.attrs["format"] == FORMAT_NAME and f.attrs["format_version"] == 1
        ep = f["episodes/ep_0000"]
        assert ep.attrs["n_samples"] == n and bool(ep.attrs["completed"]) is True
        t = ep["time"][:]
        assert t.shape == (n,)
        assert np.all(np.diff(t) > 0)
        assert np.array_equal(ep["k"][:], np.arange(n))  # no gap, no repeat
        assert np.array_equal(t, np.arange(n) * DT)
        for a, arm in enumerate(ARMS):
            for j, fld in enumerate(ARM_FIELDS):
                ds = ep[f"{arm}/{fld}"]
                assert ds.dtype == np.float64 and ds.maxshape == (None, 6) and ds.chunks is not None
                assert np.array_equal(ds[:], data[:, a, j, :]), f"{arm}/{fld}"
        assert np.array_equal(ep["extras/contact_force"][:], 0.5 * np.arange(n))
        assert ep.attrs["duration"] == pytest.approx(60.0, abs=1e-9)
        assert ep.attrs["mop_length"] == 0.48 and ep.attrs["seed"] == 7 and ep.attrs["notes"] == "hello"
    (ep_data,) = read_episodes(path)
    assert ep_data.completed and ep_data.mop_length == 0.48 and ep_data.n_samples == n
    assert ep_data.attrs["operator"] == {"stiffness": 120.0, "name": "sim"}
    assert ep_data.attrs["gains"] == {"kp": [1.0] * 6}
    assert np.array_equal(ep_data.slave.tau_ref, data[:, 1, 5, :])
    assert np.array_equal(ep_data.master.theta, data[:, 0, 0, :])


def test_many_episodes_extras_and_partial_block(tmp_path: Path) -> None:
    path = tmp_path / "many.h5"
    data = make_data(250, seed=1)
    with RecordingFile(path, writer="thread") as rf:
        for e in range(3):
            rec = rf.begin_episode({"control_period": DT, "mop_length": 0.48 + 0.05 * e}, extras=["f", "g"])
            for k in range(250):
                rec(sample_of(data, k, {"f": float(k)} if k % 2 else {"f": float(k), "g": 1.0}))
            stats = rec.end()
            assert stats.samples_written == 250 and stats.blocks_written == 3  # 100 + 100 + a 50-row tail
    infos = list_episodes(path)
    assert [i.name for i in infos] == ["ep_0000", "ep_0001", "ep_0002"]
    assert [i.mop_length for i in infos] == pytest.approx([0.48, 0.53, 0.58])
    ep = read_episode(path, 2)
    assert ep.n_samples == 250
    assert np.array_equal(ep.extras["f"], np.arange(250.0))
    g = ep.extras["g"]
    assert np.all(g[::2] == 1.0) and np.all(np.isnan(g[1::2]))  # a missing extra is NaN, never a stale value


CHILD = textwrap.dedent(
    """
    import sys, time
    sys.path.insert(0, {repo!r})
    import numpy as np
    from kinova_bcil.recording import RecordingFile
    from kinova_bcil.types import ArmSample, ArmState, CycleSample

    def sample(k):
        v = np.full(6, float(k))
        a = ArmSample(ArmState(v, v + 1, v + 2, v + 3, k * 1e-3), v + 4, v + 5)
        return CycleSample(k, k * 1e-3, a, a, {{"force": float(k)}})

    if __name__ == "__main__":
        rf = RecordingFile(sys.argv[1], writer=sys.argv[2], resume=True)
        rec = rf.begin_episode({{"control_period": 1e-3, "mop_length": 0.48}})
        for k in range(500):
            rec(sample(k))
        rec.end()
        rec = rf.begin_episode({{"control_period": 1e-3, "mop_length": 0.53}})
        k = 0
        told = False
        while True:
            rec(sample(k))
            k += 1
            if k % 50 == 0:
                time.sleep(0.001)  # roughly paced, so blocks keep being written when the kill comes
                if not told and rec.stats().samples_written >= 1500:
                    print("ready", rec.stats().samples_written, flush=True)
                    told = True
    """
)


def _open_when_released(path: Path, timeout: float = 10.0) -> None:
    """A killed process's file lock goes with the process; the orphaned writer process may take a moment."""
    deadline = time.monotonic() + timeout
    while True:
        try:
            with h5py.File(path, "r"):
                return
        except OSError:
            if time.monotonic() > deadline:
                raise
            time.sleep(0.05)


@pytest.mark.parametrize(
    ("writer", "kill_group"),
    [("thread", False), ("process", True), ("process", False)],
    ids=["thread", "process-group-killed", "process-parent-killed"],
)
def test_sigkill_mid_episode_leaves_a_readable_file_and_resume_appends(
    tmp_path: Path, writer: str, kill_group: bool
) -> None:
    script = tmp_path / "child.py"
    script.write_text(CHILD.format(repo=str(REPO)))
    path = tmp_path / "cut.h5"
    proc = subprocess.Popen(
        [sys.executable, str(script), str(path), writer],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        start_new_session=True,  # its own process group, so the writer process can be killed with it
    )
    try:
        assert proc.stdout is not None
        line = proc.stdout.readline()
        assert line.startswith("ready"), proc.stderr.read() if proc.stderr else line
        flushed = int(line.split()[1])
    finally:
        if kill_group:
            os.killpg(proc.pid, signal.SIGKILL)
        else:
            proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=10)
    assert proc.returncode == -signal.SIGKILL
    _open_when_released(path)

    infos = list_episodes(path)
    assert [i.name for i in infos] == ["ep_0000", "ep_0001"]
    assert infos[0].completed and infos[0].n_samples == 500
    cut = infos[1]
    assert not cut.completed
    assert cut.n_samples >= flushed and cut.n_samples % 100 == 0  # up to its last flushed block
    ep = read_episode(path, 1)
    n = ep.n_samples
    assert np.array_equal(ep.k, np.arange(n))
    assert np.array_equal(ep.master.theta[:, 0], np.arange(n, dtype=float))
    assert np.array_equal(ep.slave.tau_ref[:, 5], np.arange(n) + 5.0)
    assert np.array_equal(ep.extras["force"], np.arange(n, dtype=float))
    assert [e.name for e in read_episodes(path)] == ["ep_0000"]  # incomplete ones only on request

    with RecordingFile(path, resume=True, writer="thread") as rf:
        assert rf.episodes_before == 2
        rec = rf.begin_episode({"control_period": DT})
        data = make_data(120, seed=3)
        for k in range(120):
            rec(sample_of(data, k))
        rec.end()
    infos = list_episodes(path)
    assert [(i.name, i.completed) for i in infos] == [("ep_0000", True), ("ep_0001", False), ("ep_0002", True)]
    assert infos[1].n_samples == n  # the cut episode is kept as it was
    assert [e.name for e in read_episodes(path)] == ["ep_0000", "ep_0002"]


def _one_line(exc: pytest.ExceptionInfo[RecordingError], *words: str) -> None:
    text = str(exc.value)
    assert "\n" not in text
    for w in words:
        assert w in text, text


def test_unwritable_path_and_existing_file(tmp_path: Path) -> None:
    with pytest.raises(RecordingError) as e:
        RecordingFile(tmp_path / "no_such_folder" / "x.h5")
    _one_line(e, "does not exist")
    blocker = tmp_path / "a_file"
    blocker.write_text("x")
    with pytest.raises(RecordingError) as e:
        RecordingFile(blocker / "x.h5")
    _one_line(e, str(blocker))
    path = tmp_path / "d.h5"
    record(path, make_data(10), writer="thread")
    with pytest.raises(RecordingError) as e:
        RecordingFile(path, writer="thread")
    _one_line(e, "--resume")
    with pytest.raises(RecordingError) as e:
        RecordingFile(tmp_path / "big.h5", min_free_bytes=2**62)
    _one_line(e, "free")


def _bad_files(tmp_path: Path) -> dict[str, tuple[Path, str]]:
    text = tmp_path / "notes.h5"
    text.write_text("not hdf5 at all\n")
    other = tmp_path / "other.h5"
    with h5py.File(other, "w") as f:
        f.attrs["format"] = "robomimic"
    bare = tmp_path / "bare.h5"
    with h5py.File(bare, "w") as f:
        f.create_group("data")
    future = tmp_path / "future.h5"
    with h5py.File(future, "w") as f:
        f.attrs["format"] = FORMAT_NAME
        f.attrs["format_version"] = 99
        f.create_group("episodes")
    return {
        "text": (text, "not an HDF5 file"),
        "other": (other, "'robomimic'"),
        "bare": (bare, "no 'format' attribute"),
        "future": (future, "version 99"),
    }


@pytest.mark.parametrize("kind", ["text", "other", "bare", "future"])
def test_bad_files_give_one_clear_error_to_reader_and_writer(tmp_path: Path, kind: str) -> None:
    path, words = _bad_files(tmp_path)[kind]
    with pytest.raises(RecordingError) as e:
        read_episodes(path)
    _one_line(e, str(path), words)
    with pytest.raises(RecordingError) as e:
        RecordingFile(path, resume=True, writer="thread")
    _one_line(e, str(path))
    if kind != "text":  # the text file's message comes from HDF5's open, which names no format
        _one_line(e, words)


def test_missing_field_and_missing_episode(tmp_path: Path) -> None:
    path = tmp_path / "m.h5"
    record(path, make_data(30), writer="thread")
    with h5py.File(path, "r+") as f:
        del f["episodes/ep_0000/slave/tau"]
    with pytest.raises(RecordingError) as e:
        read_episodes(path)
    _one_line(e, str(path), "ep_0000", "slave/tau")
    with pytest.raises(RecordingError) as e:
        read_episode(path, 5)
    _one_line(e, "ep_0005")
    with pytest.raises(RecordingError) as e:
        read_episodes(tmp_path / "absent.h5")
    _one_line(e, "no such file")


@pytest.mark.slow
def test_queue_full_is_counted_and_drops_are_never_silent(tmp_path: Path) -> None:
    data = make_data(400, seed=5)
    # A one-block queue of one-row blocks: the writer (~0.5 ms per block) cannot keep up with a free-running
    # producer, so the queue is found full; with time to wait, nothing is lost.
    path = tmp_path / "q.h5"
    with RecordingFile(path, writer="thread", block_rows=1, queue_blocks=1, put_timeout=5.0) as rf:
        rec = rf.begin_episode({"control_period": DT})
        for k in range(400):
            rec(sample_of(data, k))
        stats = rec.end()
    assert stats.queue_full_events > 0 and stats.dropped_blocks == 0
    assert stats.samples_written == 400 and stats.max_queue_depth == 1
    ep = read_episode(path, 0)
    assert ep.completed
    # Blocks are recycled from a small pool (queue_blocks + 2 = 3 here): none was overwritten before written.
    assert np.array_equal(ep.master.dtheta, data[:, 0, 1, :]) and np.array_equal(ep.k, np.arange(400))
    # Without time to wait, blocks are dropped: counted, the episode marked incomplete, and end() says so.
    path2 = tmp_path / "drop.h5"
    with RecordingFile(path2, writer="thread", block_rows=1, queue_blocks=1, put_timeout=0.0) as rf:
        rec = rf.begin_episode({"control_period": DT})
        for k in range(400):
            rec(sample_of(data, k))
        with pytest.raises(RecordingError) as e:
            rec.end()
        stats = rec.stats()
    _one_line(e, "lost", "incomplete")
    assert stats.dropped_blocks > 0 and stats.dropped_samples == stats.dropped_blocks
    assert stats.samples_written + stats.dropped_samples == 400
    ep2 = read_episode(path2, 0)
    assert np.array_equal(ep2.slave.theta, data[ep2.k, 1, 0, :])  # the rows that made it are the right ones
    (info,) = list_episodes(path2)
    assert not info.completed and info.attrs["dropped_samples"] == stats.dropped_samples


def test_end_incomplete_and_close_without_end(tmp_path: Path) -> None:
    path = tmp_path / "i.h5"
    data = make_data(150)
    with RecordingFile(path, writer="thread") as rf:
        rec = rf.begin_episode({"control_period": DT})
        for k in range(150):
            rec(sample_of(data, k))
        rec.end(completed=False)
        rec2 = rf.begin_episode({"control_period": DT})
        rec2(sample_of(data, 0))
    infos = list_episodes(path)
    assert [(i.n_samples, i.completed) for i in infos] == [(150, False), (1, False)]
    assert read_episodes(path) == []
    with pytest.raises(RecordingError):
        rec2(sample_of(data, 1))  # an ended episode takes no more samples


def test_cli_inspect_and_plot(tmp_path: Path) -> None:
    path = tmp_path / "c.h5"
    n = 3000
    t = np.arange(n) * DT
    data = np.zeros((n, 2, 6, 6))
    for j in range(6):
        data[:, 0, 0, j] = 0.3 * np.sin(2 * np.pi * 0.5 * t + j)  # master angle
        data[:, 1, 0, j] = 0.3 * np.sin(2 * np.pi * 0.5 * (t - 0.02) + j)  # slave lags 20 ms
        data[:, 0, 2, j] = 2.0 * np.cos(2 * np.pi * 0.5 * t + j)
        data[:, 1, 2, j] = -1.9 * np.cos(2 * np.pi * 0.5 * t + j)
    record(path, data, {"mop_length": 0.48, "operator": "Alice", "gains": {"kp": 100}}, writer="thread")
    runner = CliRunner()
    res = runner.invoke(inspect_command, [str(path)])
    assert res.exit_code == 0, res.output
    assert "kinova-bcil-episodes v1" in res.output and "ep_0000" in res.output and "480" in res.output
    assert "Alice" in res.output and "1 episodes, 1 completed" in res.output
    row = next(line for line in res.output.splitlines() if line.startswith("ep_0000"))
    force = float(row.split()[5])
    assert force == pytest.approx(np.mean(np.abs(data[:, 0, 2] + data[:, 1, 2])), rel=1e-3)

    out = tmp_path / "fig.png"
    res = runner.invoke(plot_command, [str(path), "--episode", "0", "--out", str(out)])
    assert res.exit_code == 0, res.output
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"

    bad = tmp_path / "bad.h5"
    bad.write_text("nope")
    for cmd, args in ((inspect_command, [str(bad)]), (plot_command, [str(path), "-e", "4", "-o", str(out)])):
        res = runner.invoke(cmd, args)
        assert res.exit_code != 0
        assert "Traceback" not in res.output
        assert len(res.output.strip().splitlines()) == 1, res.output


def test_plot_episode_rejects_unknown_quantity(tmp_path: Path) -> None:
    path = tmp_path / "p.h5"
    record(path, make_data(200), writer="thread")
    ep = read_episode(path, 0)
    out = plot_episode(ep, tmp_path / "x.png", what=("dtheta",))
    assert out.stat().st_size > 1000
    with pytest.raises(RecordingError):
        plot_episode(ep, tmp_path / "y.png", what=("speed",))
    assert not (tmp_path / "y.png").exists()
    assert math.isnan(ep.mop_length)  # not given: NaN
