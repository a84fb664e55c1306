from __future__ import annotations

import os
from collections.abc import Iterator

# Under pytest-xdist every worker is one process per core: torch's own intra-op threads (one per core by default)
# would oversubscribe the cores, and its spinning threads then slow training tests down 30-fold on a loaded
# machine (seen: a 18 s fixture took 544 s). One thread a worker; set before any test module imports torch.
if os.environ.get("PYTEST_XDIST_WORKER"):
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    os.environ.setdefault("MKL_NUM_THREADS", "1")

import pytest

from kinova_bcil.drivers.sim import registry


@pytest.fixture(autouse=True)
def _fresh_sim_worlds() -> Iterator[None]:
    """Every test starts and ends with no simulated arm left in the process-wide registry."""
    registry.clear()
    yield
    registry.clear()
