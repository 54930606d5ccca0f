"""Native thread settings of the solver stack, applied by the command-line entry points.

IPOPT's MUMPS calls CasADi's bundled OpenBLAS.  Its worker threads cost more than they bring
on KKT systems of a few hundred rows, and on a shared 2-core machine they spin against the
other processes (a daemon per vehicle, the simulator, the Monte Carlo workers): the
centralized 3-robot cold solve of `cg-planner bench` took 8.1 s of CPU (1.8 s of it system
time) and 24 s of wall time with the default threads, 6.0 s of CPU and 7.9 s of wall time
with one, at the same load (docs/performance.md).  The variables must be set before the
libraries start their thread pools, hence at the entry points; an explicit setting in the
environment wins.
"""

from __future__ import annotations

import os

__all__ = ["limit_native_threads"]

_VARIABLES = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS")


def limit_native_threads(n_threads: int = 1) -> None:
    """Default the BLAS / OpenMP thread counts to ``n_threads`` unless already set."""
    for name in _VARIABLES:
        os.environ.setdefault(name, str(int(n_threads)))
