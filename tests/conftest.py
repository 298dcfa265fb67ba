"""Shared pytest configuration of the mpcarm test suite.

Two jobs:

* make ``import mpcarm`` work when the tests are run from a checkout without installing the
  package; once mpcarm is installed (editable or not) the path below is the package's own
  location and the insertion is harmless;
* run BLAS with one thread, as the benchmarks do (docs/benchmarks.md): the suite's matrices are
  small, and with two BLAS threads on a machine whose other core is busy (a benchmark, a second
  job) every dense call spins against the other work. Measured on this 2-core machine: CVXPY's
  PSD check of the sparse form's P (an ``eigh`` per step) became many times slower under
  load with two threads, which alone stretched a closed-loop test by minutes. The variables are
  set before numpy loads (subprocesses inherit them); ``threadpoolctl`` covers a numpy loaded
  earlier. Tests that check the harness's own thread setting strip them from their subprocess.
"""

import os
import pathlib
import sys

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

_ROOT = str(pathlib.Path(__file__).resolve().parent.parent)
if _ROOT not in sys.path:
    sys.path.insert(0, _ROOT)

if "numpy" in sys.modules:  # loaded before this file (a plugin): limit the running pools instead
    import threadpoolctl

    threadpoolctl.threadpool_limits(1)
