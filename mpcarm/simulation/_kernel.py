"""Compiled kernel of the simulated plant: RK4 of eq. (12) over one sampling period."""

from __future__ import annotations

import numpy as np
from numba import njit

from mpcarm.arm.dynamics import compiled_terms as terms


@njit(cache=True)
def rk4(
    theta_gain: np.ndarray,
    d: np.ndarray,
    a: np.ndarray,
    alpha_off: np.ndarray,
    alpha_gain: np.ndarray,
    h0: float,
    masses: np.ndarray,
    coms: np.ndarray,
    inertias: np.ndarray,
    gravity: float,
    x: np.ndarray,
    tau: np.ndarray,
    Ts: float,
    n: int,
) -> np.ndarray:
    """The state after ``Ts`` under the constant torque ``tau``: n classical RK4 steps.

    Of eq. (12), ``dx/dt = [qd, M^-1 (tau - N qd - g)]``, with M, N and g from :func:`terms`;
    the same arithmetic as ``Plant.derivative`` in one compiled call. The first ten
    arguments are :attr:`mpcarm.arm.Arm.dynamics_data`.
    """
    h = Ts / n
    nj = len(tau)

    def f(z: np.ndarray) -> np.ndarray:
        q, qd = z[:nj].copy(), z[nj:].copy()
        M, N, g = terms(theta_gain, d, a, alpha_off, alpha_gain, h0, masses, coms, inertias, gravity, q, qd)
        out = np.empty(2 * nj)
        out[:nj] = qd
        out[nj:] = np.linalg.solve(M, tau - N @ qd - g)
        return out

    for _ in range(n):
        k1 = f(x)
        k2 = f(x + 0.5 * h * k1)
        k3 = f(x + 0.5 * h * k2)
        k4 = f(x + h * k3)
        x = x + (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
    return x
