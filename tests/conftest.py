"""Test-wide settings: single-threaded BLAS (small matrices; the 2-core machine also runs
vehicle processes), set before numpy is imported by any test module."""

import os

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

# `@pytest.mark.requires(...)`: skip naming what is missing; fail instead under .ci/run
from requires import (  # noqa: E402, F401
    pytest_collection_modifyitems,
    pytest_runtest_makereport,
)

pytest_plugins = ["pytester"]  # tests/test_requires.py runs pytest on small test files
