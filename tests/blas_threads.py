"""One BLAS thread per process in the test session, set before anything loads NumPy.

tests/conftest.py imports this module first, before any test module and before NumPy; the
children the tests start (the CLI, the background quick run, pool workers) inherit the
variables. The suite keeps two processes busy on a 2-core machine (the tests and the background
``run --quick``, tests/quick_run.py; or a test and its pool's workers), and OpenBLAS starts a
thread per core in each: the threads then spin against each other. Measured on the same loaded
machine (load 7-9), tests/test_campaign_flights.py: 22.5 CPU-s with a thread per core against
7.8 CPU-s with one (docs/reliability.md, "The test suite"). Variables a user set stand.
"""

from __future__ import annotations

import os
import sys

# OpenBLAS (NumPy's and SciPy's copies) and any OpenMP runtime.
BLAS_THREAD_VARIABLES = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS")
# OpenBLAS reads its thread count once, when it is loaded: set after NumPy, they would do nothing.
NUMPY_LOADED_FIRST = "numpy" in sys.modules

for _variable in BLAS_THREAD_VARIABLES:
    os.environ.setdefault(_variable, "1")
