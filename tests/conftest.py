"""Shared fixtures: where the real images are, and a seeded Generator."""

from __future__ import annotations

import os
import sys
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
# the tests' shared helpers (tests/_cli.py) import as top-level modules
sys.path.insert(0, str(Path(__file__).resolve().parent))
# no on-disk detection cache in tests (they count detections); the cache's
# own tests give it a folder of their own
os.environ["MICROCAL_CACHE_DIR"] = "off"
# the real photographs of tests/data/real (MICROCAL_REAL_DATA: another folder of the same layout)
REAL = Path(os.environ.get("MICROCAL_REAL_DATA") or ROOT / "tests" / "data" / "real")


@pytest.fixture
def real_data() -> Path:
    """The folder of real photographs (tests/data/real or MICROCAL_REAL_DATA); skips when absent."""
    if not REAL.is_dir():
        pytest.skip(f"real images not found at {REAL} (set MICROCAL_REAL_DATA)")
    return REAL


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(12345)


def _one_line_error(r, *needles):
    """A command's bad-input outcome: exit 2, one line on stderr, no
    traceback, each of ``needles`` in it."""
    assert r.returncode == 2, r.stderr
    assert "Traceback" not in r.stderr and len(r.stderr.strip().splitlines()) == 1, r.stderr
    for n in needles:
        assert n in r.stderr, r.stderr


@pytest.fixture
def one_line_error():
    """:func:`_one_line_error`, for the CLI tests' bad input."""
    return _one_line_error
