"""Data-parallel training across processes started by torchrun (DistributedDataParallel).

    torchrun --standalone --nproc_per_node=N $(which bcil) train ...

Every rank reads the same data and draws the same batches (the seeded order of training.py); each takes its shard
of every batch's series, its loss weighted by its share of the batch, so that DDP's mean of the ranks' gradients
is the gradient of the whole batch's MSE: one epoch equals single-process training on the same global batch, up
to float rounding. Rank 0 alone writes the model folder and prints. Without torchrun (no WORLD_SIZE), nothing
changes.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import numpy as np
import torch

from kinova_bcil.errors import LearningError


@dataclass(frozen=True)
class Shard:
    """This process's place among the training processes."""

    rank: int = 0
    world: int = 1
    local_rank: int = 0

    @property
    def active(self) -> bool:
        return self.world > 1

    @property
    def writer(self) -> bool:
        """Whether this process writes checkpoints, metrics and progress (rank 0 only)."""
        return self.rank == 0

    def rows(self, n: int) -> tuple[int, int]:
        """[lo, hi) of this rank's series in a batch of n (contiguous, sizes differing by at most one)."""
        cuts = np.linspace(0, n, self.world + 1).round().astype(int)
        return int(cuts[self.rank]), int(cuts[self.rank + 1])


def from_environment(device: torch.device) -> Shard:
    """The shard torchrun describes in RANK / WORLD_SIZE / LOCAL_RANK, its process group started (gloo on CPU,
    nccl on CUDA); a single-process Shard when WORLD_SIZE is unset or 1.

    :raises LearningError: torchrun's variables are malformed, or the process group cannot start
    """
    try:
        world = int(os.environ.get("WORLD_SIZE", "1"))
        rank, local = int(os.environ.get("RANK", "0")), int(os.environ.get("LOCAL_RANK", "0"))
    except ValueError as e:
        raise LearningError(f"torchrun's RANK / WORLD_SIZE / LOCAL_RANK are not integers: {e}") from None
    if world <= 1:
        return Shard()
    import torch.distributed as dist

    if not dist.is_initialized():
        if device.type == "cuda":
            torch.cuda.set_device(local)
        try:
            dist.init_process_group(backend="nccl" if device.type == "cuda" else "gloo")
        except Exception as e:  # a rendezvous that cannot be reached, a port in use
            raise LearningError(f"cannot join the torchrun process group: {e}") from None
    return Shard(rank=rank, world=world, local_rank=local)
