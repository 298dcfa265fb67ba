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

What this module knows about each solver (its preferred formulation, the formulations it fails
on, its tolerances and the map from :class:`SolverSettings` to its keywords through qpsolvers)
is in the solver's profile, route ``"qpsolvers"`` (:mod:`mpcarm.solvers.profiles`); a solver
without a profile gets the sparse formulation and no keyword.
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
from mpcarm.solvers import profiles
from mpcarm.solvers.base import Backend, Solution, SolverSettings, Status

# Solvers of qpsolvers.available_solvers that we leave out, with the reason. Every solver
# qpsolvers ships at the time of writing solves a convex QP with linear equalities and
# inequalities, which is all our QPs need, so the list is empty. (Solvers that only take a
# positive definite P, such as quadprog, are kept: the condensed formulation's Hessian is
# definite, and the sparse one's, singular in the predicted velocities, is augmented for them:
# DEFINITE_ONLY.)
EXCLUDED: dict[str, str] = {}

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
    """Keyword arguments of ``solve_problem`` for the solver ``sub``: its profile's qpsolvers map, then ``options``."""
    return profiles.keywords(f"qpsolvers:{sub}", settings)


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
        Mapped by the solver's profile (:mod:`mpcarm.solvers.profiles`); ``options`` are passed to the solver.

    Notes
    -----
    ``setup`` and ``update`` convert the QP to qpsolvers' ``(P, q, G, h, A, b)`` once per call;
    ``solve`` calls :func:`qpsolvers.solve_problem`, which sets the solver up from scratch.
    Use the ``"osqp"`` or ``"clarabel"`` backends for a loop that updates one solver in place.
    """

    def __init__(self, sub: str, settings: SolverSettings | None = None) -> None:
        super().__init__(settings)
        self.sub = sub
        self.name = f"qpsolvers:{sub}"
        self.preferred_formulation = profiles.preferred_formulation(self.name)
        self.poor_formulations = profiles.poor_formulations(self.name)
        self.supports_warm_start = sub in WARM_STARTED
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
