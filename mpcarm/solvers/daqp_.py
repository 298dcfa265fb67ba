"""DAQP (dual active set) through its own Python API, on the square-root (LDP) form of the QP.

`DAQP <https://darnstrom.github.io/daqp/>`_ solves dense QPs by a dual active-set method. Its
first step is to turn ``min z'Hz/2 + q'z`` into a *least-distance problem* (LDP): with the
Cholesky factor ``H = R'R`` and ``y = R z``,

    minimise  ||y||^2 / 2 + v'y     subject to   l <= (A R^-1) y <= u,      v = R^-T q.

This is the square-root idea of the paper's eq. (27) applied to the constrained criterion: R is
the upper triangular factor the paper's QR method computes. DAQP forms ``A R^-1`` for every
row, in plain loops, at every set-up, and factors its working set one row at a time: for the
condensed MPC QP (hundreds of rows) that dominates the step (docs/results/breakdown.md), while the
optimum has only a few dozen active rows and, warm-started, DAQP needs about one iteration. This backend therefore

1. factors ``H = R'R`` with LAPACK (``dpotrf``) and computes ``v`` (``dtrtrs``);
2. **checks the previous active set first**: with the rows ``W`` that were active at the last
   solution held at their bounds ``b_W``, the LDP's KKT system is solved by LAPACK,
   ``(M_W M_W') lam = -(b_W + M_W v)``, ``y = -v - M_W' lam`` with ``M_W = A_W R^-1``
   (``dtrsm``, ``dpotrf``). If every row of the QP then holds and every multiplier has its
   sign, the KKT conditions of the whole QP hold: that is its optimum (the QP is convex), and
   DAQP is not called. This is the check an active-set method makes at its first iteration,
   done with BLAS-3 on the whole set at once; in closed loop it succeeds on most steps;
3. otherwise hands DAQP the LDP (``H = I``, which DAQP treats as diagonal: no factorisation)
   restricted to a **working set of rows** W (the guess's rows plus the rows it violated), with
   ``A_W R^-1`` by BLAS, warm-started with the guess's rows marked active;
4. checks DAQP's solution against **all** rows; adds every violated row to W and solves again,
   warm-started from the active set just found (constraint generation).

The loop ends when no row is violated. Its result is the optimum of the full QP: it is optimal
for a relaxation (the QP restricted to W, a superset of the constraints active at the end) and
feasible for the full QP; the rows left out have zero multipliers. Each added row strictly raises
the relaxation's optimum, so the loop is finite (at most m passes; in closed loop, 1 to 3). A
relaxation that is infeasible proves the full QP infeasible. ``Solution.raw["path"]`` says which
way a solve went: ``"active set check"`` (iterations = 0) or ``"daqp"``.

The backend reads the dense mirrors ``QP.P_dense`` and ``QP.A_dense`` that the builder fills for
it (``uses_dense_form``); without them (a QP from elsewhere) it densifies P and A itself. When
``H`` is not positive definite (the sparse formulation's Hessian is singular in the predicted
velocities), the backend hands the whole QP to DAQP, which regularises it by proximal
iterations. Prefers the condensed formulation.
"""

from __future__ import annotations

import time

import daqp
import numpy as np
from scipy.linalg.blas import dtrsm
from scipy.linalg.lapack import dpotrf, dtrtrs

from mpcarm.qp import _kernel
from mpcarm.qp.qp import QP
from mpcarm.solvers import _kernel as _ldp
from mpcarm.solvers.base import Backend, Solution, Status
from mpcarm.solvers.profiles import PROFILES

_PROFILE = PROFILES["daqp"]

_BIG = 1e30  # DAQP's "infinite" bound
_ACTIVE, _LOWER = 1, 2  # DAQP's sense bits: in the working set; at the lower bound
_STATUS = {
    1: Status.SOLVED,
    2: Status.SOLVED,  # optimal, soft constraints relaxed (none are declared here)
    -1: Status.PRIMAL_INFEASIBLE,
    -3: Status.DUAL_INFEASIBLE,
    -4: Status.MAX_ITER,
}
MAX_PASSES = 50
"""Constraint-generation passes before the backend gives the whole QP to DAQP at once."""


