"""Shared test configuration.

BLAS threading is pinned to one thread before numpy loads: the solvers'
Krylov vector operations are tiny per call, and multithreaded BLAS on a
loaded 2-core machine made them 5–50× slower.
"""

import os

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import numpy as np  # noqa: E402
import pytest  # noqa: E402


@pytest.fixture
def rng():
    """A fixed-seed generator (tests are deterministic)."""
    return np.random.default_rng(12345)
