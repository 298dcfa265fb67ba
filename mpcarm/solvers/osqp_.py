"""OSQP through its own Python API: set up once, updated in place, warm-started."""

from __future__ import annotations

import time

import numpy as np
import osqp

from mpcarm.qp.qp import QP
from mpcarm.solvers.base import Backend, Solution, Status
from mpcarm.solvers.profiles import PROFILES

_PROFILE = PROFILES["osqp"]

_S = osqp.SolverStatus
_STATUS = {
    int(_S.OSQP_SOLVED): Status.SOLVED,
    int(_S.OSQP_SOLVED_INACCURATE): Status.SOLVED_INACCURATE,
    int(_S.OSQP_PRIMAL_INFEASIBLE): Status.PRIMAL_INFEASIBLE,
    int(_S.OSQP_PRIMAL_INFEASIBLE_INACCURATE): Status.PRIMAL_INFEASIBLE,
    int(_S.OSQP_DUAL_INFEASIBLE): Status.DUAL_INFEASIBLE,
    int(_S.OSQP_DUAL_INFEASIBLE_INACCURATE): Status.DUAL_INFEASIBLE,
    int(_S.OSQP_MAX_ITER_REACHED): Status.MAX_ITER,
    int(_S.OSQP_TIME_LIMIT_REACHED): Status.TIME_LIMIT,
    int(_S.OSQP_NON_CVX): Status.NUMERICAL_ERROR,
}


def _clip_inf(v: np.ndarray) -> np.ndarray:
    return np.clip(v, -osqp.constant("OSQP_INFTY"), osqp.constant("OSQP_INFTY"))


class OSQPBackend(Backend):
    """OSQP (operator splitting, ADMM). Formulations and settings: its profile (:mod:`mpcarm.solvers.profiles`)."""

    name = "osqp"
    preferred_formulation = _PROFILE.preferred_on("native")
    supports_warm_start = True
    poor_formulations = _PROFILE.poor_on("native")

    def _osqp_settings(self) -> dict:
        """Keywords of ``OSQP.setup``: the profile's native map (high-accuracy mode below 1e-7), then ``options``."""
        return _PROFILE.keywords_on("native", self.settings)

    def setup(self, qp: QP) -> None:
        t0 = time.perf_counter()
        self.qp = qp
        self.solver = osqp.OSQP()
        self.solver.setup(qp.P, qp.q, qp.A, _clip_inf(qp.l), _clip_inf(qp.u), **self._osqp_settings())
        self._setup_time = time.perf_counter() - t0

    def update(self, qp: QP) -> None:
        if self.qp is None:
            self.setup(qp)
            return
        t0 = time.perf_counter()
        self.qp = qp
        self.solver.update(q=qp.q, l=_clip_inf(qp.l), u=_clip_inf(qp.u), Px=qp.P.data, Ax=qp.A.data)
        self._setup_time = time.perf_counter() - t0

    def warm_start(self, x: np.ndarray | None, y: np.ndarray | None = None) -> None:
        if x is None:
            return
        self.solver.warm_start(x=x, y=y)

    def solve(self) -> Solution:
        t0 = time.perf_counter()
        res = self.solver.solve(raise_error=False)
        solve_time = time.perf_counter() - t0
        status = _STATUS.get(int(res.info.status_val), Status.ERROR)
        x = None if res.x is None or res.x[0] is None else np.asarray(res.x, dtype=float)
        y = None if res.y is None or res.y[0] is None else np.asarray(res.y, dtype=float)
        return Solution(status=status, x=x, y=y, obj=float(res.info.obj_val), iterations=int(res.info.iter),
                        setup_time=self._setup_time, solve_time=solve_time, raw=res)
