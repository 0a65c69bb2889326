"""Shared fixtures: tiny models and small stereo pairs (fast on a 2-core CPU)."""

from __future__ import annotations

import importlib
import sys
from collections.abc import Callable
from pathlib import Path
from types import ModuleType

import numpy as np
import pytest
import torch

from model import build_model


@pytest.fixture(autouse=True)
def _seed() -> None:
    torch.manual_seed(0)


BENCH = Path(__file__).resolve().parent.parent / "bench"


@pytest.fixture(scope="session")
def bench() -> Callable[[str], ModuleType]:
    """Imports a script of bench/ by name, as running it does: with bench/ on sys.path, so
    that its imports of the other scripts resolve."""
    if str(BENCH) not in sys.path:
        sys.path.append(str(BENCH))
    return importlib.import_module


@pytest.fixture(scope="session")
def tiny_model():
    """A randomly initialised `tiny` network in eval mode (shared: do not train it)."""
    torch.manual_seed(1234)  # session-scoped: built before the per-test seed
    return build_model("tiny").eval()


@pytest.fixture
def stereo_pair() -> tuple[np.ndarray, np.ndarray]:
    """A 64x128 textured left view and its right view shifted by 4 px."""
    rng = np.random.default_rng(0)
    left = rng.integers(0, 256, size=(64, 132, 3), dtype=np.uint8)
    return left[:, :-4].copy(), left[:, 4:].copy()  # x_right = x_left - 4