class DAQPBackend(Backend):
    """DAQP on the LDP form, with a working set of rows (see the module docstring).

    Settings: ``eps_abs`` is DAQP's ``primal_tol`` and ``dual_tol``, the violation that makes
    a row join the working set and the tolerance of the active-set check (rows within
    ``eps_abs`` of their bounds, multipliers of the wrong sign by at most ``eps_abs``);
    ``max_iter`` is ``iter_limit`` per pass; ``time_limit`` is passed to DAQP; ``options`` go
    to :func:`daqp.solve` unchanged.
    """

    name = "daqp"
    preferred_formulation = _PROFILE.preferred_on("native")
    poor_formulations = _PROFILE.poor_on("native")
    supports_warm_start = True
    uses_dense_form = True

    def _daqp_kwargs(self) -> dict:
        """Keywords of :func:`daqp.solve`: the profile's native map, then ``options``."""
        return _PROFILE.keywords_on("native", self.settings)

    def setup(self, qp: QP) -> None:
        self._working: np.ndarray = np.zeros(0, dtype=np.int64)
        self._working_sign: np.ndarray = np.zeros(0)
        self._last_y = None
        n = qp.n
        # P's trailing columns that hold only their diagonal (the slacks' block) are factored
        # by square roots; LAPACK factors the dense leading block.
        P = qp.P
        counts = np.diff(P.indptr)
        first_row = P.indices[np.minimum(P.indptr[:-1], P.nnz - 1)] if P.nnz else np.full(n, -1)
        diag_only = (counts == 1) & (first_row == np.arange(n))
        k = n
        while k > 0 and diag_only[k - 1]:
            k -= 1
        self._k = k
        self._R = np.zeros((n, n), order="F")  # Fortran order: BLAS and LAPACK take it without a copy
        self._l, self._u = np.empty(qp.m), np.empty(qp.m)
        self._constraining = np.empty(qp.m, dtype=bool)  # rows with a finite side
        self._equality = np.empty(qp.m, dtype=bool)
        self._P_upper = None if qp.P_dense is not None else np.zeros((k, k))  # P's leading block, densified here
        self._in_W = np.zeros(qp.m, dtype=bool)
        self._prepare(qp)

    def update(self, qp: QP) -> None:
        if (self.qp is None or self._in_W.shape != (qp.m,) or self._R.shape != (qp.n, qp.n)
                or (self._P_upper is None) != (qp.P_dense is not None)):
            self.setup(qp)
            return
        self._prepare(qp)

    def _prepare(self, qp: QP) -> None:
        t0 = time.perf_counter()
        self.qp = qp
        P, k = qp.P, self._k
        if qp.P_dense is not None:
            lead = qp.P_dense[:k, :k]
        else:  # dpotrf reads the upper triangle only, which is what P stores
            nz = P.indptr[k]
            _kernel.csc_scatter(P.indptr[: k + 1], P.indices[:nz], P.data[:nz], self._P_upper)
            lead = self._P_upper
        d = P.data[P.indptr[k + 1:] - 1] if k < qp.n else np.zeros(0)  # the diagonal-only columns
        ok = bool(np.all(d > 0))
        if ok and k:
            Rk, info = dpotrf(lead, lower=0, clean=1)
            ok = info == 0
            self._R[:k, :k] = Rk
        if ok:
            self._R[k:, k:][np.diag_indices(qp.n - k)] = np.sqrt(d)
        self._ok = ok
        self._A = qp.A_dense if qp.A_dense is not None else qp.A.toarray()
        _ldp.prepare_bounds(qp.l, qp.u, _BIG, self._l, self._u, self._constraining, self._equality)
        if ok:
            self._v = dtrtrs(self._R, qp.q, lower=0, trans=1)[0]
        self._setup_time = time.perf_counter() - t0

    def warm_start(self, x: np.ndarray | None, y: np.ndarray | None = None) -> None:
        """Start the working set from the rows with nonzero multipliers in ``y``.

        Only the active set matters to an active-set method; ``x`` is used when ``y`` is missing
        (rows within ``eps_abs`` of a bound). ``warm_start(zeros, zeros)`` is a cold start.
        """
        if y is not None and y is self._last_y:
            return  # the working set of the last solution, already in place
        if y is not None and y.shape == (self.qp.m,):
            self._working = np.flatnonzero(y != 0.0)
            self._working_sign = np.sign(y[self._working])
        elif x is not None and x.shape == (self.qp.n,):
            Ax = self._A @ np.asarray(x, dtype=float)
            tol = self.settings.eps_abs
            up, lo = np.abs(Ax - self._u) <= tol, np.abs(Ax - self._l) <= tol
            self._working = np.flatnonzero(up | lo)
            self._working_sign = np.where(up[self._working], 1.0, -1.0)
        else:
            self._working, self._working_sign = np.zeros(0, dtype=np.int64), np.zeros(0)

    def solve(self) -> Solution:
        t0 = time.perf_counter()
        if self._ok:
            sol, start = self._check_active_set()
            if sol is None:
                sol = self._solve_working_set(*start)
        else:
            sol = self._solve_full()
        sol.setup_time = self._setup_time
        sol.solve_time = time.perf_counter() - t0
        self._last_y = None
        if sol.status.ok:
            self.warm_start(None, sol.y)  # the next update starts from this active set
            self._last_y = sol.y
        return sol

    def _initial_set(self) -> tuple[np.ndarray, np.ndarray]:
        """The warm-start rows that can be active (a finite bound on their side), sorted, with signs."""
        return _ldp.initial_set(self._working, self._working_sign, self._l, self._u, _BIG)

    def _check_active_set(self) -> tuple[Solution | None, tuple]:
        """The optimum if the warm-start rows are its active set (KKT checked, :func:`_ldp.active_set_check`).

        On failure, returns what DAQP starts from: the rows, their signs (0 for rows the check
        dropped), ``A_W R^-1`` and the rows the candidate violated.
        """
        W, sign = self._initial_set()
        M = dtrsm(1.0, self._R, self._A[W], side=1, lower=0) if len(W) else np.zeros((0, self.qp.n))
        outcome, x, lam, keep, violated, obj = _ldp.active_set_check(
            M.T, W, sign, self._v, self._A, self._R, self._l, self._u, self._equality, self.settings.eps_abs)
        if outcome == _ldp.OPTIMAL:
            return Solution(status=Status.SOLVED, x=x, y=lam, obj=obj, iterations=0,
                            raw={"path": "active set check", "passes": 0, "working_set": W[keep]}), ()
        if outcome == _ldp.VIOLATED:
            return None, (W, np.where(keep, sign, 0.0), M, violated)
        return None, (W, sign, M, np.zeros(0, dtype=np.int64))

    def _solve_full(self) -> Solution:
        """The whole QP to DAQP at once (its own factorisation; proximal if H is singular)."""
        qp = self.qp
        H = qp.P_dense if qp.P_dense is not None else qp.P_full().toarray()
        x, _, flag, info = daqp.solve(H, qp.q, self._A, self._u, self._l, **self._daqp_kwargs())
        status = _STATUS.get(int(flag), Status.NUMERICAL_ERROR)
        if not status.ok:
            return Solution(status=status, iterations=int(info["iterations"]), raw={"path": "daqp", **info})
        x = np.asarray(x, dtype=float)
        return Solution(status=status, x=x, y=np.asarray(info["lam"], dtype=float),
                        obj=float(0.5 * x @ H @ x + qp.q @ x), iterations=int(info["iterations"]),
                        raw={"path": "daqp", **info})

    def _solve_working_set(self, W: np.ndarray, sign: np.ndarray, MW: np.ndarray, violated: np.ndarray) -> Solution:
        """Constraint generation from the rows W (signs: active side, 0 inactive), ``MW = A_W R^-1``."""
        qp, R, lo, up = self.qp, self._R, self._l, self._u
        kw = self._daqp_kwargs()
        tol = self.settings.eps_abs
        if len(violated):  # the rows the active-set check violated join, inactive
            W, sign, MW = self._grow(W, sign, MW, violated[self._constraining[violated]])
        iterations = passes = 0
        while True:
            passes += 1
            sense = np.where(sign > 0, _ACTIVE, np.where(sign < 0, _ACTIVE | _LOWER, 0)).astype(np.int32)
            y, _, flag, info = daqp.solve(np.eye(qp.n), self._v, MW, up[W], lo[W], sense, **kw)
            iterations += int(info["iterations"])
            status = _STATUS.get(int(flag), Status.NUMERICAL_ERROR)
            if flag == -6 and np.any(sense):  # initial working set over-determined: start cold
                sign = np.zeros(len(W))
                continue
            if not status.ok:
                return Solution(status=status, iterations=iterations, raw={"path": "daqp", "passes": passes, **info})
            y = np.asarray(y, dtype=float)
            x = dtrtrs(R, y, lower=0)[0]
            Ax = self._A @ x
            violated = np.flatnonzero((lo - Ax > tol) | (Ax - up > tol))
            # rows of W count as kept: DAQP enforced them to its own (row-normalised) tolerance
            in_W = self._in_W
            in_W[W] = True
            new = violated[~in_W[violated]]
            in_W[W] = False
            lam = np.asarray(info["lam"], dtype=float)
            if len(new) == 0:
                z = np.zeros(qp.m)
                z[W] = lam
                return Solution(status=Status.SOLVED, x=x, y=z, obj=float(0.5 * y @ y + self._v @ y),
                                iterations=iterations,
                                raw={"path": "daqp", "passes": passes, "working_set": W, **info})
            if passes >= MAX_PASSES:
                return self._solve_full()
            # grow W by the violated rows; warm-start from the active set just found
            W, sign, MW = self._grow(W, np.sign(lam), MW, new)

    def _grow(self, W: np.ndarray, sign: np.ndarray, MW: np.ndarray,
              new: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """W with the rows ``new`` added (inactive), sorted; ``A_W R^-1`` computed for the new rows only."""
        new = np.setdiff1d(new, W)
        if len(new) == 0:
            return W, sign, MW
        W_next = np.concatenate([W, new])
        order = np.argsort(W_next, kind="stable")
        M_new = dtrsm(1.0, self._R, self._A[new], side=1, lower=0)
        return (W_next[order], np.concatenate([sign, np.zeros(len(new))])[order],
                np.vstack([MW, M_new])[order])
