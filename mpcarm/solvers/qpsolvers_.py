"""Every solver qpsolvers finds installed, behind the backend interface (``"qpsolvers:<name>"``).

`qpsolvers <https://qpsolvers.github.io/qpsolvers/>`_ solves

    minimise  x'Px/2 + q'x   subject to   G x <= h,   A x = b

through one function, :func:`qpsolvers.solve_problem`, that builds a **new solver object at
every call**. A qpsolvers backend is therefore stateless: ``setup`` and ``update`` only store
the QP in qpsolvers' form, and every ``solve`` pays the solver's full set-up (factorisations,
data copies). That is the price of reaching a dozen solvers through one API, and the reason the
real-time loop talks to OSQP, Clarabel and DAQP through their own APIs (``"osqp"``,
``"clarabel"``, ``"daqp"``), which keep the factorisation or the active set between steps.

Conversion of ``l <= A z <= u`` (done once per ``setup``/``update``):

* equality rows (``l == u``) -> ``A_eq z = b`` with ``b = u``;
* finite upper sides -> ``A_i z <= u_i`` (rows of G);
* finite lower sides -> ``-A_i z <= -l_i`` (rows of G);
* an infinite side gives no row.

qpsolvers' Lagrangian is ``x'Px/2 + q'x + z'(Gx - h) + y'(Ax - b)`` with ``z >= 0``, so
``P x + q + G'z + A'y = 0``; OSQP's is ``P x + q + A'y = 0`` with ``y > 0`` at an upper
bound. Back in our row order: ``y_row = z_upper - z_lower`` for a row split in two and
``y_row = y_eq`` for an equality.

Matrices are dense (NumPy) for the solvers qpsolvers lists as dense only (daqp, quadprog, ...),
CSC for the sparse ones (osqp, clarabel, highs, scs, ...); for solvers that take both (proxqp,
piqp), the format follows the QP's formulation: dense for the condensed one, CSC for the sparse
one (qpsolvers then picks the solver's matching dense or sparse back end).

Generic settings are mapped to each solver's own keywords by the table :data:`TOLERANCE_KEYWORDS`.
"""

from __future__ import annotations

import re
import time
import warnings
from collections.abc import Callable
from typing import Any

import numpy as np
import qpsolvers
import scipy.sparse as sp

from mpcarm.qp.qp import QP
from mpcarm.solvers._settings import Value as _Value
from mpcarm.solvers._settings import eps_abs as _eps_abs
from mpcarm.solvers._settings import eps_rel as _eps_rel
from mpcarm.solvers._settings import highs_regularization as _highs_regularization
from mpcarm.solvers._settings import max_iter as _max_iter
from mpcarm.solvers._settings import osqp_delta as _osqp_delta
from mpcarm.solvers._settings import osqp_polish_refine_iter as _osqp_polish_refine_iter
from mpcarm.solvers._settings import osqp_sigma as _osqp_sigma
from mpcarm.solvers._settings import time_limit as _time_limit
from mpcarm.solvers.base import HIGHS_ON_SPARSE, OSQP_ON_CONDENSED, Backend, Solution, SolverSettings, Status

# Solvers of qpsolvers.available_solvers that we leave out, with the reason. Every solver
# qpsolvers ships at the time of writing solves a convex QP with linear equalities and
# inequalities, which is all our QPs need, so the list is empty. (Solvers that only take a
# positive definite P, such as quadprog, are kept: the condensed formulation's Hessian is
# definite, and the sparse one's, singular in the predicted velocities, is augmented for them:
# DEFINITE_ONLY.)
EXCLUDED: dict[str, str] = {}



