"""One episode as a figure in the style of the paper's Figs. 5-8: one subplot per joint, master and slave overlaid."""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # files only: no display is needed or wanted (plots are made on robots and CI machines)

import matplotlib.pyplot as plt

from kinova_bcil.errors import RecordingError
from kinova_bcil.fileio import atomic_path
from kinova_bcil.recording import schema
from kinova_bcil.recording.reader import EpisodeData
from kinova_bcil.types import N_JOINTS

_LABELS = {
    "theta": ("angle", "rad"),
    "dtheta": ("angular velocity", "rad/s"),
    "tau": ("torque", "Nm"),
    "tau_raw": ("raw torque", "Nm"),
    "cmd": ("command", None),
    "tau_ref": ("torque reference", "Nm"),
}


def plot_episode(
    ep: EpisodeData, out_png: str | os.PathLike[str], what: Sequence[str] = ("theta", "tau"), dpi: int = 110
) -> Path:
    """Write a PNG with one column per quantity in `what` and one row per joint (6); returns the path.

    The file appears complete or not at all (written beside the target, then renamed).
    """
    bad = [w for w in what if w not in schema.ARM_FIELDS]
    if not what or bad:
        raise RecordingError(f"cannot plot {bad or 'nothing'}: choose from {', '.join(schema.ARM_FIELDS)}")
    out = Path(out_png)
    cols = len(what)
    fig, axes = plt.subplots(N_JOINTS, cols, figsize=(4.2 * cols, 9.0), sharex=True, squeeze=False)
    t = ep.time - ep.time[0] if ep.n_samples else ep.time
    for c, fld in enumerate(what):
        label, unit = _LABELS[fld]
        if unit is None:
            unit = str(ep.attrs.get("cmd_unit", ""))
        m = getattr(ep.master, fld)
        s = getattr(ep.slave, fld)
        for j in range(N_JOINTS):
            ax = axes[j, c]
            ax.plot(t, m[:, j], color="tab:blue", lw=0.9, label="master")
            ax.plot(t, s[:, j], color="tab:red", lw=0.9, ls="--", label="slave")
            ax.set_ylabel(f"J{j} [{unit}]", fontsize=8)
            ax.tick_params(labelsize=7)
            ax.grid(True, lw=0.3, alpha=0.6)
        axes[0, c].set_title(f"{label} response", fontsize=10)
        axes[-1, c].set_xlabel("time [s]", fontsize=8)
    axes[0, 0].legend(fontsize=7, loc="upper right")
    mop = ep.mop_length
    mop_text = f", mop {mop * 1000:.0f} mm" if mop == mop else ""  # NaN check: mop_length is optional
    state = "" if ep.completed else " (incomplete)"
    fig.suptitle(f"{ep.name}{mop_text}{state}", fontsize=11)
    fig.tight_layout()
    try:
        with atomic_path(out) as tmp:
            fig.savefig(tmp, format="png", dpi=dpi)
    except OSError as exc:
        raise RecordingError(f"{out}: cannot write the figure ({exc.strerror or exc})") from None
    finally:
        plt.close(fig)
    return out
