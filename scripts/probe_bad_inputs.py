"""Try a broad set of bad inputs against every `bcil` command and count how each one ended.

    PYTHONPATH=. python scripts/probe_bad_inputs.py [--list]

Each case runs the CLI in-process through click's CliRunner, as a user's command line (in a scratch folder), and
is expected to fail. Outcomes: "clean" (non-zero exit, the last line an "Error: ..." line, no traceback),
"traceback" (an exception escaped the command), "hang" (no answer within HANG_AFTER), "accepted" (exit code 0: a
bad input taken as good). Prints the cases that were not clean and the counts; exit code 1 when any was not clean.
"""

from __future__ import annotations

import os
import signal
import sys
import tempfile
from pathlib import Path

import h5py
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
}
GAINS = ["kp_huge", "kf_huge", "kp_bool", "kp_nan", "omega_inf", "g_inf", "M_zero", "kd_neg", "mode", "extra", "list",
         "broken"]
CAL = ["coulomb_inf", "viscous_neg", "inertia_zero", "extra", "list"]
ARM = ["vel_huge", "margin", "torque_bool", "extra"]
LOOP = ["missed", "missed_bool", "reply_inf", "reply_2", "period", "multiple", "latency", "extra"]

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
    return ("clean" if last.startswith(("Error:", "SIGTERM", "Usage:")) or "Error" in last else "unclear"), last


def main() -> int:
    all_cases = cases()
    if "--list" in sys.argv:
        print("\n".join(" ".join(c) for c in all_cases))
        return 0
    counts = {"clean": 0, "traceback": 0, "accepted": 0, "unclear": 0, "hang": 0}
    with tempfile.TemporaryDirectory() as tmp:
        d = Path(tmp)
        old = Path.cwd()
        os.chdir(d)
        try:
            make_files(d)
            for args in all_cases:
                kind, line = classify(args)
                counts[kind] += 1
                if kind != "clean":
                    print(f"{kind:9s} bcil {' '.join(args)}\n          {line[:150]}")
        finally:
            os.chdir(old)
    print(f"{len(all_cases)} bad inputs: {counts['clean']} clean one-line errors, {counts['traceback']} tracebacks, "
          f"{counts['accepted']} wrongly accepted, {counts['unclear']} failed without a clear line, "
          f"{counts['hang']} hung")
    return 0 if counts["clean"] == len(all_cases) else 1


if __name__ == "__main__":
    sys.exit(main())
