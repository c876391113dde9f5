"""BLAS thread limit, set once at each program's entry point.

The controller's linear algebra is on matrices of about 30 x 30 and the
planner's on a few hundred rows: OpenBLAS / OpenMP worker threads only add
wake-up latency and take the other core from the rest of the program (measured:
a 10-waypoint minimum-snap reference 56 ms with the default threads on this
2-core machine, 0.45 ms with one). The variables are read when numpy first
loads its BLAS, so :func:`limit_blas_threads` must run before anything imports
numpy: it is the first statement of ``python -m companion``, ``python -m soc``
and the ``safetaxi`` command. A value the user set is kept.
"""
from __future__ import annotations

import os
import sys

VARIABLES = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")


def limit_blas_threads() -> bool:
    """Default every BLAS thread variable to 1; False if numpy was imported already (too late)."""
    for name in VARIABLES:
        os.environ.setdefault(name, "1")
    return "numpy" not in sys.modules
