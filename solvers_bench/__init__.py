"""solvers_bench: benchmarks of mpcarm, a program of its own next to the package.

``python -m solvers_bench.micro`` times the per-step building blocks (dynamics, the qr
controller step) with one BLAS thread and reports medians and p99.
``python -m solvers_bench {run,report,study,export}`` is the benchmark harness: the
closed-loop and open-loop timing grid, its report, the constrained-vs-unconstrained study
and the QP test-set export (see ``docs/benchmarks.md``).
"""

import warnings

from mpcarm.exceptions import FormulationWarning

# The benchmarks run every backend on both formulations on purpose, the known-poor pairs too
# (their results are in the tables): the controller's warning about them is not news here.
warnings.filterwarnings("ignore", category=FormulationWarning)
