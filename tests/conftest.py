"""Shared fixtures (kept minimal on purpose)."""

import numpy as np
import pytest


@pytest.fixture
def rng() -> np.random.Generator:
    """A fresh, fixed-seed generator per test: every test is deterministic."""
    return np.random.default_rng(20240611)


@pytest.fixture(scope="session", autouse=True)
def compiled_kernels() -> None:
    """The fit kernels compiled (or loaded from numba's cache) once, before any test: on a fresh clone the
    services and judge processes the tests start then load them instead of each compiling them at once."""
    from servoid.core.kernels import warm

    warm()
