"""Shared test configuration: single-threaded numerics and the location of the real sample data."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("MPLBACKEND", "Agg")

try:  # torch is optional for most tests; when present it must not oversubscribe the 2 cores
    import torch

    torch.set_num_threads(1)
except ImportError:  # pragma: no cover
    pass

REPO = Path(__file__).resolve().parents[1]
REALDATA = Path(os.environ.get("SOFTARM_REALDATA", REPO.parent / "shared" / "realdata"))


@pytest.fixture(scope="session")
def realdata() -> Path:
    """Folder of real recordings by others (kept outside the repository); skips when absent."""
    if not REALDATA.is_dir():
        pytest.skip(f"real sample data not found at {REALDATA} (set SOFTARM_REALDATA)")
    return REALDATA
