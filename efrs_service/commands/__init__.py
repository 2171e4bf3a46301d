"""Subcommands of `efrs`: one module each, each with `register(subparsers)`."""

import os

# The perception runs small matrices on one thread; OpenBLAS's worker threads bring nothing to
# them, and after each call they spin waiting for more work: measured, a core's third while the
# pipeline runs, on a 2-core machine (or a prosthesis's board) that the service shares. `efrs` sets
# this before the subcommands import numpy; an explicit setting in the environment wins.
BLAS_THREADS = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")


def one_blas_thread() -> None:
    for var in BLAS_THREADS:
        os.environ.setdefault(var, "1")
