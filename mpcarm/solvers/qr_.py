"""The paper's unconstrained square-root solution (eq. 25-28) behind the backend interface.

It minimises the criterion of the condensed QP without its constraints, by the QR of the
stacked matrix of eq. (27) (``QP.ls``), and sets the slacks to zero. It is the baseline the
constrained backends are compared with; the controller's own "qr" path
(:class:`mpcarm.control.MPC` with ``solver="qr"``) runs the same method on the structured
data directly.
"""

from __future__ import annotations

import time

import numpy as np

from mpcarm.control.qp import QP
from mpcarm.control.square_root import solve_square_root
from mpcarm.exceptions import ParameterError
from mpcarm.solvers.base import Backend, Solution, Status


class QRBackend(Backend):
    """Unconstrained least squares by QR (ignores l <= A z <= u). Condensed only."""

    name = "qr"
    preferred_formulation = "condensed"
    needs_square_root_form = True

    def setup(self, qp: QP) -> None:
        if qp.formulation != "condensed" or qp.ls is None:
            raise ParameterError("formulation", "the qr backend needs the condensed formulation with its square-root "
                                 "form (QPBuilder.want_ls = True)", qp.formulation)
        self.qp = qp

    def update(self, qp: QP) -> None:
        self.setup(qp)

    def solve(self) -> Solution:
        qp = self.qp
        t0 = time.perf_counter()
        A_ls, b_ls = qp.ls
        sol = solve_square_root(np.asfortranarray(A_ls), b_ls)
        x = np.zeros(qp.n)
        x[qp.u_slice] = sol.U / qp.u_scale
        solve_time = time.perf_counter() - t0
        obj = float(0.5 * x @ qp.hess_dot(x) + qp.q @ x)  # scaled, like every backend's
        return Solution(status=Status.SOLVED, x=x, y=None, obj=obj, iterations=1, setup_time=0.0,
                        solve_time=solve_time, raw=sol)
