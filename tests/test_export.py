"""Dataset export: LeRobot v3.0 read back with pyarrow against the HDF5, every file's schema, statistics against
numpy over the exported frames, atomic output; robomimic read back with h5py; the CLI as a user runs it."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import h5py
import numpy as np
import pytest
from click.testing import CliRunner

from kinova_bcil.cli.main import cli
from kinova_bcil.export.resample import frame_indices
from kinova_bcil.recording import RecordingFile, read_episodes
from kinova_bcil.types import ArmSample, ArmState, CycleSample

pa = pytest.importorskip("pyarrow")
pq = pytest.importorskip("pyarrow.parquet")

DT = 1e-3


def _write(path: Path, lengths: list[int], mops: list[float], incomplete: int | None = None, seed: int = 0) -> None:
    """Episodes of random values (every one distinct, so a mix-up of arm, field or row shows)."""
    rng = np.random.default_rng(seed)
    with RecordingFile(path, writer="thread") as rf:
        for e, (n, mop) in enumerate(zip(lengths, mops, strict=True)):
            rec = rf.begin_episode({"control_period": DT, "mop_length": mop}, extras=["pad_force", "pad_x"])
            d = rng.standard_normal((n, 2, 6, 6))
            for k in range(n):
                arms = [ArmSample(ArmState(d[k, a, 0], d[k, a, 1], d[k, a, 2], d[k, a, 3], k * DT), d[k, a, 4],
                                  d[k, a, 5]) for a in range(2)]
                rec(CycleSample(k, k * DT, arms[0], arms[1], {"pad_force": float(d[k, 0, 0, 0] * 3),
                                                              "pad_x": float(k)}))
            rec.end(completed=e != incomplete)


def _export(tmp: Path, *args: str) -> Path:
    out = tmp / "ds"
    r = CliRunner().invoke(cli, ["export-dataset", *args, "--out", str(out)])
    assert r.exit_code == 0, r.output
    return out


@pytest.fixture
def demos(tmp_path: Path) -> list[Path]:
    a, b = tmp_path / "a.h5", tmp_path / "b.h5"
    _write(a, [1200, 700, 401], [0.48, 0.53, 0.48], incomplete=1, seed=1)
    _write(b, [999], [0.50], seed=2)
    return [a, b]


def test_frame_indices_pick_every_nth_sample() -> None:
    t = np.arange(1000) * DT
    assert np.array_equal(frame_indices(t, 50, DT), np.arange(0, 1000, 20))
    assert np.array_equal(frame_indices(t, 1000, DT), np.arange(1000))
    assert frame_indices(t[:0], 50, DT).shape == (0,)
    with pytest.raises(ValueError):
        frame_indices(t, 2000, DT)


@pytest.mark.parametrize("fps", [1000, 50])
def test_lerobot_round_trip_equals_hdf5(tmp_path: Path, demos: list[Path], fps: int) -> None:
    out = _export(tmp_path, *map(str, demos), "--fps", str(fps))
    data = pq.read_table(out / "data/chunk-000/file-000.parquet").to_pydict()
    eps = [ep for p in demos for ep in read_episodes(p)]  # completed only: the incomplete one is left out
    assert len(eps) == 3
    step = 1000 // fps
    frame = 0
    for e, ep in enumerate(eps):
        idx = np.arange(0, ep.n_samples, step)
        rows = slice(frame, frame + len(idx))
        want_state = np.concatenate([ep.slave.theta, ep.slave.dtheta, ep.slave.tau], axis=1)[idx]
        want_action = np.concatenate([ep.master.theta, ep.master.dtheta, ep.master.tau], axis=1)[idx]
        np.testing.assert_array_equal(np.array(data["observation.state"][rows]), want_state.astype(np.float32))
        np.testing.assert_array_equal(np.array(data["action"][rows]), want_action.astype(np.float32))
        np.testing.assert_array_equal(np.array(data["slave.cmd"][rows]), ep.slave.cmd[idx].astype(np.float32))
        np.testing.assert_array_equal(np.array(data["master.tau_ref"][rows]),
                                      ep.master.tau_ref[idx].astype(np.float32))
        np.testing.assert_array_equal(np.array(data["extras"][rows]),
                                      np.stack([ep.extras["pad_force"], ep.extras["pad_x"]], 1)[idx].astype(np.float32))
        np.testing.assert_allclose(data["timestamp"][rows], ep.time[idx] - ep.time[0], atol=1e-6)
        assert data["frame_index"][rows] == list(range(len(idx)))
        assert set(data["episode_index"][rows]) == {e}
        frame += len(idx)
    assert data["index"] == list(range(frame))
    tasks = pq.read_table(out / "meta/tasks.parquet").to_pydict()
    by_index = dict(zip(tasks["task_index"], tasks["task"], strict=True))
    assert [by_index[i] for i in sorted(set(data["task_index"]))] == ["mop the desk with a 480 mm mop",
                                                                      "mop the desk with a 500 mm mop"]


def test_lerobot_schema_of_every_file(tmp_path: Path, demos: list[Path]) -> None:
    out = _export(tmp_path, *map(str, demos), "--fps", "50")
    files = sorted(str(p.relative_to(out)) for p in out.rglob("*") if p.is_file())
    assert files == ["data/chunk-000/file-000.parquet", "meta/episodes/chunk-000/file-000.parquet",
                     "meta/info.json", "meta/kinova_bcil.json", "meta/stats.json", "meta/tasks.parquet"]
    info = json.loads((out / "meta/info.json").read_text())
    assert info["codebase_version"] == "v3.0" and info["fps"] == 50 and isinstance(info["fps"], int)
    assert (info["total_episodes"], info["total_frames"], info["total_tasks"]) == (3, 60 + 21 + 50, 2)
    assert info["data_path"].format(chunk_index=0, file_index=0) == "data/chunk-000/file-000.parquet"
    assert info["splits"] == {"train": "0:3"} and info["chunks_size"] == 1000
    feats = info["features"]
    assert feats["observation.state"]["names"][:1] + feats["observation.state"]["names"][6:7] + \
        feats["observation.state"]["names"][12:13] == ["joint_1.pos", "joint_1.vel", "joint_1.torque"]
    schema = pq.read_schema(out / "data/chunk-000/file-000.parquet")
    assert set(schema.names) == set(feats)
    for name, ft in feats.items():
        typ = schema.field(name).type
        if ft["shape"] == [1]:
            assert str(typ) == ft["dtype"].replace("float32", "float"), name
        else:
            assert pa.types.is_fixed_size_list(typ) and typ.list_size == ft["shape"][0], name
            assert str(typ.value_type) == "float" and len(ft["names"]) == ft["shape"][0], name
    ep = pq.read_table(out / "meta/episodes/chunk-000/file-000.parquet").to_pydict()
    assert ep["episode_index"] == [0, 1, 2] and ep["length"] == [60, 21, 50]
    assert ep["dataset_from_index"] == [0, 60, 81] and ep["dataset_to_index"] == [60, 81, 131]
    assert ep["tasks"] == [["mop the desk with a 480 mm mop"]] * 2 + [["mop the desk with a 500 mm mop"]]
    assert ep["data/chunk_index"] == [0, 0, 0] and ep["data/file_index"] == [0, 0, 0]
    for name in feats:
        for s in ("min", "max", "mean", "std", "count"):
            assert f"stats/{name}/{s}" in ep
    tasks = pq.read_table(out / "meta/tasks.parquet")
    assert json.loads(tasks.schema.metadata[b"pandas"])["index_columns"] == ["task"]
    stats = json.loads((out / "meta/stats.json").read_text())
    assert set(stats) == set(feats) and len(stats["action"]["mean"]) == 18
    side = json.loads((out / "meta/kinova_bcil.json").read_text())
    assert side["skipped_incomplete"] == 1 and [e["source_episode"] for e in side["episodes"]] == [
        "ep_0000", "ep_0002", "ep_0000"]


def test_lerobot_stats_against_numpy(tmp_path: Path, demos: list[Path]) -> None:
    out = _export(tmp_path, *map(str, demos), "--fps", "1000")
    data = pq.read_table(out / "data/chunk-000/file-000.parquet").to_pydict()
    stats = json.loads((out / "meta/stats.json").read_text())
    ep = pq.read_table(out / "meta/episodes/chunk-000/file-000.parquet").to_pydict()
    eidx = np.array(data["episode_index"])
    for name in ("observation.state", "action", "extras", "timestamp", "index"):
        x = np.array(data[name], dtype=np.float64).reshape(len(eidx), -1)
        # over the whole data set (the episodes' stats pooled) and each episode's own
        np.testing.assert_allclose(stats[name]["mean"], x.mean(0), rtol=1e-9, atol=1e-9)
        np.testing.assert_allclose(stats[name]["std"], x.std(0), rtol=1e-7, atol=1e-9)
        np.testing.assert_array_equal(stats[name]["min"], x.min(0))
        np.testing.assert_array_equal(stats[name]["max"], x.max(0))
        assert stats[name]["count"] == [len(eidx)]
        for e in range(3):
            np.testing.assert_allclose(ep[f"stats/{name}/mean"][e], x[eidx == e].mean(0), rtol=1e-9, atol=1e-9)
            np.testing.assert_allclose(ep[f"stats/{name}/std"][e], x[eidx == e].std(0), rtol=1e-7, atol=1e-9)


def test_lerobot_splits_files_at_the_size_bound(tmp_path: Path, demos: list[Path]) -> None:
    from kinova_bcil.export.lerobot import export_lerobot

    s = export_lerobot(demos, tmp_path / "ds", fps=1000, data_file_mb=0.25)  # ~ one episode per file
    assert s.data_files == 3
    ep = pq.read_table(tmp_path / "ds/meta/episodes/chunk-000/file-000.parquet").to_pydict()
    assert ep["data/file_index"] == [0, 1, 2]
    for e, f in enumerate(ep["data/file_index"]):
        t = pq.read_table(tmp_path / f"ds/data/chunk-000/file-{f:03d}.parquet").to_pydict()
        assert t["index"] == list(range(ep["dataset_from_index"][e], ep["dataset_to_index"][e]))


def test_refusals_are_one_line_and_leave_nothing(tmp_path: Path, demos: list[Path]) -> None:
    run = CliRunner().invoke
    (tmp_path / "full").mkdir()
    (tmp_path / "full" / "keep.txt").write_text("mine")
    r = run(cli, ["export-dataset", str(demos[0]), "--out", str(tmp_path / "full")])
    assert r.exit_code != 0 and "not an empty folder" in r.output and "Traceback" not in r.output
    assert (tmp_path / "full" / "keep.txt").read_text() == "mine"
    r = run(cli, ["export-dataset", str(demos[0]), "--out", str(tmp_path / "x"), "--fps", "30"])
    assert r.exit_code != 0 and "does not divide" in r.output and len(r.output.strip().splitlines()) == 1
    assert not (tmp_path / "x").exists() and not list(tmp_path.glob(".x.*"))  # the staging folder is gone too
    r = run(cli, ["export-dataset", str(tmp_path / "none.h5"), "--out", str(tmp_path / "y")])
    assert r.exit_code != 0 and "no such file" in r.output
    (tmp_path / "empty").mkdir()
    r = run(cli, ["export-dataset", str(demos[1]), "--out", str(tmp_path / "empty")])  # an empty folder is taken
    assert r.exit_code == 0, r.output
    assert (tmp_path / "empty/meta/info.json").exists()


def test_missing_pyarrow_is_one_clean_line(tmp_path: Path, demos: list[Path]) -> None:
    code = ("import sys; sys.modules['pyarrow'] = None\n"
            "from kinova_bcil.cli.main import cli\n"
            f"cli(['export-dataset', {str(demos[0])!r}, '--out', {str(tmp_path / 'ds')!r}])")
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert p.returncode == 1 and "Traceback" not in p.stderr
    assert p.stderr.strip() == "Error: the LeRobot export needs pyarrow: pip install 'kinova-bcil[export]'"


def test_robomimic_round_trip(tmp_path: Path, demos: list[Path]) -> None:
    out = tmp_path / "r.hdf5"
    r = CliRunner().invoke(cli, ["export-dataset", *map(str, demos), "--format", "robomimic", "--out", str(out),
                                 "--fps", "50"])
    assert r.exit_code == 0, r.output
    eps = [ep for p in demos for ep in read_episodes(p)]
    with h5py.File(out, "r") as f:
        assert f["data"].attrs["total"] == 131 and sorted(f["data"]) == ["demo_0", "demo_1", "demo_2"]
        for e, ep in enumerate(eps):
            g = f[f"data/demo_{e}"]
            idx = np.arange(0, ep.n_samples, 20)
            np.testing.assert_array_equal(g["actions"][:], np.concatenate(
                [ep.master.theta, ep.master.dtheta, ep.master.tau], 1)[idx].astype(np.float32))
            np.testing.assert_array_equal(g["obs/slave_tau"][:], ep.slave.tau[idx].astype(np.float32))
            np.testing.assert_array_equal(g["next_obs/slave_theta"][:-1], g["obs/slave_theta"][1:])
            assert g["dones"][-1] == 1 and g["dones"][:-1].sum() == 0 and g.attrs["num_samples"] == len(idx)
    r = CliRunner().invoke(cli, ["export-dataset", str(demos[0]), "--format", "robomimic", "--out", str(out)])
    assert r.exit_code != 0 and "exists" in r.output


def test_a_third_party_lerobot_reader_loads_the_export(tmp_path: Path, demos: list[Path]) -> None:
    """rerun's LeRobot v2/v3 reader (its own Rust implementation of the format) finds every episode and reads
    back exactly the HDF5's values."""
    experimental = pytest.importorskip("rerun.experimental")
    out = _export(tmp_path, *map(str, demos), "--fps", "50")
    reader = experimental.LeRobotReader(out)
    assert reader.version == "v3" and list(reader.episodes()) == [0, 1, 2]
    ep = [e for p in demos for e in read_episodes(p)][1]
    want = np.concatenate([ep.slave.theta, ep.slave.dtheta, ep.slave.tau], axis=1)[::20].astype(np.float32)
    rows: dict[int, list[float]] = {}
    for chunk in reader.stream(1):
        if chunk.entity_path == "/observation.state":
            b = chunk.to_record_batch().to_pydict()
            if "frame_index" in b:
                rows.update(zip(b["frame_index"], b["Scalars:scalars"], strict=True))
    assert sorted(rows) == list(range(len(want)))
    np.testing.assert_array_equal(np.array([rows[i] for i in sorted(rows)], dtype=np.float32), want)