TOLERANCE_KEYWORDS: dict[str, dict[str, _Value]] = {
    # solver: {solver keyword: value from the generic settings}
    # After qpbenchmark's solver_settings.py (set_eps_abs, set_eps_rel, set_time_limit) plus the
    # iteration limits; the keywords are those of each solver's page in qpsolvers' docs.
    "clarabel": {"tol_feas": _eps_abs, "tol_gap_abs": _eps_abs, "tol_gap_rel": _eps_rel,
                 "max_iter": _max_iter, "time_limit": _time_limit},
    "cvxopt": {"feastol": _eps_abs, "maxiters": _max_iter},
    "daqp": {"primal_tol": _eps_abs, "dual_tol": _eps_abs, "iter_limit": _max_iter, "time_limit": _time_limit},
    "ecos": {"feastol": _eps_abs, "max_iters": _max_iter},
    "gurobi": {"FeasibilityTol": _eps_abs, "OptimalityTol": _eps_abs, "TimeLimit": _time_limit},
    "highs": {"primal_feasibility_tolerance": _eps_abs, "dual_feasibility_tolerance": _eps_abs,
              "qp_regularization_value": _highs_regularization, "qp_iteration_limit": _max_iter,
              "time_limit": _time_limit},
    "hpipm": {"tol_stat": _eps_abs, "tol_eq": _eps_abs, "tol_ineq": _eps_abs, "tol_dual_gap": _eps_abs,
              "iter_max": _max_iter},
    "osqp": {"eps_abs": _eps_abs, "eps_rel": _eps_rel, "max_iter": _max_iter, "time_limit": _time_limit,
             "sigma": _osqp_sigma, "delta": _osqp_delta, "polish_refine_iter": _osqp_polish_refine_iter},
    "piqp": {"eps_abs": _eps_abs, "eps_rel": _eps_rel, "eps_duality_gap_abs": _eps_abs,
             "eps_duality_gap_rel": _eps_rel, "max_iter": _max_iter},
    "proxqp": {"eps_abs": _eps_abs, "eps_rel": _eps_rel, "eps_duality_gap_abs": _eps_abs,
               "eps_duality_gap_rel": _eps_rel, "max_iter": _max_iter},
    "qpalm": {"eps_abs": _eps_abs, "eps_rel": _eps_rel, "max_iter": _max_iter, "time_limit": _time_limit},
    "qpoases": {"time_limit": _time_limit},
    "scs": {"eps_abs": _eps_abs, "eps_rel": _eps_rel, "max_iters": _max_iter, "time_limit_secs": _time_limit},
    # quadprog (dual active set, exact up to round-off) has no tolerance or limit keyword.
    "quadprog": {},
}
"""Generic settings -> each solver's keyword arguments of :func:`qpsolvers.solve_problem`.

======== ============================ ================ ================== =================
solver   eps_abs                      eps_rel          max_iter           time_limit
======== ============================ ================ ================== =================
clarabel tol_feas, tol_gap_abs        tol_gap_rel      max_iter           time_limit
cvxopt   feastol                      --               maxiters           --
daqp     primal_tol, dual_tol         --               iter_limit         time_limit
ecos     feastol                      --               max_iters          --
gurobi   FeasibilityTol,              --               --                 TimeLimit
         OptimalityTol
highs    primal_feasibility_tolerance, --              qp_iteration_limit time_limit
         dual_feasibility_tolerance,
         qp_regularization_value
         (= min(1e-7, eps_abs))
hpipm    tol_stat, tol_eq, tol_ineq,  --               iter_max           --
         tol_dual_gap
osqp     eps_abs                      eps_rel          max_iter           time_limit
         (below 1e-7 also sigma, delta, polish_refine_iter: OSQP's high-accuracy mode)
piqp     eps_abs, eps_duality_gap_abs eps_rel,         max_iter           --
                                      eps_duality_gap_rel
proxqp   eps_abs, eps_duality_gap_abs eps_rel,         max_iter           --
                                      eps_duality_gap_rel
qpalm    eps_abs                      eps_rel          max_iter           time_limit
qpoases  --                           --               --                 time_limit
scs      eps_abs                      eps_rel          max_iters          time_limit_secs
quadprog --                           --               --                 --
======== ============================ ================ ================== =================

A generic setting a solver has no keyword for is not passed (``--``); a solver missing from
the table gets no keyword at all. A ``time_limit`` of ``None`` is not passed. Then come the
fixed :data:`SOLVER_DEFAULTS`, and last ``SolverSettings.options``, passed through unchanged,
which override both.
"""

SOLVER_DEFAULTS: dict[str, dict[str, Any]] = {
    # ProxQP: without check_duality_gap the eps_duality_gap_* keywords above are not used, and
    # the slacks' L1 penalty (large) then turns a 1e-9 violation of s >= 0 into an objective
    # error of 1e-5. Its infeasibility test (eps_primal_inf, not reachable through qpsolvers)
    # wrongly declares some of our feasible QPs infeasible; primal_infeasibility_solving makes
    # it solve the closest feasible problem instead, which is the QP itself when it is
    # feasible (checked in :meth:`QpsolversBackend.solve`).
    "proxqp": {"check_duality_gap": True, "primal_infeasibility_solving": True},
    # OSQP (>= 1.0 names): polish the ADMM solution on its active set, as the "osqp" backend
    # does; this recovers the exact solution from a moderately accurate iterate.
    "osqp": {"polishing": True},
}
"""Fixed keywords per solver, needed for our QPs (see the comments in the source)."""

