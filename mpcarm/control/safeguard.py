"""What the controller does with a solver's answer: accept it, or fall back.

:func:`check` is the acceptance test of a solution (status, finiteness, time budget, KKT
residuals) and returns a :class:`Rejection` record, or None when the solution may be used. A
backend that keeps to the time budget itself (a deadline) is not rejected for its time: its
early-stopped best iterate (``solved_inaccurate``) is used like any other accepted solution.
:func:`fallback` is the documented fallback order: the previous plan shifted by one step while one
is left, then the unconstrained square-root solution with its first torque clipped to the limits.
Strict mode maps a rejection's :class:`Kind` to an exception (:func:`raise_for`).
"""

from __future__ import annotations

import enum
import time
from dataclasses import dataclass

import numpy as np

from mpcarm.exceptions import InfeasibleError, SolverError
from mpcarm.qp import _kernel
from mpcarm.qp.qp import QP
from mpcarm.solvers.base import Backend, Solution

FALLBACK_SHIFTED = "fallback_shifted"
FALLBACK_CLIPPED = "fallback_clipped"

KKT_TOLERANCE = 1e-3
"""Acceptance tolerance of the KKT check, relative: primal ``<= 1e-3 (1 + max |u|)``, dual
``<= 1e-3 (1 + max |q|)`` (inf-norms, the QP's scaled units)."""


class Kind(enum.StrEnum):
    """Why a solve was not used."""

    EXCEPTION = "exception"
    STATUS = "status"
    NON_FINITE = "non_finite"
    TIME_BUDGET = "time_budget"
    KKT = "kkt"
    DEADLINE = "deadline"
    """A deadline stopped the solve and the fallback's plan is better than its best feasible iterate."""


@dataclass(frozen=True)
class Rejection:
    """A solve the controller did not use: its kind, the solver's status and the detail text."""

    kind: Kind
    detail: str
    """One line for logs and ``StepResult.fallback_reason``."""
    solver_status: str = ""


def check(qp: QP, sol: Solution, solve_wall: float, time_budget: float | None, check_kkt: bool,
          deadline: bool = False) -> Rejection | None:
    """Why a solution of ``qp`` cannot be used, or None when it can.

    Parameters
    ----------
    qp : QP
    sol : Solution
    solve_wall : float
        Seconds the solve took.
    time_budget : float or None
        Seconds a solve may take.
    check_kkt : bool
        Verify the primal (and, with multipliers, the dual) residual within :data:`KKT_TOLERANCE`.
    deadline : bool
        The backend kept to ``time_budget`` itself (:meth:`mpcarm.solvers.base.Backend.set_deadline`: it
        stops and returns its best feasible iterate, overrunning by at most its last iteration): the
        solve is not rejected for its time. Its other tests apply (a deadline stop has no multipliers,
        so the KKT check is the primal one).
    """
    if not sol.status.ok:
        detail = f"status {sol.status.value}" + (f" ({sol.deadline})" if sol.deadline else "")
        return Rejection(Kind.STATUS, detail, sol.status.value)
    if not sol.is_finite() or sol.x.shape != (qp.n,):
        return Rejection(Kind.NON_FINITE, "non-finite or malformed solution", sol.status.value)
    if time_budget is not None and not deadline and solve_wall > time_budget:
        return Rejection(Kind.TIME_BUDGET, f"time budget: {solve_wall * 1e3:.3f} ms > {time_budget * 1e3:.3f} ms",
                         sol.status.value)
    if check_kkt:
        primal, u_scale, dual, q_scale, with_dual = kkt_residuals(qp, sol)
        if not primal <= KKT_TOLERANCE * u_scale:
            return Rejection(Kind.KKT, f"KKT check: primal residual {primal:.3g}", sol.status.value)
        if with_dual and not dual <= KKT_TOLERANCE * q_scale:
            return Rejection(Kind.KKT, f"KKT check: dual residual {dual:.3g}", sol.status.value)
    return None


def timed_solve(backend: Backend, qp: QP, budget: float | None, check_kkt: bool) -> tuple[Solution, Rejection | None]:
    """Solve the set-up backend on ``qp`` within ``budget`` (s) and :func:`check` its answer.

    The backend's deadline (where it has one) is the budget; the acceptance check measures the
    solve's own wall time. Solver exceptions propagate (the callers turn them into
    :func:`exception_rejection`).
    """
    deadline = backend.supports_deadline
    if deadline:
        backend.set_deadline(budget)
    ts = time.perf_counter()
    sol = backend.solve()
    wall = time.perf_counter() - ts
    return sol, check(qp, sol, wall, budget, check_kkt, deadline=deadline)


def kkt_residuals(qp: QP, sol: Solution) -> tuple[float, float, float, float, bool]:
    """``(primal, 1 + max |u|, dual, 1 + max |q|, with_dual)`` of a solution, in one compiled pass.

    BLAS products on the QP's dense mirrors when it has them (A'y over the rows with nonzero
    multipliers only); the dual residual is 0 when the solution carries no multipliers.
    """
    with_dual = sol.y is not None and sol.y.shape == (qp.m,) and bool(np.all(np.isfinite(sol.y)))
    y = sol.y if with_dual else np.zeros(qp.m)
    x = np.asarray(sol.x, dtype=float)
    if qp.A_dense is not None and qp.P_dense is not None:
        if with_dual:
            active = np.flatnonzero(y)
            r = qp.P_dense @ x + qp.q + qp.A_dense[active].T @ y[active]
        else:
            r = np.zeros(qp.n)
        primal, u_scale, dual, q_scale = _kernel.kkt_reduce(qp.A_dense @ x, qp.l, qp.u, r, qp.q)
    else:
        P, A = qp.P, qp.A
        primal, u_scale, dual, q_scale = _kernel.kkt_check(
            P.indptr, P.indices, P.data, qp.q, A.indptr, A.indices, A.data, qp.l, qp.u,
            x, np.asarray(y, dtype=float), with_dual)
    return primal, u_scale, dual, q_scale, with_dual


def exception_rejection(exc: BaseException) -> Rejection:
    """The record of a solve that raised."""
    return Rejection(Kind.EXCEPTION, f"exception: {type(exc).__name__}: {exc}", "exception")


def raise_for(rejection: Rejection, solver: str, step: int) -> None:
    """Strict mode: the exception of a rejection (:class:`InfeasibleError` for an infeasible QP)."""
    status = rejection.solver_status if rejection.kind is Kind.STATUS else rejection.kind.value
    if status in ("primal_infeasible", "dual_infeasible"):
        raise InfeasibleError(solver, status, rejection.detail + "; soften or widen the limits", step=step)
    raise SolverError(solver, status, rejection.detail, step=step)


def shifted_plan(plan: np.ndarray | None, horizon: int) -> tuple[np.ndarray, np.ndarray] | None:
    """The last good plan shifted by one step, padded with its last move: ``(U (N nj,), what is left)``.

    None when no plan, or only its last move, is left.
    """
    if plan is None or len(plan) <= 1:
        return None
    rest = plan[1:]
    U = np.concatenate([rest, np.repeat(rest[-1:], horizon - len(rest), axis=0)])
    return U.ravel(), rest


def clip_first_move(U: np.ndarray, M: np.ndarray, g: np.ndarray, tau_max: np.ndarray) -> np.ndarray:
    """U (N, nj) with its first move changed so that its torque ``M u + g`` is clipped to ``+-tau_max``."""
    U = U.copy()
    tau = np.clip(U[0] @ M.T + g, -tau_max, tau_max)
    U[0] = np.linalg.solve(M, tau - g)
    return U
