"""One BLAS thread per process in the test session too, set before anything loads NumPy.

tests/conftest.py imports this module first, before any test module and before NumPy, and it
applies the CLI's own rule (:func:`starship_mj.cli.one_blas_thread`, docs/reliability.md, "BLAS
threads") to the test process; the children the tests start inherit the variables. The suite
keeps two processes busy on a 2-core machine (the tests and the background ``run --quick``,
tests/quick_run.py; or a test and its pool's workers), and with a BLAS thread per core in each,
the threads spin against each other.
"""

from __future__ import annotations

import sys

# Whether NumPy was loaded before the rule could apply (then it did nothing: tests/test_session.py).
NUMPY_LOADED_FIRST = "numpy" in sys.modules

from starship_mj.cli import BLAS_THREAD_VARIABLES, one_blas_thread  # noqa: E402  (after the check)

one_blas_thread()
__all__ = ["BLAS_THREAD_VARIABLES", "NUMPY_LOADED_FIRST"]
