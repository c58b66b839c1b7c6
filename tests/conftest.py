"""Shared fixtures. Real data lives in ../shared/data and is optional: tests that need it skip without it."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
US101_DIR = Path(os.environ.get("XTRACK_US101_DIR", REPO.parent / "shared" / "data" / "ngsim-us101-commonroad"))

# Keep torch to the machine's cores and make CLI error panels wide enough to assert on.
os.environ.setdefault("COLUMNS", "300")


@pytest.fixture(scope="session")
def us101_dir() -> Path:
    if not US101_DIR.is_dir() or not any(US101_DIR.glob("*.xml")):
        pytest.skip(f"real US-101 CommonRoad data not found at {US101_DIR}")
    return US101_DIR


@pytest.fixture(scope="module")
def one_thread():
    """The CI box is small and shared: one intra-op thread is several times faster than two there for
    these small models. Use with ``pytestmark = pytest.mark.usefixtures("one_thread")``."""
    import torch

    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)
