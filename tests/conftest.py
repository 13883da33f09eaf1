"""Shared fixtures: the example datasets (when ../shared is beside the clone) and small models."""

from __future__ import annotations

from pathlib import Path

import pytest

SHARED_DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"


@pytest.fixture(scope="session")
def shared_data() -> Path:
    if not (SHARED_DATA / "rig-baseline" / "dataset.toml").exists():
        pytest.skip(f"needs the shared datasets: {SHARED_DATA} (../shared/data beside the clone) is absent")
    return SHARED_DATA
