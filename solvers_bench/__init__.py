"""solvers_bench: benchmarks of mpcarm, a program of its own next to the package.

``python -m solvers_bench.micro`` times the per-step building blocks (dynamics, the qr
controller step) with one BLAS thread and reports medians and p99.
``python -m solvers_bench {run,report,study,export}`` is the benchmark harness: the
closed-loop and open-loop timing grid, its report, the constrained-vs-unconstrained study
and the QP test-set export (see ``docs/benchmarks.md``).

The harness needs the ``bench`` extra (``pip install 'mpcarm[bench]'``: progress bars, BLAS
thread control, Dask) on top of mpcarm's own dependencies; without it the command lines say so
in one line and exit with status 2 (:func:`require_bench`).
"""

import os

# One BLAS thread for every measurement of the harness (small dense matrices are fastest so, and
# the figures stay comparable): set here, before any module of the package loads numpy.
for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ[_var] = "1"

import importlib  # noqa: E402
import sys  # noqa: E402
import warnings  # noqa: E402

from mpcarm.exceptions import FormulationWarning  # noqa: E402

BENCH_MODULES = ("tqdm", "threadpoolctl")
"""Modules of the ``bench`` extra every harness command needs (Dask only for ``--scheduler``)."""

BENCH_EXTRA = "pip install 'mpcarm[bench]'"


class UserError(Exception):
    """A mistake in the command line or its environment (reported in one line, exit 2)."""


def missing_modules(modules: tuple[str, ...] = BENCH_MODULES) -> list[str]:
    """The modules of ``modules`` that fail to import."""
    missing = []
    for name in modules:
        try:
            importlib.import_module(name)
        except ImportError:
            missing.append(name)
    return missing


def require_bench(modules: tuple[str, ...] = BENCH_MODULES) -> None:
    """Exit with status 2 and one line ``error: ...`` when a module of the bench extra is missing."""
    missing = missing_modules(modules)
    if missing:
        print(f"error: solvers_bench needs the bench extra (missing: {', '.join(missing)}); "
              f"install it with: {BENCH_EXTRA}", file=sys.stderr)
        raise SystemExit(2)

# The benchmarks run every backend on both formulations on purpose, the known-poor pairs too
# (their results are in the tables): the controller's warning about them is not news here.
warnings.filterwarnings("ignore", category=FormulationWarning)
