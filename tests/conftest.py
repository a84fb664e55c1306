from __future__ import annotations

from collections.abc import Iterator

import pytest

from kinova_bcil.drivers.sim import registry


@pytest.fixture(autouse=True)
def _fresh_sim_worlds() -> Iterator[None]:
    """Every test starts and ends with no simulated arm left in the process-wide registry."""
    registry.clear()
    yield
    registry.clear()
