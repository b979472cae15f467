"""Fixtures shared by the analyzer's tests."""

from __future__ import annotations

import numpy as np
import pytest

from tests.analyzer.oracles import CALIBRATION_NETS, exact_values, mlp64, trained


@pytest.fixture(scope="session")
def calibration_cases() -> list[tuple]:
    rng = np.random.default_rng(0)
    cases = []
    for sizes, activation, rows, weighted in CALIBRATION_NETS:
        layers = trained(sizes, activation)
        x, bg = rng.normal(size=(150, sizes[0])), rng.normal(size=(rows, sizes[0]))
        w = rng.dirichlet(np.ones(rows)) if weighted else None
        f = mlp64(layers, activation)
        q = f(x)
        tolerance = 0.01 * float(q.max() - q.min())  # the analyzer's default
        cases.append((layers, activation, x, bg, w, exact_values(f, x, bg, w), tolerance))
    return cases
