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


def _osqp_high_accuracy(s: SolverSettings) -> bool:
    return max(s.eps_abs, s.eps_rel) < 1e-7


def osqp_sigma(s: SolverSettings) -> float | None:
    """OSQP's ``sigma`` in its high-accuracy mode (tolerances below 1e-7), else its default.

    With the defaults (``sigma = 1e-6``, ``delta = 1e-6``) polishing solves a regularised KKT
    system and recovers the solution to about 1e-6 only; smaller regularisations and more
    refinement steps let polishing return the exact solution once ADMM has found the active set.
    """
    return 1e-9 if _osqp_high_accuracy(s) else None


def osqp_delta(s: SolverSettings) -> float | None:
    """OSQP's polishing regularisation ``delta`` in its high-accuracy mode (see :func:`osqp_sigma`)."""
    return 1e-10 if _osqp_high_accuracy(s) else None


def osqp_polish_refine_iter(s: SolverSettings) -> int | None:
    """OSQP's ``polish_refine_iter`` in its high-accuracy mode (see :func:`osqp_sigma`)."""
    return 30 if _osqp_high_accuracy(s) else None
