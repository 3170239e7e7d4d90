"""Offline experiments of the study's methods (parameter sweeps such as the Fig. 6 diffusion-time study).

``single_threaded_blas`` pins the BLAS libraries already loaded in this process to one thread: the
adaptation's banded Cholesky runs several times slower when OpenBLAS spreads it over a busy machine's cores.
"""

from __future__ import annotations

import ctypes
import os

_SET_THREADS = (
    "openblas_set_num_threads",
    "scipy_openblas_set_num_threads",
    "scipy_openblas_set_num_threads64_",
    "openblas_set_num_threads64_",
)


def single_threaded_blas() -> list[str]:
    """Set every loaded OpenBLAS to one thread; returns the libraries changed (empty if none was found).

    Environment variables (OPENBLAS_NUM_THREADS) only act before the library loads; numpy and scipy are
    loaded long before a sub-command runs, so this calls each library's own setter instead.
    """
    import numpy  # noqa: F401  (make sure both BLAS copies are loaded before looking)
    import scipy.linalg  # noqa: F401

    for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ.setdefault(var, "1")  # for anything loaded later (and child processes)
    changed: list[str] = []
    try:
        with open("/proc/self/maps", encoding="utf-8") as maps:
            paths = {line.split()[-1] for line in maps if "openblas" in line.lower() and "/" in line}
    except OSError:  # not Linux: nothing to do but the environment variables
        return changed
    for path in sorted(paths):
        try:
            lib = ctypes.CDLL(path)
        except OSError:
            continue
        for symbol in _SET_THREADS:
            if hasattr(lib, symbol):
                getattr(lib, symbol)(1)
                changed.append(os.path.basename(path))
                break
    return changed
