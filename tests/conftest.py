"""Shared fixtures: where the real images are, and a seeded Generator."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
REAL = Path(os.environ.get("MICROCAL_REAL_DATA", ROOT.parent / "shared" / "data" / "real"))


@pytest.fixture
def real_data() -> Path:
    """The folder of real photographs (../shared/data/real); skips when absent."""
    if not REAL.is_dir():
        pytest.skip(f"real images not found at {REAL} (set MICROCAL_REAL_DATA)")
    return REAL


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(12345)