DENSE_PREFERRED = ("daqp", "quadprog", "proxqp", "highs")
"""Solvers whose preferred formulation is the condensed (dense) one.

The dense solvers, and HiGHS: its (active-set) QP solver is sparse, but on most of the sparse
formulation's QPs (13 of 15 captured ones) it stops with "Solve error" (HiGHS 1.16: its QP
solver ends with the model's equality rows violated by up to 3e-5, which HiGHS' own optimality
check then rejects), while it solves the condensed formulation exactly.
"""

DEFINITE_ONLY = ("quadprog",)
"""Solvers that need a Hessian definite on the whole space, not only on the feasible set.

quadprog (Goldfarb-Idnani) factors P and stops on a singular one. The sparse formulation's P is
singular in the predicted velocities, so for these solvers the backend hands qpsolvers
``P + rho A_eq' A_eq`` and ``q - rho A_eq' b`` instead
(:data:`AUGMENT_RHO`): the added term ``rho |A_eq z - b|^2`` is zero on the feasible set, so the
optimum, the objective there and the multipliers are those of the QP; and ``P + rho A_eq'A_eq``
is definite whenever P is definite on the null space of ``A_eq`` (here: the velocities are
fixed by the inputs through the model rows). A QP without equality rows is passed unchanged.
(HiGHS 1.16, which also stops with "Solve error" on the sparse form, fails on most of the fast
move's sparse QPs even so, and is not augmented: use it on the condensed form.)
"""

AUGMENT_RHO = 1.0
"""rho of :data:`DEFINITE_ONLY` (the QP's objective is scaled to a Hessian of order one)."""

WARM_STARTED = ("osqp", "proxqp", "daqp")
"""Solvers whose qpsolvers interface uses ``initvals``.

osqp (``solver.warm_start(x=...)``), proxqp (``x=``) and daqp (``primal_start=``; qpsolvers'
docstring says it is ignored, but 4.13 passes it and DAQP needs fewer iterations). The others
ignore it (clarabel, piqp, quadprog; scs, whose data gets ``x`` but which reads it only with
``warm_start=True`` and ``y``, ``s`` as well: no effect measured) or warn at every call (highs);
they are not given it.
"""

# Normalised fragments of the solvers' status strings (in extras) -> our status, checked in
# order: the infeasibility ones first (SCS' "infeasible_inaccurate", Clarabel's
# "AlmostPrimalInfeasible"), "dualinfeasible" before "infeasible".
_STATUS_PATTERNS: tuple[tuple[str, Status], ...] = (
    ("dualinfeasible", Status.DUAL_INFEASIBLE),
    ("unbounded", Status.DUAL_INFEASIBLE),
    ("primalinfeasible", Status.PRIMAL_INFEASIBLE),
    ("infeasible", Status.PRIMAL_INFEASIBLE),
    ("inaccurate", Status.SOLVED_INACCURATE),
    ("almostsolved", Status.SOLVED_INACCURATE),
    ("maxiter", Status.MAX_ITER),
    ("maximumiterations", Status.MAX_ITER),
    ("iterlimit", Status.MAX_ITER),
    ("maxtime", Status.TIME_LIMIT),
    ("timelimit", Status.TIME_LIMIT),
    ("numeric", Status.NUMERICAL_ERROR),
    ("nonconvex", Status.NUMERICAL_ERROR),
    ("noncvx", Status.NUMERICAL_ERROR),
)


def installed() -> list[str]:
    """Names of the qpsolvers solvers that are installed and usable for our QPs (sorted)."""
    return sorted(s for s in qpsolvers.available_solvers if s not in EXCLUDED)


def make(sub: str | None, settings: SolverSettings | None = None) -> QpsolversBackend:
    """The backend ``"qpsolvers:<sub>"``.

    Parameters
    ----------
    sub : str
        A name of :func:`installed`.
    settings : SolverSettings, optional
    """
    if not sub:
        raise ValueError("the qpsolvers family needs a solver name, e.g. 'qpsolvers:daqp'")
    return QpsolversBackend(sub, settings)


