"""The QP as a DPP-parametrised CVXPY problem (``"cvxpy"``, ``"cvxpy:<SOLVER>"``).

The problem is built **once**, in ``setup``, from the QP's dimensions, the patterns of A and P
and the set of its finite bounds; every later QP with the same structure only assigns the
parameters' values, so CVXPY compiles the problem once (DPP: the map from parameters to solver
data is cached) and a step costs the re-evaluation of that map plus the solver call.

The objective is ``0.5 quad_form(z, P) + q'z`` with P a positive semidefinite parameter
(``cp.Parameter(PSD=True)``; since CVXPY 1.9 that is DPP for solvers that take a quadratic
objective, so the solver receives P itself), or ``0.5 p'(z**2) + q'z`` with a non-negative vector
``p`` when P is diagonal. (The first form of this backend, ``0.5 ||L' z||^2`` with ``P = L L'`` by an
eigendecomposition, was DPP in older CVXPY too, but CVXPY turns it into extra variables
``t = L' z`` and equality rows, which made the condensed QPs harder: cvxpy:HIGHS fell back on
many of the fast move's steps that way and on none with ``quad_form``; docs/results/.)

    minimise   0.5 z' P z + q'z
    subject to A_up z <= u_up,   A_lo z >= l_lo,   A_eq z == b,

with ``A_up``, ``A_lo``, ``A_eq`` (rows of A with a finite upper side, a finite lower side,
``l == u``) **sparse parameters** with the QP's fixed pattern (``cp.Parameter(shape,
sparsity=...)``, explicit zeros kept), so CVXPY's parameter-to-data map grows with the stored
entries, not with m n. P is a dense PSD parameter, or, when it is diagonal (the sparse
formulation), a non-negative vector ``p`` with the objective ``0.5 p'(z**2) + q'z``. Both
formulations are therefore cheap to pass through CVXPY; a change of pattern or of the set of
finite bounds rebuilds the problem.

``"cvxpy"`` lets CVXPY choose the solver (its default for a QP); ``"cvxpy:<SOLVER>"`` names one
of :func:`installed`. What this module knows about each solver (the formulation
``formulation="auto"`` gives it, the formulations it fails on, its tolerances and the map from
:class:`SolverSettings` to the keywords of ``problem.solve``) is in the solver's profile, route
``"cvxpy"`` (:mod:`mpcarm.solvers.profiles`); for ``"cvxpy"``, that of the solver CVXPY picks. A
solver without a profile gets the sparse formulation and no keyword.
"""

from __future__ import annotations

import time
import warnings
from typing import Any

import cvxpy as cp
import numpy as np
import scipy.sparse as sp

from mpcarm.qp.qp import QP
from mpcarm.solvers import profiles
from mpcarm.solvers.base import Backend, Solution, SolverSettings, Status

_STATUS = {
    cp.OPTIMAL: Status.SOLVED,
    cp.OPTIMAL_INACCURATE: Status.SOLVED_INACCURATE,
    cp.INFEASIBLE: Status.PRIMAL_INFEASIBLE,
    cp.INFEASIBLE_INACCURATE: Status.PRIMAL_INFEASIBLE,
    cp.UNBOUNDED: Status.DUAL_INFEASIBLE,
    cp.UNBOUNDED_INACCURATE: Status.DUAL_INFEASIBLE,
    cp.USER_LIMIT: Status.MAX_ITER,  # an iteration or time limit: CVXPY does not say which
}


NO_WARM_START = ("PROXQP",)
"""CVXPY solvers never solved with ``warm_start=True``.

PROXQP: CVXPY 1.9.3's update of its cached ProxQP solver passes the inequality bounds as
``ub=``/``lb=`` (``proxqp_qpif.py``, ``VAR_MAP``), which proxsuite's ``update`` does not take:
a ``TypeError`` at every warm-started solve whose bounds changed (on the condensed form, many of
the fast move's steps fell back on it; docs/results/).
"""


