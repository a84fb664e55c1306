"""A broad set of bad inputs against every `bcil` command, each run as a user's command line (CliRunner, in a scratch
folder): each must end in one clean line (non-zero exit, the last line an "Error: ..." line, no traceback, no hang),
and no file that was there before may change. Each class of issue 34's findings has its cases here.
"""

from __future__ import annotations

import hashlib
import os
import signal
from collections.abc import Iterator
from pathlib import Path

import h5py
import numpy as np
import pytest
from click.testing import CliRunner

from kinova_bcil.cli.main import cli

YAML = {  # file name -> text: configs that must be refused
    "kp_huge.yaml": "kp: 1.0e308", "kf_huge.yaml": "kf: 1.0e6", "kp_bool.yaml": "kp: [true, 1, 1, 1, 1, 1]",
    "kp_nan.yaml": "kp: .nan", "omega_inf.yaml": "omega: .inf", "g_inf.yaml": "g: .inf", "M_zero.yaml": "M: 0",
    "kd_neg.yaml": "kd: -1", "mode.yaml": "mode: fast", "extra.yaml": "kq: 1", "list.yaml": "- 1",
    "broken.yaml": "kp: [1, 2", "coulomb_inf.yaml": "coulomb: .inf", "viscous_neg.yaml": "viscous: -100",
    "inertia_zero.yaml": "inertia: 0", "vel_huge.yaml": "velocity_limit: 100", "margin.yaml": "joint_margin: 1.0e9",
    "torque_bool.yaml": "torque_limit: true", "missed.yaml": "max_missed_cycles: 1000000000",
    "missed_bool.yaml": "max_missed_cycles: true", "reply_inf.yaml": "reply_timeout: .inf",
    "reply_2.yaml": "reply_timeout: 2.0", "period.yaml": "control_period: 0", "multiple.yaml": "network_period: 0.0015",
    "latency.yaml": "reply_timeout: 0.02\nmax_missed_cycles: 10",
    "dup.yaml": "control_period: 0.001\ncontrol_period: 0.002",
}
GAINS = ["kp_huge", "kf_huge", "kp_bool", "kp_nan", "omega_inf", "g_inf", "M_zero", "kd_neg", "mode", "extra", "list",
         "broken"]
CAL = ["coulomb_inf", "viscous_neg", "inertia_zero", "extra", "list"]
ARM = ["vel_huge", "margin", "torque_bool", "extra"]
LOOP = ["missed", "missed_bool", "reply_inf", "reply_2", "period", "multiple", "latency", "extra", "dup"]

HANG_AFTER = 60  # s: a case still running then counts as hung
NUMBERS = ["nan", "inf", "-inf", "-1", "0", "abc", "1e309"]