def solver_keywords(sub: str, settings: SolverSettings) -> dict[str, Any]:
    """Keyword arguments of ``solve_problem`` for the solver ``sub`` (see :data:`TOLERANCE_KEYWORDS`)."""
    kwargs: dict[str, Any] = {}
    for key, value in TOLERANCE_KEYWORDS.get(sub, {}).items():
        v = value(settings)
        if v is not None:
            kwargs[key] = v
    kwargs.update(SOLVER_DEFAULTS.get(sub, {}))
    kwargs.update(settings.options)
    return kwargs


def _extras_status(extras: Any) -> str:
    """The solver's status as a normalised string, from qpsolvers' ``solution.extras``."""
    if not isinstance(extras, dict):
        return ""
    status: Any = None
    if "status" in extras:  # clarabel, scs
        status = extras["status"]
    elif "info" in extras:  # osqp, piqp, proxqp
        status = getattr(extras["info"], "status", None)
    if status is None:
        return ""
    return re.sub(r"[^a-z]", "", str(getattr(status, "name", status)).lower())


def _iterations(extras: Any) -> int | None:
    if not isinstance(extras, dict):
        return None
    for value in (extras.get("iterations"), extras.get("iter"), getattr(extras.get("info"), "iter", None)):
        if value is None:
            continue
        try:
            return int(np.ravel(value)[0])  # quadprog gives (iterations, constraints dropped)
        except (TypeError, ValueError, IndexError):
            continue
    return None