def _qp_capable(name: str) -> bool:
    """Whether CVXPY can pass a QP to the solver ``name`` (QP interface, quadratic objective or SOC)."""
    from cvxpy.constraints import SOC
    from cvxpy.reductions.solvers import defines

    if name in defines.SOLVER_MAP_QP:
        return True
    solver = defines.SOLVER_MAP_CONIC.get(name)
    if solver is None:
        return False
    quad = getattr(solver, "supports_quad_obj", lambda: False)()
    return bool(quad or SOC in solver.SUPPORTED_CONSTRAINTS)


def installed() -> list[str]:
    """CVXPY's installed solvers that accept a QP (e.g. SCIPY, an LP/MILP interface, does not)."""
    return sorted(s for s in cp.installed_solvers() if _qp_capable(s))


def make(sub: str | None, settings: SolverSettings | None = None) -> CvxpyBackend:
    """The backend ``"cvxpy"`` (``sub=None``: CVXPY's choice) or ``"cvxpy:<sub>"``."""
    return CvxpyBackend(sub, settings)


def _default_solver(problem: cp.Problem) -> str | None:
    """The solver CVXPY picks for ``problem`` when none is named (None if it cannot be told).

    Uses CVXPY's own rule (``cvxpy.problems.problem_form.pick_default_solver``, CVXPY >= 1.8);
    on other versions the name is learnt from ``solver_stats`` after the first solve.
    """
    try:
        from cvxpy.problems.problem_form import ProblemForm, pick_default_solver

        solver = pick_default_solver(ProblemForm(problem))
        return None if solver is None else str(solver.name())
    except Exception:  # noqa: BLE001 - private API: any failure means "unknown"
        return None


def _structure(qp: QP, copy: bool = True) -> tuple[np.ndarray, ...]:
    """What the built problem depends on: the split of the rows by kind and the patterns of A and P.

    ``copy=False`` returns views of the QP's index arrays, to compare with a stored structure.
    """
    A, P = sp.csc_matrix(qp.A), sp.csc_matrix(qp.P)
    parts = (A.indptr, A.indices, P.indptr, P.indices)
    return (qp.row_split()[3], *(x.copy() if copy else x for x in parts), np.array(A.shape), np.array(P.shape))


def _same_structure(a: tuple[np.ndarray, ...], b: tuple[np.ndarray, ...]) -> bool:
    return all(np.array_equal(x, y) for x, y in zip(a, b, strict=True))


def _default_qp_solver() -> str | None:
    """The solver CVXPY picks for a small QP of the form this backend builds (None if unknown)."""
    z = cp.Variable(2)
    P = cp.Parameter((2, 2), PSD=True, value=np.eye(2))
    A = cp.Parameter((1, 2), sparsity=([0], [0]))
    A.value_sparse = sp.coo_array(([1.0], ([0], [0])), shape=(1, 2))
    return _default_solver(cp.Problem(cp.Minimize(cp.quad_form(z, P)), [A @ z <= 1.0]))


def solver_keywords(solver: str | None, settings: SolverSettings) -> dict[str, Any]:
    """Keywords of ``problem.solve`` for the CVXPY solver ``solver``: its profile's cvxpy map, then ``options``.

    ``None`` (a solver not known yet) gets ``options`` only.
    """
    if not solver:
        return dict(settings.options)
    return profiles.keywords(f"cvxpy:{solver}", settings)


