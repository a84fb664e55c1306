"""A half-made episode (its write failed as it began) never costs the episodes beside it: every reader skips it with
one warning, the writer takes it back, and a seed HDF5 cannot store is refused before anything moves."""

from __future__ import annotations

import math
import warnings
from pathlib import Path

import h5py
import numpy as np
import pytest
from test_reliability import run  # the CLI as a user runs it, a traceback failing the test

from kinova_bcil.errors import RecordingError, RecordingWarning
from kinova_bcil.recording.reader import list_episodes, read_episode, read_episodes, verify_file
from kinova_bcil.recording.writer import RecordingFile
from kinova_bcil.types import ArmSample, ArmState, CycleSample

HALF = "was never fully begun"


@pytest.fixture(scope="module")
def good(tmp_path_factory: pytest.TempPathFactory) -> Path:
    d = tmp_path_factory.mktemp("half")
    code, out = run("record", "--out", str(d / "good.h5"), "--episodes", "2", "--duration", "0.3", "--quiet")
    assert code == 0, out
    return d / "good.h5"


@pytest.fixture()
def damaged(good: Path, tmp_path: Path) -> Path:
    """The file as the old writer left it: two good episodes, then ep_0002 created with no attributes."""
    p = tmp_path / "damaged.h5"
    p.write_bytes(good.read_bytes())
    with h5py.File(p, "r+") as f:
        f["episodes"].create_group("ep_0002")
    return p


@pytest.mark.parametrize("seed", ["18446744073709551616", "9223372036854775808", "-1", "4294967296"])
def test_a_seed_out_of_range_is_refused_before_anything_moves(tmp_path: Path, seed: str) -> None:
    out = tmp_path / "s.h5"
    code, text = run("record", "--out", str(out), "--duration", "0.1", "--seed", seed, "--quiet")
    lines = [x for x in text.strip().splitlines() if x.strip()]
    assert code == 2 and "--seed" in lines[-1] and "Traceback" not in text, text
    assert not out.exists()  # no episode ran, no file was made


def test_every_reader_skips_a_half_made_episode_with_one_warning(damaged: Path, good: Path) -> None:
    with pytest.warns(RecordingWarning, match=HALF):
        names = [e.name for e in list_episodes(damaged)]
    assert names == ["ep_0000", "ep_0001"]
    with pytest.warns(RecordingWarning, match=HALF):
        eps = read_episodes(damaged, include_incomplete=True)
    ref = read_episodes(good, include_incomplete=True)
    assert [e.n_samples for e in eps] == [e.n_samples for e in ref] and all(e.n_samples > 0 for e in eps)
    with pytest.warns(RecordingWarning, match=HALF):
        verify_file(damaged)
    with pytest.raises(RecordingError, match=HALF):
        read_episode(damaged, 2)


def test_the_cli_readers_take_the_good_episodes_of_a_damaged_file(damaged: Path, tmp_path: Path) -> None:
    code, out = run("inspect", str(damaged))
    assert code == 0 and "ep_0000" in out and "ep_0001" in out and HALF in out, out
    code, out = run("play", "--replay", str(damaged), "--episode", "1", "--duration", "0.1")
    assert code == 0, out
    code, out = run("play", "--replay", str(damaged), "--episode", "2", "--duration", "0.1")
    last = out.strip().splitlines()[-1]
    assert code != 0 and last.startswith("Error:") and "no episode 2" in last and HALF in out, out
    assert "Traceback" not in out and out.count(HALF) == 1, out  # the warning once, in the CLI's voice
    pytest.importorskip("pyarrow")
    code, out = run("export-dataset", str(damaged), "--out", str(tmp_path / "ds"))
    assert code == 0 and "wrote 2 episode(s)" in out, out


def test_train_reads_the_good_episodes_of_a_damaged_file(damaged: Path, tmp_path: Path) -> None:
    from kinova_bcil.learning.dataset import load_episodes

    with pytest.warns(RecordingWarning, match=HALF):
        assert [e.name for e in load_episodes([damaged])] == ["ep_0000", "ep_0001"]


def test_resume_appends_after_a_half_made_episode(damaged: Path) -> None:
    code, out = run("record", "--out", str(damaged), "--resume", "--duration", "0.3", "--quiet")
    assert code == 0, out
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RecordingWarning)
        assert [e.name for e in list_episodes(damaged)] == ["ep_0000", "ep_0001", "ep_0003"]
    with h5py.File(damaged, "r") as f:
        assert len(f["episodes/ep_0002"].attrs) == 0  # the damaged group is left as found: nothing is rewritten


def test_the_writer_takes_back_an_episode_whose_attributes_cannot_be_stored(tmp_path: Path) -> None:
    p = tmp_path / "w.h5"
    with RecordingFile(p) as rec:
        # an embedded NUL passes the encoder but not HDF5: the write fails after the group exists
        ep = rec.begin_episode({"control_period": 0.001, "notes": "a\x00b"})
        with pytest.raises(RecordingError, match="writing ep_0000 failed"):
            ep.end()
        ok = rec.begin_episode({"control_period": 0.001, "mop_length": 0.5})
        data = np.random.default_rng(0).standard_normal((5, 2, 6, 6))
        for k in range(5):
            arms = [ArmSample(ArmState(*data[k, a, :4], k * 1e-3), data[k, a, 4], data[k, a, 5]) for a in range(2)]
            ok(CycleSample(k, k * 1e-3, arms[0], arms[1], {}))
        ok.end()
    with h5py.File(p, "r") as f:
        assert "ep_0000" not in f["episodes"]  # taken back, not left without attributes
    with warnings.catch_warnings():
        warnings.simplefilter("error", RecordingWarning)  # nothing half-made is left to warn about
        infos = list_episodes(p)
    assert [i.name for i in infos] == ["ep_0001"] and math.isclose(infos[0].mop_length, 0.5)
    assert infos[0].n_samples == 5 and infos[0].completed


def test_the_writer_refuses_an_integer_hdf5_cannot_hold(tmp_path: Path) -> None:
    with RecordingFile(tmp_path / "i.h5") as rec, pytest.raises(RecordingError, match="64-bit integer"):
        rec.begin_episode({"control_period": 0.001, "seed": 2**64})


def test_an_episode_with_no_samples_is_incomplete_not_a_duplicate(good: Path, tmp_path: Path) -> None:
    p = tmp_path / "zero.h5"
    p.write_bytes(good.read_bytes())
    with h5py.File(p, "r+") as f:  # a run that ended before its first sample, twice: equal (empty) samples
        for name in ("ep_0000", "ep_0001"):
            f[f"episodes/{name}"].attrs["n_samples"] = 0
    assert [i.completed for i in list_episodes(p)] == [False, False]
    code, out = run("train", str(p), "--out", str(tmp_path / "m"))
    assert code != 0 and "that are completed" in out and "same samples" not in out, out


def test_an_episodes_group_linked_to_another_file_is_refused(good: Path, tmp_path: Path) -> None:
    p = tmp_path / "ext.h5"
    p.write_bytes(good.read_bytes())
    with h5py.File(p, "r+") as f:
        del f["episodes"]
        f["episodes"] = h5py.ExternalLink(str(good), "/episodes")
    for args in (["inspect", str(p)], ["export-dataset", str(p), "--out", str(tmp_path / "ds")]):
        code, out = run(*args)
        last = out.strip().splitlines()[-1]
        assert code != 0 and last.startswith("Error:") and "is a link to" in last, (args, out)
    assert not (tmp_path / "ds").exists()
