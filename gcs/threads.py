"""One BLAS thread per process, set before numpy is first imported (here, or in a process
about to be spawned, which inherits the environment).

The filter's matrices are small (4N × 4N): BLAS threads only contend for the cores with the
vehicle processes (a SITL run was ~4× slower) or with the other workers of a campaign (two
workers with two BLAS threads each on two cores ran every task half as fast)."""

import os

BLAS_THREAD_VARS = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")


def one_blas_thread() -> None:
    """Ask for one BLAS thread, unless the user's environment already says how many."""
    for var in BLAS_THREAD_VARS:
        os.environ.setdefault(var, "1")
