"""Test-wide settings: single-threaded BLAS (small matrices; the 2-core machine also runs
vehicle processes), set before numpy is imported by any test module."""

import os

for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")
