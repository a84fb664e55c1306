"""The device and the arithmetic a training runs in: the device asked for, and bf16 autocast where a probe shows
the device can train an LSTM in it (else float32); and oneDNN switched on or off for a block.
"""

from __future__ import annotations

import contextlib
import functools
from collections.abc import Iterator

import torch

from kinova_bcil.errors import LearningError, first_line


def pick_device(name: str) -> torch.device:
    if name == "cuda" and not torch.cuda.is_available():
        raise LearningError("device cuda requested but torch sees no CUDA GPU")
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(name)


@contextlib.contextmanager
def mkldnn(enabled: bool) -> Iterator[None]:
    """Set oneDNN on or off for a block. torch.backends.mkldnn.flags() also touches TF32 and warns on CPU builds."""
    before = torch.backends.mkldnn.enabled
    # setattr: the attribute is a ContextProp descriptor that typing does not see as a bool.
    setattr(torch.backends.mkldnn, "enabled", enabled)  # noqa: B010
    try:
        yield
    finally:
        setattr(torch.backends.mkldnn, "enabled", before)  # noqa: B010


@functools.cache
def bf16_unavailable(device_type: str = "cpu") -> str | None:
    """Why bf16 autocast cannot train an LSTM on this device type, or None when it can.

    A probe, not a table of CPU flags: one forward and backward of a small 2-layer LSTM under bf16 autocast with
    oneDNN on, as the trainer runs it. oneDNN's bf16 LSTM needs AVX-512 bf16 or AMX; elsewhere it raises
    "could not create a primitive descriptor" (ONEDNN_MAX_CPU_ISA=AVX2, read when oneDNN starts, imitates that).

    :param device_type: "cpu" or "cuda"
    :returns: None, or the first line of the error the probe met
    """
    gen = torch.random.get_rng_state()  # the probe must not move the caller's seeded stream
    try:
        with mkldnn(True):
            lstm = torch.nn.LSTM(4, 8, num_layers=2, batch_first=True).to(device_type)
            x = torch.ones(2, 3, 4, device=device_type)
            with torch.autocast(device_type, dtype=torch.bfloat16):
                out, _ = lstm(x)
            out.float().sum().backward()
    except RuntimeError as e:
        return first_line(e)
    finally:
        torch.random.set_rng_state(gen)
    return None


def resolve_precision(requested: str, device: torch.device) -> str:
    """The precision a run uses: "float32" or "bf16". "auto" is bf16 where the probe runs, else float32.

    :raises LearningError: "bf16" asked where the device cannot run it (before any work is done)
    """
    if requested == "float32":
        return "float32"
    why = bf16_unavailable(device.type)
    if requested == "bf16" and why is not None:
        raise LearningError(
            f"--precision bf16: this {device.type} cannot train a bf16 LSTM ({why.split('. ')[0]}); "
            "use --precision auto or float32"
        )
    return "bf16" if why is None else "float32"


def precision_line(requested: str, used: str, device: torch.device) -> str:
    """One line saying what arithmetic the run uses and why."""
    if requested != "auto":
        return f"precision {used} (asked)"
    if used == "bf16":
        return f"precision bf16 autocast (auto: the {device.type} runs a bf16 LSTM)"
    return f"precision float32 (auto: the {device.type} cannot run a bf16 LSTM)"
