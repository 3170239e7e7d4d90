"""Process-wide run-time settings shared by the runner, the benchmarks and the experiments.

The adaptation's banded Cholesky runs several times slower when OpenBLAS spreads it over a busy machine's cores,
so every process that runs the control loop or an adaptation benchmark limits BLAS to one thread.
"""

from __future__ import annotations

import os


def single_threaded_blas() -> list[str]:
    """Limit every loaded BLAS (numpy's and scipy's OpenBLAS copies) to one thread; returns the libraries limited.

    Environment variables only act before a library loads, and numpy and scipy are loaded long before a
    sub-command runs, so this asks threadpoolctl to set each loaded library's own thread count.
    """
    import numpy  # noqa: F401  (make sure both BLAS copies are loaded before looking)
    import scipy.linalg  # noqa: F401
    from threadpoolctl import threadpool_info, threadpool_limits

    for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ.setdefault(var, "1")  # for anything loaded later (and child processes)
    threadpool_limits(limits=1, user_api="blas")
    return sorted(os.path.basename(i["filepath"]) for i in threadpool_info() if i["user_api"] == "blas")
