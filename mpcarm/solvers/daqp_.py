"""DAQP (dual active set) through its own Python API, on the square-root (LDP) form of the QP.

`DAQP <https://darnstrom.github.io/daqp/>`_ solves dense QPs by a dual active-set method. Its
first step is to turn ``min z'Hz/2 + q'z`` into a *least-distance problem* (LDP): with the
Cholesky factor ``H = R'R`` and ``y = R z``,

    minimise  ||y||^2 / 2 + v'y     subject to   l <= (A R^-1) y <= u,      v = R^-T q.

This is the square-root idea of the paper's eq. (27) applied to the constrained criterion: R is
the upper triangular factor the paper's QR method computes. DAQP forms ``A R^-1`` for every
row, in plain loops, at every set-up: for the condensed MPC QP (115 variables, 715 rows) that
is over 1 ms, while the optimum has only a few dozen active rows and, warm-started, DAQP needs
about one iteration. This backend therefore

1. factors ``H = R'R`` with LAPACK (``dpotrf``) and computes ``v`` (``dtrtrs``);
2. hands DAQP the LDP (``H = I``, which DAQP treats as diagonal: no factorisation) restricted to
   a **working set of rows** W, with ``A_W R^-1`` computed by BLAS (``dtrsm``);
3. checks the solution against **all** rows; adds every violated row to W and solves again,
   warm-started from the active set just found (constraint generation).

The loop ends when no row is violated. Its result is the optimum of the full QP: it is optimal
for a relaxation (the QP restricted to W, a superset of the constraints active at the end) and
feasible for the full QP; the rows left out have zero multipliers. Each added row strictly raises
the relaxation's optimum, so the loop is finite (at most m passes; in closed loop, 1 to 3). A
relaxation that is infeasible proves the full QP infeasible. W starts from the rows active at
the previous solution (:meth:`DAQPBackend.warm_start` with its multipliers), which in closed loop
is nearly always the final one.

When ``H`` is not positive definite (the sparse formulation's Hessian is singular in the
predicted velocities), the backend hands the whole QP to DAQP, which regularises it by proximal
iterations. Prefers the condensed formulation.
"""

from __future__ import annotations

import time

import daqp
import numpy as np
from scipy.linalg.blas import dtrsm
from scipy.linalg.lapack import dpotrf, dtrtrs