def cases() -> list[list[str]]:
    c: list[list[str]] = []
    rec = ["record", "--out", "new.h5", "--duration", "0.1"]
    tel = ["teleop", "--duration", "0.1"]
    ply = ["play", "--replay", "good.h5", "--duration", "0.1"]
    for base in (tel, rec, ply):
        c += [[*base, "--mop-length", v] for v in ["0", "-1", "10", "nan", "inf", "0.2", "1", "x"]]
        c += [[*base, "--duration", v] for v in ["nan", "inf", "-1", "0", "x", "1e9"]]
        c += [[*base, "--gains", f"{n}.yaml"] for n in GAINS]
        c += [[*base, "--calibration", f"{n}.yaml"] for n in CAL]
        c += [[*base, "--arm", f"{n}.yaml"] for n in ARM]
        c += [[*base, "--loop", f"{n}.yaml"] for n in LOOP]
        c += [[*base, "--gains", p] for p in ["missing.yaml", ".", "fifo"]]
        c += [[*base, "--slave-bitrate", v] for v in ["0", "-5", "x"]]
        c.append([*base, "--slave-interface", "no-such-bus"])
    for base in (tel, rec):
        c += [[*base, "--master-channel", "slave"], [*base, "--master-bitrate", "0"]]
    c += [[*rec[:3], "--mop-length", v] for v in ["0.4:nan", "0.5:0.4", "0.4:0.5:0.6", ":"]]
    c += [["record", "--out", p, "--duration", "0.1"] for p in ["good.h5", ".", "nodir/x.h5", "ro/x.h5"]]
    c += [["record", "--out", p, "--resume", "--duration", "0.1"] for p in ["cut.h5", "text.h5", "link.h5"]]
    c += [["record", "--out", "new.h5", "--episodes", v] for v in ["0", "-1", "x"]]
    c += [["record", "--out", "new.h5", "--reach-gap", v] for v in ["nan", "-1", "0.05:0.01", "1"]]
    c += [["record", "--out", "new.h5", "--slave-push", v] for v in ["nan:1", "12", "12:0", "-1:1", "100:1"]]
    c += [[*ply, "--change-length", v] for v in ["nan:0.5", "0.1:0.5:nan", "1:0.1", "-1:0.5", "x", "1:2:3:4"]]
    c += [[*ply, "--blend-in", v] for v in ["nan", "-1", "inf"]]
    c += [[*ply, "--episode", v] for v in ["-1", "99"]]
    c += [["play", "--replay", p, "--duration", "0.1"] for p in ["cut.h5", "text.h5", "fifo", "link.h5", "jump.h5"]]
    c += [["play", "--duration", "0.1"], ["play", "bad.pt", "--duration", "0.1"], ["play", "text.h5"],
          [*ply, "--record", "ro/x.h5"], [*ply, "--record", "text.h5"]]
    ident = ["identify", "--out", "cal.yaml", "--channel", "probe-ident"]
    c += [[*ident, "--cutoff", v] for v in NUMBERS]
    c += [[*ident, "--noise", v] for v in ["nan", "inf", "-1", "1e9"]]
    c += [[*ident, "--duration", v] for v in NUMBERS]
    c += [[*ident, "--speed-fraction", v] for v in ["nan", "0", "-1"]]
    c += [[*ident, "--joints", v] for v in ["6", "-1", "a", ""]]
    c += [["identify", "--out", p] for p in [".", "nodir/c.yaml", "ro/c.yaml"]]
    c += [[*ident, "--arm", f"{n}.yaml"] for n in ARM] + [[*ident, "--loop", f"{n}.yaml"] for n in LOOP]
    for cmd in ("inspect", "plot"):
        extra = ["--out", "p.png"] if cmd == "plot" else []
        c += [[cmd, p, *extra] for p in ["missing.h5", ".", "text.h5", "cut.h5", "fifo", "link.h5", "empty.h5"]]
    c += [["plot", "good.h5", "--out", "p.png", "--episode", v] for v in ["-1", "99"]]
    c += [["plot", "good.h5", "--out", "p.png", "--what", "nothing"], ["plot", "good.h5", "--out", "ro/p.png"]]
    c += [["train", *d, "--out", "m"] for d in [["missing.h5"], ["text.h5"], ["cut.h5"], ["good.h5", "good.h5"],
                                                 ["good.h5", "copy.h5"], ["played.h5"], ["fifo"]]]
    c += [["demo", "--quick", *a] for a in [["--demos", "0"], ["--demos", "-1"], ["--epochs", "0"],
                                             ["--epochs", "-3"], ["--out", "ro/r"], ["--out", "text.h5"]]]
    c += [["export", "missing", "--onnx", "x.onnx"], ["export", "bad.pt", "--onnx", "x.onnx"]]
    c += [["no-such-command"], ["record"], ["info", "--bogus"]]
    # outputs that are the command's own inputs, or files of another kind
    c += [["export", "model", "--onnx", p] for p in ["model/best.pt", "model/last.pt", "model/metrics.csv"]]
    c += [["plot", "good.h5", "--out", "good.h5"], ["plot", "good.h5", "--out", "model/best.pt"]]
    c += [["export-dataset", "good.h5", "--format", "robomimic", "--out", "good.h5"]]
    c += [[*ply, "--video", "good.h5"], [*ply, "--record", "good.h5"], [*ply, "--view-save", "good.h5"]]
    # values HDF5 or the run cannot hold, checked before anything moves
    c += [[*rec, "--seed", v] for v in ["18446744073709551616", "9223372036854775808", "-1", "x"]]
    c += [["train", "good.h5", "--out", "m", "--seed", "-1"]]
    c += [[*ply, "--change-length", v] for v in ["1e9:0.53", "0.1:0.53"]]
    # one intake for every way data enters
    c += [["export-dataset", "nan.h5", "--out", "dsn", "--fps", "50"],
          ["export-dataset", "nan.h5", "--format", "robomimic", "--out", "rm.hdf5"],
          ["export-dataset", "good.h5", "copy.h5", "--out", "dsc"], ["play", "--replay", "nan.h5", "--duration", "0.1"],
          ["train", "nan.h5", "--out", "m"], ["train", "zero.h5", "--out", "m"], ["inspect", "ext.h5"],
          ["export-dataset", "ext.h5", "--out", "dse"], ["record", "--out", "new.h5", "--gains", "big.yaml"]]
    # writing where no disk is
    c += [["export-dataset", "good.h5", "--out", p] for p in ["/proc/ds", "/sys/ds"]]
    c += [[*ply, "--video", "/proc/v.mp4"], ["record", "--out", "/proc/x.h5", "--duration", "0.1"]]
    # checkpoints that are not
    c += [["play", p, "--duration", "0.1"] for p in ["random.pt", "empty.pt"]]
    return c