class CvxpyBackend(Backend):
    """A DPP-parametrised CVXPY problem, built once per pattern (see the module docstring).

    Parameters
    ----------
    sub : str or None
        CVXPY solver name (``"CLARABEL"``, ``"OSQP"``, ...) or None for CVXPY's choice.
    settings : SolverSettings, optional

    Notes
    -----
    Timings of a :class:`Solution`: ``setup_time`` is the parameter assignment (plus the build,
    after ``setup``) and CVXPY's compilation of that solve (``problem.compilation_time``: the
    whole DPP compilation at the first solve, the parameter-to-data map afterwards);
    ``solve_time`` is the solver's own time from ``problem.solver_stats`` (measured around
    ``problem.solve`` when the interface reports none). ``raw`` is the ``cvxpy.Problem``.

    Warm start: ``warm_start(x)`` sets ``z.value`` and the next solve passes
    ``warm_start=True``; CVXPY then reuses the cached solver of the previous solve where its
    interface can (OSQP, SCS, ...), and the others ignore it. Not for the solvers of
    :data:`NO_WARM_START` (PROXQP: CVXPY's update path is broken).

    The preferred and poor formulations are those of the solver's profile on the cvxpy route (for
    ``"cvxpy"``: of the solver CVXPY picks for a QP).
    """

    supports_warm_start = True

    def __init__(self, sub: str | None = None, settings: SolverSettings | None = None) -> None:
        super().__init__(settings)
        self.sub = sub.upper() if sub else None
        self.name = "cvxpy" if self.sub is None else f"cvxpy:{self.sub}"
        self.problem: cp.Problem | None = None
        self._key: tuple[np.ndarray, ...] | None = None
        self._warm = False
        self._setup_time = 0.0
        self._solver_name: str | None = self.sub if self.sub is not None else _default_qp_solver()
        solver = f"cvxpy:{self._solver_name}" if self._solver_name else "cvxpy"
        self.preferred_formulation = profiles.preferred_formulation(solver)
        self.poor_formulations = profiles.poor_formulations(solver)

    def setup(self, qp: QP) -> None:
        """Build the parametrised problem for the QP's dimensions, patterns and finite bounds, then set its values."""
        t0 = time.perf_counter()
        eq, up, lo, _ = qp.row_split()
        n = qp.n
        # A's stored entries (explicit zeros included: the fixed pattern), numbered 1.. in the
        # order of qp.A.data, as a row-sorted CSR: row slices give each parameter's pattern and
        # where its values are in qp.A.data.
        A = sp.csc_matrix(qp.A)
        numbered = sp.csc_matrix((np.arange(1, A.nnz + 1, dtype=float), A.indices, A.indptr), shape=A.shape).tocsr()
        numbered.sort_indices()
        P = sp.csc_matrix(qp.P)
        self._eq, self._up, self._lo = eq, up, lo
        self._key = _structure(qp)
        self.z = cp.Variable(n, name="z")
        self._diagonal_P = bool(np.all(P.indices == np.repeat(np.arange(n), np.diff(P.indptr))))
        if self._diagonal_P:  # the sparse formulation: 0.5 sum p_i z_i^2
            self._P = cp.Parameter(n, name="P_diag", nonneg=True)
            quadratic = 0.5 * (self._P @ cp.square(self.z))
        else:
            self._P = cp.Parameter((n, n), name="P", PSD=True)
            quadratic = 0.5 * cp.quad_form(self.z, self._P)
        self._q = cp.Parameter(n, name="q")
        objective = cp.Minimize(quadratic + self._q @ self.z)
        self._con: dict[str, cp.Constraint] = {}
        self._par: dict[str, tuple[cp.Parameter, cp.Parameter, np.ndarray, tuple[np.ndarray, np.ndarray]]] = {}
        for kind, rows in (("up", up), ("lo", lo), ("eq", eq)):
            if len(rows) == 0:
                continue
            sub = numbered[rows]
            # row-major and sorted: the canonical COO order in which CVXPY stores the values
            coords = (np.repeat(np.arange(len(rows)), np.diff(sub.indptr)), sub.indices.copy())
            pos = sub.data.astype(np.intp) - 1
            Ap = cp.Parameter((len(rows), n), name=f"A_{kind}", sparsity=coords)
            b = cp.Parameter(len(rows), name=f"b_{kind}")
            expr = Ap @ self.z
            self._con[kind] = expr <= b if kind == "up" else expr >= b if kind == "lo" else expr == b
            self._par[kind] = (Ap, b, pos, coords)
        self.problem = cp.Problem(objective, list(self._con.values()))
        if not self.problem.is_dpp(quad_form_dpp="qp"):  # pragma: no cover - a guard on the construction above
            raise AssertionError("the CVXPY problem of the QP must be DPP (for a QP solver)")
        if self.sub is None:
            self._solver_name = _default_solver(self.problem) or self._solver_name
        self._warm = False
        self._assign(qp)
        self._setup_time = time.perf_counter() - t0

    def _assign(self, qp: QP) -> None:
        self.qp = qp
        if self._diagonal_P:
            self._P.value = sp.csc_matrix(qp.P).diagonal()
        else:
            P = qp.P_full().toarray()
            self._P.value = 0.5 * (P + P.T)  # exactly symmetric, as CVXPY's PSD check wants
        self._q.value = np.asarray(qp.q, dtype=float)
        data = np.asarray(sp.csc_matrix(qp.A).data, dtype=float)  # the order numbered in setup
        for kind, rows in (("up", self._up), ("lo", self._lo), ("eq", self._eq)):
            if kind not in self._par:
                continue
            Ap, bp, pos, coords = self._par[kind]
            Ap.value_sparse = sp.coo_array((data[pos], coords), shape=Ap.shape)
            bp.value = (qp.l if kind == "lo" else qp.u)[rows].astype(float)

    def update(self, qp: QP) -> None:
        """Assign the parameters (rebuild if the set of finite bounds or a sparsity pattern changed)."""
        if self.problem is None or self._key is None or not _same_structure(_structure(qp, copy=False), self._key):
            self.setup(qp)
            return
        t0 = time.perf_counter()
        self._assign(qp)
        self._setup_time = time.perf_counter() - t0

    def warm_start(self, x: np.ndarray | None, y: np.ndarray | None = None) -> None:
        """Set ``z.value`` to x and solve with ``warm_start=True`` (used by the solvers that can)."""
        if x is None or self.problem is None:
            return
        self.z.value = np.asarray(x, dtype=float)
        self._warm = True

    def solve(self) -> Solution:
        """``problem.solve``; a solver error becomes ``Status.ERROR``."""
        if self.problem is None or self.qp is None:
            raise RuntimeError(f"{self.name}: solve() before setup()")
        qp = self.qp
        kwargs = solver_keywords(self._solver_name, self.settings)
        warm, self._warm = self._warm and self._solver_name not in NO_WARM_START, False
        t0 = time.perf_counter()
        try:
            with warnings.catch_warnings():
                if not self.settings.verbose:
                    warnings.simplefilter("ignore")  # "Solution may be inaccurate": the status says it
                self.problem.solve(solver=self.sub, warm_start=warm, verbose=self.settings.verbose, **kwargs)
        except (cp.error.SolverError, ValueError, ArithmeticError, TypeError) as exc:  # TypeError: see NO_WARM_START
            return Solution(status=Status.ERROR, setup_time=self._setup_time,
                            solve_time=time.perf_counter() - t0, raw=exc)
        elapsed = time.perf_counter() - t0
        stats = self.problem.solver_stats
        if self._solver_name is None and stats is not None and stats.solver_name:
            self._solver_name = str(stats.solver_name)
        status = _STATUS.get(self.problem.status, Status.ERROR)
        x = self.z.value
        x = None if x is None else np.asarray(x, dtype=float).copy()
        if x is not None and not np.all(np.isfinite(x)):
            x = None
        if x is None and status.ok:
            status = Status.ERROR
        y = self._multipliers() if x is not None else None
        obj = None if x is None else float(0.5 * x @ qp.hess_dot(x) + qp.q @ x)
        iterations = None if stats is None or stats.num_iters is None else int(stats.num_iters)
        solver_time = None if stats is None else stats.solve_time
        solve_time = float(solver_time) if solver_time else elapsed  # some interfaces report 0
        compile_time = getattr(self.problem, "compilation_time", None) or 0.0
        return Solution(status=status, x=x, y=y, obj=obj, iterations=iterations,
                        setup_time=self._setup_time + float(compile_time), solve_time=solve_time, raw=self.problem)

    def _multipliers(self) -> np.ndarray | None:
        """The constraints' duals in our row order, in OSQP's convention.

        CVXPY's duals of ``A z <= u`` and ``A z >= l`` are both >= 0; that of ``A z == b``
        follows ``P z + q + A_eq' y = 0`` for the equality written as ``A z == b``, which is
        OSQP's sign (the KKT residual is checked by the tests).
        """
        y = np.zeros(self.qp.m)
        for kind, rows in (("up", self._up), ("lo", self._lo), ("eq", self._eq)):
            if kind not in self._con:
                continue
            d = self._con[kind].dual_value
            if d is None:
                return None
            d = np.asarray(d, dtype=float).ravel()
            y[rows] += -d if kind == "lo" else d
        return y