from mpcarm.control import _kernel
from mpcarm.control.qp import QP
from mpcarm.solvers.base import Backend, Solution, Status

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

    Settings: ``eps_abs`` is DAQP's ``primal_tol`` and ``dual_tol`` and the violation that makes
    a row join the working set; ``max_iter`` is ``iter_limit`` per pass; ``time_limit`` is
    passed to DAQP; ``options`` go to :func:`daqp.solve` unchanged.
    """

    name = "daqp"
    preferred_formulation = "condensed"
    supports_warm_start = True

    def _daqp_kwargs(self) -> dict:
        s = self.settings
        kw = {"primal_tol": s.eps_abs, "dual_tol": s.eps_abs, "iter_limit": int(s.max_iter)}
        if s.time_limit is not None:
            kw["time_limit"] = float(s.time_limit)
        kw.update(s.options)
        return kw

    def setup(self, qp: QP) -> None:
        self._working: np.ndarray = np.zeros(0, dtype=np.int64)
        self._working_sign: np.ndarray = np.zeros(0)
        n = qp.n
        # P's trailing columns that hold only their diagonal (the slacks' block) are factored
        # by square roots; LAPACK factors the dense leading block, refilled in place.
        P = qp.P
        counts = np.diff(P.indptr)
        first_row = P.indices[np.minimum(P.indptr[:-1], P.nnz - 1)] if P.nnz else np.full(n, -1)
        diag_only = (counts == 1) & (first_row == np.arange(n))
        k = n
        while k > 0 and diag_only[k - 1]:
            k -= 1
        self._k = k
        self._P_lead = np.zeros((k, k))  # the leading block (columns < k hold rows < k only)
        self._R = np.zeros((n, n))
        # A in CSR (rows are what the working set takes), filled from the CSC values by a
        # permutation fixed with the pattern
        order = qp.A.copy()
        order.data = np.arange(qp.A.nnz, dtype=float)
        csr = order.tocsr()
        csr.sort_indices()
        self._csr_perm = csr.data.astype(np.int64)
        self._csr = csr
        self._eye = np.eye(n)
        self._in_W = np.zeros(qp.m, dtype=bool)
        self._prepare(qp)

    def update(self, qp: QP) -> None:
        if self.qp is None or self._in_W.shape != (qp.m,) or self._R.shape != (qp.n, qp.n):
            self.setup(qp)
            return
        self._prepare(qp)

    def _prepare(self, qp: QP) -> None:
        t0 = time.perf_counter()
        self.qp = qp
        P, k = qp.P, self._k
        nz = P.indptr[k]
        _kernel.csc_scatter(P.indptr[: k + 1], P.indices[:nz], P.data[:nz], self._P_lead)
        d = P.data[P.indptr[k + 1:] - 1] if k < qp.n else np.zeros(0)  # the diagonal-only columns
        ok = bool(np.all(d > 0))
        if ok and k:
            # dpotrf reads the upper triangle only, which is what P stores.
            Rk, info = dpotrf(self._P_lead, lower=0, clean=1)
            ok = info == 0
            self._R[:k, :k] = Rk
        if ok:
            self._R[k:, k:][np.diag_indices(qp.n - k)] = np.sqrt(d)
        self._ok = ok
        np.take(qp.A.data, self._csr_perm, out=self._csr.data)
        self._l = np.clip(qp.l, -_BIG, _BIG)
        self._u = np.clip(qp.u, -_BIG, _BIG)
        self._constraining = (self._l > -_BIG) | (self._u < _BIG)  # rows that constrain anything
        if ok:
            self._v = dtrtrs(self._R, qp.q, lower=0, trans=1)[0]
        self._setup_time = time.perf_counter() - t0

    def _A_dot(self, x: np.ndarray) -> np.ndarray:
        c = self._csr
        return _kernel.csr_matvec(c.indptr, c.indices, c.data, x)

    def warm_start(self, x: np.ndarray | None, y: np.ndarray | None = None) -> None:
        """Start the working set from the rows with nonzero multipliers in ``y``.

        Only the active set matters to an active-set method; ``x`` is used when ``y`` is missing
        (rows within ``eps_abs`` of a bound). ``warm_start(zeros, zeros)`` is a cold start.
        """
        if y is not None and y is getattr(self, "_last_y", None):
            return  # the working set of the last solution, already in place
        if y is not None and y.shape == (self.qp.m,):
            self._working = np.flatnonzero(y != 0.0)
            self._working_sign = np.sign(y[self._working])
        elif x is not None and x.shape == (self.qp.n,):
            Ax = self._A_dot(np.asarray(x, dtype=float))
            tol = self.settings.eps_abs
            up, lo = np.abs(Ax - self._u) <= tol, np.abs(Ax - self._l) <= tol
            self._working = np.flatnonzero(up | lo)
            self._working_sign = np.where(up[self._working], 1.0, -1.0)
        else:
            self._working, self._working_sign = np.zeros(0, dtype=np.int64), np.zeros(0)

    def solve(self) -> Solution:
        t0 = time.perf_counter()
        sol = self._solve_working_set() if self._ok else self._solve_full()
        sol.setup_time = self._setup_time
        sol.solve_time = time.perf_counter() - t0
        self._last_y = None
        if sol.status.ok:
            self.warm_start(None, sol.y)  # the next update starts from this active set
            self._last_y = sol.y
        return sol

    def _solve_full(self) -> Solution:
        """The whole QP to DAQP at once (its own factorisation; proximal if H is singular)."""
        qp = self.qp
        P = self.qp.P.toarray()
        H = P + np.triu(P, 1).T
        x, _, flag, info = daqp.solve(H, qp.q, qp.A.toarray(), self._u, self._l, **self._daqp_kwargs())
        status = _STATUS.get(int(flag), Status.NUMERICAL_ERROR)
        if not status.ok:
            return Solution(status=status, iterations=int(info["iterations"]), raw=info)
        x = np.asarray(x, dtype=float)
        return Solution(status=status, x=x, y=np.asarray(info["lam"], dtype=float),
                        obj=float(0.5 * x @ H @ x + qp.q @ x), iterations=int(info["iterations"]), raw=info)

    def _solve_working_set(self) -> Solution:
        qp, R, lo, up = self.qp, self._R, self._l, self._u
        c = self._csr
        kw = self._daqp_kwargs()
        tol = self.settings.eps_abs
        keep = self._constraining[self._working]
        W, sign = self._working[keep], self._working_sign[keep]
        order = np.argsort(W)
        W, sign = W[order], sign[order]
        iterations = passes = 0
        while True:
            passes += 1
            AW = _kernel.csr_rows_dense(c.indptr, c.indices, c.data, W, qp.n)
            MW = dtrsm(1.0, R, AW, side=1, lower=0) if len(W) else AW
            sense = np.where(sign > 0, _ACTIVE, np.where(sign < 0, _ACTIVE | _LOWER, 0)).astype(np.int32)
            y, _, flag, info = daqp.solve(self._eye, self._v, MW, up[W], lo[W], sense, **kw)
            iterations += int(info["iterations"])
            status = _STATUS.get(int(flag), Status.NUMERICAL_ERROR)
            if flag == -6 and np.any(sense):  # initial working set over-determined: start cold
                sign = np.zeros(len(W))
                continue
            if not status.ok:
                return Solution(status=status, iterations=iterations, raw={"passes": passes, **info})
            y = np.asarray(y, dtype=float)
            x = dtrtrs(R, y, lower=0)[0]
            Ax = _kernel.csr_matvec(c.indptr, c.indices, c.data, x)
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
                                iterations=iterations, raw={"passes": passes, "working_set": W, **info})
            if passes >= MAX_PASSES:
                return self._solve_full()
            # grow W by the violated rows; warm-start from the active set just found
            W_next = np.union1d(W, new)
            sign_next = np.zeros(len(W_next))
            sign_next[np.searchsorted(W_next, W)] = np.sign(lam)
            W, sign = W_next, sign_next
