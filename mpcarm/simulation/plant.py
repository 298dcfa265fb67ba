"""The simulated arm: the nonlinear dynamics of eq. (11), integrated by RK4 with substeps.

The torque is held constant over each sampling period (zero-order hold), as a real drive
would apply it. Each period is integrated twice, with n and 2n RK4 substeps; the 2n result
is kept and the difference, divided by 15 (RK4 is fourth order: Richardson), is the
estimate of the local integration error that the result reports.
"""

from __future__ import annotations

import numpy as np

from mpcarm.arm.arm import Arm
from mpcarm.arm.parameters import NJ
from mpcarm.exceptions import ParameterError
from mpcarm.simulation import _kernel


class Plant:
    """Nonlinear arm dynamics under a zero-order-hold torque.

    Parameters
    ----------
    arm : Arm
        The plant (may carry a payload the controller does not know about).
    Ts : float
        Sampling period (s).
    substeps : int
        RK4 substeps per period (the error estimate uses twice as many as well).
    """

    def __init__(self, arm: Arm, Ts: float, substeps: int = 4) -> None:
        if isinstance(substeps, bool) or not isinstance(substeps, (int, np.integer)) or substeps < 1:
            raise ParameterError("simulation.substeps", f"must be an integer >= 1, got {substeps!r}", substeps)
        self.arm = arm
        self.Ts = float(Ts)
        self.substeps = int(substeps)
        self._data = arm.dynamics_data

    def derivative(self, x: np.ndarray, tau: np.ndarray) -> np.ndarray:
        """``dx/dt = [qd, M^-1 (tau - N qd - g)]`` (eq. 12), shape (10,)."""
        q, qd = x[:NJ], x[NJ:]
        M, N, g = self.arm.terms(np.ascontiguousarray(q, dtype=float), np.ascontiguousarray(qd, dtype=float))
        return np.concatenate([qd, np.linalg.solve(M, tau - N @ qd - g)])

    def _rk4(self, x: np.ndarray, tau: np.ndarray, n: int) -> np.ndarray:
        """N RK4 substeps of :meth:`derivative` over one period, compiled (:func:`mpcarm.simulation._kernel.rk4`)."""
        return _kernel.rk4(self._data, np.asarray(x, dtype=float),
                           np.asarray(tau, dtype=float), self.Ts, n)

    def step(self, x: np.ndarray, tau: np.ndarray) -> tuple[np.ndarray, float]:
        """Advance one period. Returns the new state and the error estimate (inf-norm)."""
        coarse = self._rk4(x, tau, self.substeps)
        fine = self._rk4(x, tau, 2 * self.substeps)
        return fine, float(np.max(np.abs(fine - coarse)) / 15.0)