class QpsolversBackend(Backend):
    """One solver of qpsolvers (stateless: a new solver object at every ``solve``).

    Parameters
    ----------
    sub : str
        The qpsolvers solver name, e.g. ``"daqp"``.
    settings : SolverSettings, optional
        Mapped through :data:`TOLERANCE_KEYWORDS`; ``options`` are passed to the solver.

    Notes
    -----
    ``setup`` and ``update`` convert the QP to qpsolvers' ``(P, q, G, h, A, b)`` once per call;
    ``solve`` calls :func:`qpsolvers.solve_problem`, which sets the solver up from scratch.
    Use the ``"osqp"`` or ``"clarabel"`` backends for a loop that updates one solver in place.
    """

    preferred_formulation = "condensed"

    def __init__(self, sub: str, settings: SolverSettings | None = None) -> None:
        super().__init__(settings)
        self.sub = sub
        self.name = f"qpsolvers:{sub}"
        self.preferred_formulation = "condensed" if sub in DENSE_PREFERRED else "sparse"
        self.supports_warm_start = sub in WARM_STARTED
        poor = {"osqp": {"condensed": OSQP_ON_CONDENSED}, "highs": {"sparse": HIGHS_ON_SPARSE}}
        self.poor_formulations = poor.get(sub, {})
        self.problem: qpsolvers.Problem | None = None
        self._initvals: np.ndarray | None = None
        self._setup_time = 0.0

    def _dense(self, qp: QP) -> bool:
        if self.sub not in qpsolvers.sparse_solvers:
            return True
        if self.sub not in qpsolvers.dense_solvers:
            return False
        return qp.formulation == "condensed"

    def setup(self, qp: QP) -> None:
        """Store the QP and convert it to qpsolvers' form."""
        t0 = time.perf_counter()
        self.qp = qp
        self._eq, self._up, self._lo, _ = qp.row_split()
        A = sp.csr_matrix(qp.A)
        G = sp.vstack([A[self._up], -A[self._lo]], format="csc")
        h = np.concatenate([qp.u[self._up], -qp.l[self._lo]])
        Aeq = sp.csc_matrix(A[self._eq])
        b = qp.u[self._eq].copy()
        P = sp.csc_matrix(qp.P_full())
        q = np.asarray(qp.q, dtype=float).copy()
        if self.sub in DEFINITE_ONLY and Aeq.shape[0]:  # rho |A_eq z - b|^2: zero where feasible
            P = sp.csc_matrix(P + AUGMENT_RHO * (Aeq.T @ Aeq))
            q -= AUGMENT_RHO * (Aeq.T @ b)
        dense = self._dense(qp)
        conv: Callable[[sp.spmatrix], Any] = (lambda M: M.toarray()) if dense else sp.csc_matrix
        self.problem = qpsolvers.Problem(
            conv(P), q,
            conv(G) if G.shape[0] else None, h if G.shape[0] else None,
            conv(Aeq) if Aeq.shape[0] else None, b if Aeq.shape[0] else None,
        )
        self._setup_time = time.perf_counter() - t0

    def update(self, qp: QP) -> None:
        """Store the new QP (the conversion is redone: qpsolvers keeps no solver between calls)."""
        self.setup(qp)

    def warm_start(self, x: np.ndarray | None, y: np.ndarray | None = None) -> None:
        """Use x as ``initvals`` of the next solve (solvers of :data:`WARM_STARTED` only)."""
        self._initvals = None if x is None else np.asarray(x, dtype=float).copy()

    def solve(self) -> Solution:
        """Solve the stored QP with :func:`qpsolvers.solve_problem`."""
        if self.problem is None or self.qp is None:
            raise RuntimeError(f"{self.name}: solve() before setup()")
        qp = self.qp
        kwargs = solver_keywords(self.sub, self.settings)
        initvals = self._initvals if self.supports_warm_start else None
        self._initvals = None
        t0 = time.perf_counter()
        try:
            with warnings.catch_warnings():
                if not self.settings.verbose:
                    warnings.simplefilter("ignore")  # qpsolvers warns on every non-solved status
                res = qpsolvers.solve_problem(self.problem, self.sub, initvals=initvals,
                                              verbose=self.settings.verbose, **kwargs)
        except Exception as exc:  # noqa: BLE001 - a solver failure is a status, not a crash
            return Solution(status=Status.ERROR, setup_time=self._setup_time,
                            solve_time=time.perf_counter() - t0, raw=exc)
        solve_time = time.perf_counter() - t0
        x = None if res.x is None else np.asarray(res.x, dtype=float)
        finite = x is not None and x.shape == (qp.n,) and bool(np.all(np.isfinite(x)))
        status = self._status(res, x, finite)
        if not finite:
            x = None
        y = self._multipliers(res) if finite else None
        obj = None if x is None else float(0.5 * x @ qp.hess_dot(x) + qp.q @ x)
        return Solution(status=status, x=x, y=y, obj=obj, iterations=_iterations(res.extras),
                        setup_time=self._setup_time, solve_time=solve_time, raw=res)

    def _status(self, res: qpsolvers.Solution, x: np.ndarray | None, finite: bool) -> Status:
        """Our status from ``res.found`` and, where the solver gives one, its status in extras."""
        text = _extras_status(res.extras)
        if res.found and finite:
            return Status.SOLVED_INACCURATE if "inaccurate" in text else Status.SOLVED
        if "closestprimalfeasible" in text:
            # ProxQP with primal_infeasibility_solving: the solution of the closest feasible
            # problem, which is ours if (and only if) it satisfies our constraints.
            return Status.SOLVED_INACCURATE if finite and self._feasible(x) else Status.PRIMAL_INFEASIBLE
        for pattern, status in _STATUS_PATTERNS:
            if pattern in text:
                return Status.ERROR if status.ok and not finite else status
        return Status.ERROR

    def _feasible(self, x: np.ndarray | None) -> bool:
        """Whether x satisfies ``l <= A x <= u`` to the requested accuracy (relative to the bounds)."""
        qp = self.qp
        if x is None or qp is None:
            return False
        Ax = qp.A @ x
        bounds = np.concatenate([qp.l[np.isfinite(qp.l)], qp.u[np.isfinite(qp.u)]])
        tol = max(10.0 * self.settings.eps_abs, 1e-7) * max(1.0, float(np.max(np.abs(bounds), initial=0.0)))
        violation = np.max(np.maximum(qp.l - Ax, 0.0) + np.maximum(Ax - qp.u, 0.0), initial=0.0)
        return bool(violation <= tol)

    def _multipliers(self, res: qpsolvers.Solution) -> np.ndarray | None:
        """The multipliers (y, z) of qpsolvers back in our row order, in OSQP's convention."""
        qp = self.qp
        n_up, n_lo, n_eq = len(self._up), len(self._lo), len(self._eq)
        z = np.zeros(0) if res.z is None else np.asarray(res.z, dtype=float).ravel()
        y_eq = np.zeros(0) if res.y is None else np.asarray(res.y, dtype=float).ravel()
        if z.shape != (n_up + n_lo,) or y_eq.shape != (n_eq,):
            return None
        y = np.zeros(qp.m)
        y[self._up] += z[:n_up]
        y[self._lo] -= z[n_up:]
        y[self._eq] += y_eq
        return y
