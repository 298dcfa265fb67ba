"""Closed-loop runs shared by the tests: each (problem, run options) is simulated once per test process.

``make test`` runs the suite on every core (pytest-xdist, ``--dist loadfile``): each worker process
runs whole test files and has its own cache here, so the runs a file shares are made once, and a
run shared by two files on two workers is made once by each.

The expensive part of the suite is closed loops of the shipped problems. Several test files ask
for the same run (the fast move with daqp, with riccati, ...); :func:`run` simulates it the first
time and hands every later caller the same :class:`~mpcarm.simulation.SimulationResult`, whose
arrays are made read-only so that no test can change what another one reads.

Also here, the rule for the every-backend closed loops: :func:`closed_loop_backends`.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np

from mpcarm.simulation import SimulationResult, simulate
from mpcarm.solvers import available

_RUNS: dict[tuple, SimulationResult] = {}


def run(key: str, make_problem: Callable[[], Any], solver: str, **options: Any) -> SimulationResult:
    """``simulate(make_problem(), solver=solver, **options)``, once per ``(key, solver, options)`` and session.

    ``key`` names the problem with its overrides (e.g. ``"limits_fast_move/limits"``): the same key
    must always mean the same problem. ``options`` are :func:`~mpcarm.simulation.simulate`'s keyword
    arguments; a ``reference`` among them is not part of the cache key (it must be the problem's own
    reference, or a fixed part of it, which the key then names).
    """
    cache_key = (key, solver) + tuple(sorted((k, repr(v)) for k, v in options.items() if k != "reference"))
    if cache_key not in _RUNS:
        r = simulate(make_problem(), solver=solver, **options)
        for v in vars(r).values():
            if isinstance(v, np.ndarray):
                v.flags.writeable = False
        _RUNS[cache_key] = r
    return _RUNS[cache_key]


def closed_loop_backends() -> list[str]:
    """The constrained backends a closed loop of every backend runs: one route per solver.

    Every constrained backend but the routes that solve the same QPs with the same solver as a
    native backend or another route already in the list: ``cvxpy:<SOLVER>`` (CVXPY's default route
    ``"cvxpy"`` stays, so the CVXPY layer runs a closed loop), and ``qpsolvers:osqp``,
    ``qpsolvers:clarabel``, ``qpsolvers:daqp`` (native backends of the same solvers). Those routes
    are checked on captured QPs of the same runs instead (``tests/test_constrained.py`` and
    ``tests/test_backends_family.py``: agreement with the other backends and the KKT conditions),
    which is what a closed loop adds nothing to: a route that gives the same plans gives the same run.
    """
    native = {"osqp", "clarabel", "daqp"}
    return [b for b in available() if b not in ("qr", "lqr") and not b.startswith("cvxpy:")
            and not (b.startswith("qpsolvers:") and b.split(":", 1)[1] in native)]
