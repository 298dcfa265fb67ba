"""Generic solver settings as functions of :class:`SolverSettings`, shared by the keyword tables.

The qpsolvers and cvxpy backends map the generic tolerances to each solver's own keyword names in
one table each (qpbenchmark's ``solver_settings`` idea); the values come from these functions.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from mpcarm.solvers.base import SolverSettings

Value = Callable[[SolverSettings], Any]
"""A setting's value as a function of the generic settings."""


def eps_abs(s: SolverSettings) -> float:
    """Absolute tolerance."""
    return s.eps_abs


def eps_rel(s: SolverSettings) -> float:
    """Relative tolerance."""
    return s.eps_rel


def max_iter(s: SolverSettings) -> int:
    """Iteration limit."""
    return int(s.max_iter)


def time_limit(s: SolverSettings) -> float | None:
    """Time limit (s)."""
    return s.time_limit


def highs_regularization(s: SolverSettings) -> float:
    """HiGHS' Hessian regularisation, kept below the requested accuracy.

    HiGHS regularises by ``qp_regularization_value`` (default 1e-7), which moves the solution
    by about as much.
    """
    return min(1e-7, s.eps_abs)
