"""Clarabel (interior point) through its own Python API: set up once, updated in place.

Clarabel solves ``min x'Px/2 + q'x  s.t.  A x + s = b, s in K``. The rows of
``l <= A x <= u`` map to ``[A_eq; A_up; -A_lo] x + s = [u_eq; u_up; -l_lo]`` with the zero
cone for equalities and the nonnegative cone for the finite sides. The map from our A to
Clarabel's is fixed with the pattern, so an update only permutes and signs the values. If the
set of finite bounds changes (it does once, when the first rate-limit bound appears), the
solver is set up again. Interior point methods cannot be warm-started: ``warm_start`` is a
no-op.
"""

from __future__ import annotations

import time

import clarabel
import numpy as np
import scipy.sparse as sp

from mpcarm.qp.qp import QP
from mpcarm.solvers.base import Backend, Solution, Status
from mpcarm.solvers.profiles import PROFILES

_PROFILE = PROFILES["clarabel"]

_STATUS = {
    "Solved": Status.SOLVED,
    "AlmostSolved": Status.SOLVED_INACCURATE,
    "PrimalInfeasible": Status.PRIMAL_INFEASIBLE,
    "AlmostPrimalInfeasible": Status.PRIMAL_INFEASIBLE,
    "DualInfeasible": Status.DUAL_INFEASIBLE,
    "AlmostDualInfeasible": Status.DUAL_INFEASIBLE,
    "MaxIterations": Status.MAX_ITER,
    "MaxTime": Status.TIME_LIMIT,
    "NumericalError": Status.NUMERICAL_ERROR,
    "InsufficientProgress": Status.NUMERICAL_ERROR,
}


class ClarabelBackend(Backend):
    """Clarabel. Formulations and settings: its profile (:mod:`mpcarm.solvers.profiles`)."""

    name = "clarabel"
    preferred_formulation = _PROFILE.preferred_on("native")
    supports_warm_start = False
    poor_formulations = _PROFILE.poor_on("native")

    def _settings(self) -> clarabel.DefaultSettings:
        """``clarabel.DefaultSettings`` with the attributes of the profile's native map, then ``options``.

        Presolve and equilibration are off (data updates need the one; the other would be kept
        from the first QP by updates: the profile's comments).
        """
        st = clarabel.DefaultSettings()
        for k, v in _PROFILE.keywords_on("native", self.settings).items():
            setattr(st, k, v)
        return st

    def setup(self, qp: QP) -> None:
        t0 = time.perf_counter()
        self.qp = qp
        eq, up, lo, key = qp.row_split()
        self._key = key
        self._eq, self._up, self._lo = eq, up, lo
        sel_rows = np.concatenate([eq, up, lo])
        signs = np.concatenate([np.ones(len(eq) + len(up)), -np.ones(len(lo))])
        S = sp.csr_matrix((signs, (np.arange(len(sel_rows)), sel_rows)), shape=(len(sel_rows), qp.m))
        # Track where each entry of S A comes from, to update by a gather.
        idx = qp.A.copy()
        idx.data = np.arange(1, qp.A.nnz + 1, dtype=float)
        Ah = (abs(S) @ idx).tocsc()
        Ah.sort_indices()
        self._src = Ah.data.astype(np.int64) - 1
        self._sign = signs[Ah.indices]  # the sign of the row each entry lies in
        self.Ah = sp.csc_matrix((self._sign * qp.A.data[self._src], Ah.indices, Ah.indptr), shape=Ah.shape)
        b = np.concatenate([qp.u[eq], qp.u[up], -qp.l[lo]])
        cones = []
        if len(eq):
            cones.append(clarabel.ZeroConeT(len(eq)))
        if len(up) + len(lo):
            cones.append(clarabel.NonnegativeConeT(len(up) + len(lo)))
        self.solver = clarabel.DefaultSolver(qp.P, qp.q, self.Ah, b, cones, self._settings())
        self._setup_time = time.perf_counter() - t0

    def update(self, qp: QP) -> None:
        if self.qp is None:
            self.setup(qp)
            return
        _, _, _, key = qp.row_split()
        if not np.array_equal(key, self._key) or not self.solver.is_data_update_allowed():
            self.setup(qp)
            return
        t0 = time.perf_counter()
        self.qp = qp
        b = np.concatenate([qp.u[self._eq], qp.u[self._up], -qp.l[self._lo]])
        self.solver.update(P=qp.P.data.copy(), q=qp.q, A=self._sign * qp.A.data[self._src], b=b)
        self._setup_time = time.perf_counter() - t0

    def solve(self) -> Solution:
        t0 = time.perf_counter()
        res = self.solver.solve()
        solve_time = time.perf_counter() - t0
        status = _STATUS.get(str(res.status), Status.ERROR)
        x = np.asarray(res.x, dtype=float)
        z = np.asarray(res.z, dtype=float)
        # back to OSQP's convention: y_i > 0 at an upper bound, < 0 at a lower bound
        y = np.zeros(self.qp.m)
        ne, nu = len(self._eq), len(self._up)
        y[self._eq] += z[:ne]
        y[self._up] += z[ne:ne + nu]
        y[self._lo] -= z[ne + nu:]
        return Solution(status=status, x=x, y=y, obj=float(res.obj_val), iterations=int(res.iterations),
                        setup_time=self._setup_time, solve_time=solve_time, raw=res)
