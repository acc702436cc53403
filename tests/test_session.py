"""The test session's own set-up (tests/conftest.py, tests/blas_threads.py)."""

from __future__ import annotations

import os

import blas_threads


def test_blas_threads_were_set_before_numpy_loaded():
    # Set after NumPy had loaded OpenBLAS, the variables would change nothing, and the suite's
    # BLAS threads would spin against the background quick run again.
    assert not blas_threads.NUMPY_LOADED_FIRST
    for variable in blas_threads.BLAS_THREAD_VARIABLES:
        assert os.environ.get(variable), variable
