"""Issue 34: every way data enters is checked the same, as a user meets it through the CLI.

Recorded episodes (train and export-dataset refuse the same files), YAML configs (a key given twice, an oversized
file), a mop-length change the run would never reach, and checkpoints that are not one or do not fit their model.
"""

from __future__ import annotations

import json
import shutil
import time
import zipfile
from pathlib import Path

import h5py
import numpy as np
import pytest
from test_reliability import run  # the CLI as a user runs it, a traceback failing the test

from kinova_bcil.config import MAX_CONFIG_BYTES, GainsConfig, LoopConfig, default_arm, load_yaml
from kinova_bcil.recording import RecordingFile
from kinova_bcil.types import ArmSample, ArmState, CycleSample

DT = 1e-3


def refused(code: int, out: str, *needles: str) -> str:
    """Assert one Error line holding every needle, a non-zero exit and no traceback; return the line."""
    lines = [x for x in out.strip().splitlines() if x.strip()]
    assert code != 0, out
    assert "Traceback" not in out, out
    assert lines and lines[-1].startswith("Error:"), out
    for n in needles:
        assert n in lines[-1], (n, out)
    return lines[-1]


def write_episodes(path: Path, n_eps: int = 2, n: int = 400, seed: int = 0, still: bool = False) -> Path:
    """Episodes of random values, each distinct; `still`: both arms resting at the home pose (a replayable one)."""
    rng = np.random.default_rng(seed)
    home = np.asarray(default_arm().home)
    with RecordingFile(path, writer="thread") as rf:
        for _ in range(n_eps):
            rec = rf.begin_episode({"control_period": DT, "mop_length": 0.48}, extras=["pad_force"])
            d = np.zeros((n, 2, 6, 6)) if still else rng.standard_normal((n, 2, 6, 6))
            if still:
                d[:, :, 0] = home
            for k in range(n):
                arms = [ArmSample(ArmState(d[k, a, 0], d[k, a, 1], d[k, a, 2], d[k, a, 3], k * DT), d[k, a, 4],
                                  d[k, a, 5]) for a in range(2)]
                rec(CycleSample(k, k * DT, arms[0], arms[1], {"pad_force": float(rng.standard_normal())}))
            rec.end(completed=True)
    return path