def make_files(d: Path) -> None:
    for name, text in YAML.items():
        (d / name).write_text(text + "\n")
    os.mkfifo(d / "fifo")
    (d / "text.h5").write_text("not hdf5\n")
    # "ro/...": a path whose folder part is a file, so nothing can be written there even by root (who passes
    # permission bits, so a chmod-ed folder would prove nothing here)
    (d / "ro").write_text("a file where a folder must be\n")
    r = CliRunner().invoke(cli, ["record", "--out", str(d / "good.h5"), "--duration", "1", "--quiet"])
    assert r.exit_code == 0, r.output
    (d / "copy.h5").write_bytes((d / "good.h5").read_bytes())
    (d / "cut.h5").write_bytes((d / "good.h5").read_bytes()[:3000])
    r = CliRunner().invoke(cli, ["play", "--replay", str(d / "good.h5"), "--duration", "0.2", "--record",
                                 str(d / "played.h5")])
    assert r.exit_code == 0, r.output
    (d / "jump.h5").write_bytes((d / "good.h5").read_bytes())
    with h5py.File(d / "jump.h5", "r+") as f:
        f["episodes/ep_0000/master/theta"][500:, 1] = 0.0
    (d / "link.h5").write_bytes((d / "good.h5").read_bytes())
    with h5py.File(d / "link.h5", "r+") as f:
        g = f["episodes/ep_0000/master"]
        del g["theta"]
        g["theta"] = h5py.ExternalLink("/etc/hostname", "/x")
    with h5py.File(d / "empty.h5", "w"):
        pass
    (d / "nan.h5").write_bytes((d / "good.h5").read_bytes())
    with h5py.File(d / "nan.h5", "r+") as f:
        f["episodes/ep_0000/slave/theta"][100, 2] = np.nan
        f["episodes/ep_0000/slave/tau"][200, 0] = np.inf
        f["episodes/ep_0000/master/tau"][50, 4] = np.nan  # what a replay plays
    (d / "zero.h5").write_bytes((d / "good.h5").read_bytes())
    with h5py.File(d / "zero.h5", "r+") as f:
        f["episodes/ep_0000"].attrs["n_samples"] = 0
    (d / "ext.h5").write_bytes((d / "good.h5").read_bytes())
    with h5py.File(d / "ext.h5", "r+") as f:
        del f["episodes"]
        f["episodes"] = h5py.ExternalLink(str(d / "good.h5"), "/episodes")
    (d / "big.yaml").write_text("# padding\n" * 300_000)  # 3 MB: a config is a few kB
    (d / "random.pt").write_bytes(np.random.default_rng(0).bytes(4096))
    (d / "empty.pt").write_bytes(b"")
    r = CliRunner().invoke(cli, ["train", str(d / "good.h5"), "--out", str(d / "model"), "--epochs", "1", "--hidden",
                                 "8", "--layers", "1", "--window", "20", "--val-episodes", "0", "--quiet"])
    assert r.exit_code == 0, r.output
    import argparse

    import torch

    torch.save({"schema": argparse.Namespace(a=1)}, d / "bad.pt")


class Hang(Exception):
    pass


def _alarm(signum: int, frame: object) -> None:
    raise Hang


def classify(args: list[str]) -> tuple[str, str]:
    signal.signal(signal.SIGALRM, _alarm)
    signal.alarm(HANG_AFTER)
    try:
        r = CliRunner().invoke(cli, args)
    except Hang:
        return "hang", f"no answer after {HANG_AFTER} s"
    finally:
        signal.alarm(0)
    if isinstance(r.exception, Hang):
        return "hang", f"no answer after {HANG_AFTER} s"
    out = r.output.strip()
    if r.exception is not None and not isinstance(r.exception, SystemExit):
        return "traceback", f"{type(r.exception).__name__}: {r.exception}"
    if r.exit_code == 0:
        return "accepted", out.splitlines()[-1] if out else ""
    last = out.splitlines()[-1] if out else ""
    return ("clean" if last.startswith("Error:") else "unclear"), last


def _digests(d: Path) -> dict[str, str]:
    """Every regular file under `d` (the FIFO and links left out) by its content's hash."""
    out = {}
    for p in sorted(d.rglob("*")):
        if p.is_file() and not p.is_symlink() and p.stat().st_size < 2**24:
            out[str(p.relative_to(d))] = hashlib.sha256(p.read_bytes()).hexdigest()
    return out


@pytest.fixture(scope="module")
def scratch(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Path]:
    d = tmp_path_factory.mktemp("bad")
    old = Path.cwd()
    os.chdir(d)  # the cases name their files relative to the folder, as a user's command line does
    try:
        make_files(d)
        yield d
    finally:
        os.chdir(old)


CASES = cases()


@pytest.mark.slow
@pytest.mark.parametrize("args", CASES, ids=[" ".join(c)[:90] for c in CASES])
def test_a_bad_input_is_one_clean_line_and_changes_no_file(scratch: Path, args: list[str]) -> None:
    os.chdir(scratch)
    before = _digests(scratch)
    kind, line = classify(args)
    assert kind == "clean", f"{kind}: bcil {' '.join(args)}\n{line}"
    after = _digests(scratch)
    changed = [n for n, h in before.items() if after.get(n) != h]
    assert not changed, f"bcil {' '.join(args)} changed or removed {changed}"
    for extra in set(after) - set(before):  # a refused command leaves nothing behind
        (scratch / extra).unlink()
        raise AssertionError(f"bcil {' '.join(args)} left {extra} behind")