@pytest.fixture(scope="module")
def clean(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_episodes(tmp_path_factory.mktemp("clean") / "a.h5")


def edited(clean: Path, tmp_path: Path, field: str, row: int, col: int, value: float) -> Path:
    p = tmp_path / "edited.h5"
    shutil.copy(clean, p)
    with h5py.File(p, "r+") as f:
        f[f"episodes/ep_0001/{field}"][row, col] = value
    return p


def exports(tmp_path: Path, *inputs: Path) -> list[tuple[int, str]]:
    """export-dataset of `inputs` at 50 fps to both formats (lerobot when pyarrow is there), then a check that a
    refused export left nothing behind: no dataset, no staging folder or temporary file."""
    outs = []
    formats = ["robomimic"]
    try:
        import pyarrow  # noqa: F401

        formats.append("lerobot")
    except ImportError:
        pass
    for fmt in formats:
        out = tmp_path / f"ds_{fmt}"
        code, text = run("export-dataset", *map(str, inputs), "--format", fmt, "--out", str(out), "--fps", "50")
        if code != 0:
            assert not out.exists() and not list(tmp_path.glob(f".{out.name}.*")), list(tmp_path.iterdir())
        outs.append((code, text))
    return outs


# --- one intake for episodes: export-dataset refuses what train refuses ----------------------------------------

# sample 5 and 7 of episode 1: not on the 50 fps grid (every 20th sample), so the export's frames skip them
@pytest.mark.parametrize(("field", "row", "col", "value", "needle"), [
    ("master/theta", 5, 1, float("nan"), "master contains NaN or infinity (theta of joint 2 at sample 5"),
    ("slave/tau", 7, 2, float("inf"), "slave contains NaN or infinity (tau of joint 3 at sample 7"),
    ("slave/dtheta", 0, 0, -float("inf"), "slave contains NaN or infinity (dtheta of joint 1 at sample 0"),
])
def test_non_finite_samples_are_refused_by_train_and_export_alike(clean: Path, tmp_path: Path, field: str, row: int,
                                                                  col: int, value: float, needle: str) -> None:
    bad = edited(clean, tmp_path, field, row, col, value)
    train_line = refused(*run("train", str(bad), "--out", str(tmp_path / "m")), f"{bad}: episode ep_0001", needle)
    for code, out in exports(tmp_path, bad):
        assert refused(code, out) == train_line  # the same check, so the same line
    assert not (tmp_path / "m").exists()


def test_files_and_episodes_given_twice_are_refused_by_train_and_export_alike(clean: Path, tmp_path: Path) -> None:
    copy = tmp_path / "copy.h5"
    shutil.copy(clean, copy)
    for inputs, needle in (((clean, clean), "given twice"), ((clean, copy), "holds the same samples as")):
        train_line = refused(*run("train", *map(str, inputs), "--out", str(tmp_path / "m")), needle)
        for code, out in exports(tmp_path, *inputs):
            assert refused(code, out) == train_line


def test_export_of_clean_episodes_writes_strict_json(clean: Path, tmp_path: Path) -> None:
    """The positive control of the refusals above: the clean file is exported, and every JSON file of the data
    set parses without NaN or Infinity (which Python's json would otherwise take)."""
    pytest.importorskip("pyarrow")
    assert all(code == 0 for code, _ in exports(tmp_path, clean))

    def no_constant(name: str) -> None:
        raise AssertionError(f"{name} in a JSON file")
    for f in (tmp_path / "ds_lerobot" / "meta").glob("*.json"):
        json.loads(f.read_text(), parse_constant=no_constant)


@pytest.mark.parametrize(("field", "needle"), [
    ("master/cmd", "master.cmd holds NaN"),  # a column training never reads, but the export writes
    ("slave/tau_ref", "slave.tau_ref holds NaN"),
])
def test_export_refuses_a_non_finite_column_of_its_own(clean: Path, tmp_path: Path, field: str, needle: str) -> None:
    bad = edited(clean, tmp_path, field, 40, 0, float("nan"))  # sample 40: a 50 fps frame (frame 2)
    for code, out in exports(tmp_path, bad):
        refused(code, out, f"{bad}: episode ep_0001", needle, "frame 2")
    huge = edited(clean, tmp_path, "master/tau_raw", 60, 0, 1e300)  # finite, but infinite as float32
    for code, out in exports(tmp_path, huge):
        refused(code, out, "master.tau_raw", "beyond float32's range", "frame 3")


def test_replay_refuses_a_non_finite_master_before_the_arm_moves(tmp_path: Path) -> None:
    """--replay is data entering too: a NaN torque 0.3 s in stopped the arm mid-run; now the same check as train's
    refuses the file before anything moves or is recorded."""
    still = write_episodes(tmp_path / "still.h5", n_eps=1, n=700, still=True)
    with h5py.File(still, "r+") as f:
        f["episodes/ep_0000/master/tau"][300, 1] = float("nan")
    played = tmp_path / "p.h5"
    refused(*run("play", "--replay", str(still), "--duration", "0.5", "--record", str(played)),
            f"{still}: episode ep_0000 master contains NaN or infinity (tau of joint 2 at sample 300",
            "refused for replay")
    assert not played.exists()


# --- YAML: a key given twice, a file far too large -----------------------------------------------------------

DUPLICATES = [
    ("--loop", "control_period: 0.001\nnetwork_period: 0.02\ncontrol_period: 0.002\n", "'control_period'",
     "lines 1 and 3"),
    ("--gains", "kp: [9, 16, 16, 4, 9, 16]\nkd: 6\nkp: 9\n", "'kp'", "lines 1 and 3"),
    ("--arm", "name: a\njoint_margin: 0.03\nname: b\n", "'name'", "lines 1 and 3"),
    ("--calibration", "source: me\ngravity:\n  mass: 1\n  method: x\n  mass: 2\n", "'mass'", "lines 3 and 5"),
    ("--gains", "omega: 30\nmode: velocity\n{g: 1, g: 2}: 3\n", "'g'", "line 3"),
]


@pytest.mark.parametrize(("cmd", "option", "text", "key", "where"), [
    *[("teleop", *d) for d in DUPLICATES],
    *[("identify", *d) for d in DUPLICATES if d[0] != "--gains"],  # identify takes no gains file
])
def test_a_key_given_twice_is_refused_naming_file_key_and_lines(tmp_path: Path, cmd: str, option: str, text: str,
                                                              key: str, where: str) -> None:
    p = tmp_path / "c.yaml"
    p.write_text(text)
    extra = ["--out", str(tmp_path / "cal.yaml")] if cmd == "identify" else ["--duration", "0.1"]
    refused(*run(cmd, option, str(p), *extra), f"{p}: key {key} given twice ({where})")


def test_merge_keys_may_still_be_overridden(tmp_path: Path) -> None:
    """A `<<:` merge and a key after it is YAML's way to override a shared block: not a duplicate."""
    p = tmp_path / "loop.yaml"
    p.write_text("<<: {control_period: 0.001, network_period: 0.04}\nnetwork_period: 0.02\n")
    assert load_yaml(p, LoopConfig).network_period == 0.02


def test_an_oversized_config_is_refused_at_once(tmp_path: Path) -> None:
    big = tmp_path / "gains.yaml"
    line = "# " + "x" * 97 + "\n"
    big.write_text("kp: 9\n" + line * (50 * 2**20 // len(line)))  # 50 MB of comments: took 20 s to refuse
    t0 = time.perf_counter()
    refused(*run("teleop", "--gains", str(big), "--duration", "0.1"), f"{big}: larger than 1 MiB")
    assert time.perf_counter() - t0 < 5
    ok = tmp_path / "ok.yaml"
    ok.write_text("kp: 9\n" + line * ((MAX_CONFIG_BYTES - 10) // len(line)))  # just under the cap: read
    assert load_yaml(ok, GainsConfig).kp == [9.0] * 6


# --- a length change the run never reaches -------------------------------------------------------------------

@pytest.mark.parametrize(("change", "duration"), [
    ("1e9:0.53", ["--duration", "0.5"]),
    ("0.5:0.53", ["--duration", "0.5"]),  # at the very end: no sample has t >= 0.5
    ("74:0.53", []),  # the default --duration, the task spec's play_duration, 74 s
])
def test_play_refuses_a_change_at_or_after_the_end(clean: Path, tmp_path: Path, change: str,
                                                   duration: list[str]) -> None:
    played = tmp_path / "p.h5"
    refused(*run("play", "--replay", str(clean), "--change-length", change, *duration, "--record", str(played)),
            "--change-length", "at or after the run's end", "--duration")
    assert not played.exists()


def test_a_change_inside_the_run_happens(tmp_path: Path) -> None:
    """The positive control: a change set inside the run is applied, as the recorded handle length shows."""
    still = write_episodes(tmp_path / "still.h5", n_eps=1, n=700, still=True)
    played = tmp_path / "p.h5"
    code, out = run("play", "--replay", str(still), "--change-length", "0.2:0.53:0", "--duration", "0.4",
                    "--record", str(played))
    assert code == 0, out
    with h5py.File(played, "r") as f:
        g = f["episodes/ep_0000"]
        t, length = g["time"][:], g["extras/mop_length"][:]
    assert length[0] == pytest.approx(0.48) and length[-1] == pytest.approx(0.53)
    assert t[np.argmax(length > 0.49)] == pytest.approx(0.2, abs=0.011)  # the handle telescopes in 10 ms steps


def test_demo_and_play_run_refuse_a_change_after_the_end() -> None:
    from kinova_bcil.config import paper_calibration
    from kinova_bcil.errors import ConfigError
    from kinova_bcil.tasks.demo import DemoConfig
    from kinova_bcil.tasks.experiment import play_run
    from kinova_bcil.tasks.session import ControlSetup
    from kinova_bcil.tasks.spec import TaskSpec, load_task

    d, spec = DemoConfig(), load_task()
    assert d.change_time < spec.play_duration  # the shipped sizes change inside the run
    spec.check_demo(d.operator.duration, d.change_time)
    short = TaskSpec.model_validate({**spec.model_dump(), "play_duration": 30.0, "stroke_window": (16.0, 29.0)})
    with pytest.raises(ConfigError, match="at or after the run's end at 30 s"):
        short.check_demo(d.operator.duration, d.change_time)  # change_time 36 s
    quick = DemoConfig.quick()
    with pytest.raises(ConfigError, match="at or after the run's end at 13 s"):  # the quick spec's run
        load_task(quick=True).check_demo(quick.operator.duration, 13.0)
    with pytest.raises(ConfigError, match="at or after the run's end"):
        play_run(ControlSetup.demo(paper_calibration()), 0.48, 1.0, replay=(np.zeros((1, 6)),) * 3,
                 change=(1.0, 0.53, 3.0))


# --- checkpoints: not one, or weights that do not fit ----------------------------------------------------------

@pytest.fixture(scope="module")
def checkpoint(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from kinova_bcil.config import ModelConfig
    from kinova_bcil.learning.model import BcilLSTM
    from kinova_bcil.learning.normalize import MinMaxNormalizer
    from kinova_bcil.learning.trainer import Checkpoint, save_checkpoint

    p = tmp_path_factory.mktemp("ck") / "good.pt"
    norm = MinMaxNormalizer.fit(np.random.default_rng(0).standard_normal((50, 18)))
    save_checkpoint(p, Checkpoint.untrained(BcilLSTM(ModelConfig(hidden_size=8, num_layers=1)), norm))
    return p


def _uses(path: Path) -> list[list[str]]:
    return [["play", str(path), "--duration", "0.1"], ["export", str(path), "--onnx", str(path.with_suffix(".onnx"))]]


def test_bytes_that_are_no_checkpoint_say_so(checkpoint: Path, tmp_path: Path) -> None:
    rng = np.random.default_rng(1)
    cut = checkpoint.read_bytes()
    with zipfile.ZipFile(tmp_path / "zip.pt", "w") as z:
        z.writestr("notes.txt", "x")
    for name, data, why in (
        ("noise.pt", rng.bytes(5000), "not the zip archive torch.save writes"),
        ("empty.pt", b"", "an empty file"),
        ("cut.pt", cut[: len(cut) // 2], "a zip archive cut short or damaged"),
        ("zip.pt", None, "a zip archive without torch's data.pkl"),
    ):
        p = tmp_path / name
        if data is not None:
            p.write_bytes(data)
        for args in _uses(p):
            line = refused(*run(*args), f"{p}: not a torch checkpoint ({why})")
            assert "Python objects" not in line and "weights" not in line


def test_weights_that_do_not_fit_the_model_are_one_line(checkpoint: Path, tmp_path: Path) -> None:
    import torch

    blob = torch.load(checkpoint, weights_only=True)
    blob["model_config"]["hidden_size"] = 16  # the file's weights are for 8 units
    wider = tmp_path / "wider.pt"
    torch.save(blob, wider)
    blob = torch.load(checkpoint, weights_only=True)
    del blob["model_state"]["fc.bias"]
    blob["model_state"]["extra.weight"] = torch.zeros(2)
    holed = tmp_path / "holed.pt"
    torch.save(blob, holed)
    n = len(blob["model_state"])  # 6 tensors: 4 of the LSTM layer, fc.weight and fc.bias
    for args in _uses(wider):
        refused(*run(*args), "weights do not fit", "lstm.weight_ih_l0 has shape (32, 18), the model needs (64, 18)",
                f"5 of the wrong shape, of the {n} tensors")
    for args in _uses(holed):
        refused(*run(*args), "fc.bias is missing", "extra.weight is not in the model",
                "1 missing, 1 not in the model")
    # the unedited checkpoint loads (its untrained weights may well drive play out of range: export loads it whole)
    code, out = run("export", str(checkpoint), "--onnx", str(tmp_path / "good.onnx"))
    assert code == 0, out
