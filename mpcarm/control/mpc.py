"""The model predictive controller of Section IV.

At every step the controller

1. evaluates the dynamics (M, N, g) at the measured state (eq. 11),
2. forms the linear-like model (13)-(15) and discretises it at Ts (eq. 16),
3. builds the predictions F, G (eq. 23-24), frozen over the horizon as in the paper,
4. minimises the criterion (17)-(22) by the square-root method (25)-(28),
5. applies the first move ``u_k`` as torque ``tau = M u + g`` (eq. 15).

The step uses the compiled kernels of :mod:`mpcarm.control._kernel`, which evaluate steps 2-3
through the block structure of eq. (13); the general forms in ``linear_like.py``,
``prediction.py`` and ``square_root.py`` are what the tests compare them with.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
from scipy.linalg import lapack

from mpcarm.arm.arm import Arm
from mpcarm.arm.parameters import NJ
from mpcarm.control import _kernel
from mpcarm.control.linear_like import NX
from mpcarm.control.square_root import solve_reversed
from mpcarm.exceptions import ParameterError, SolverNotFound

SOLVERS = ("qr",)
"""Solvers of this module; constrained QP backends live in ``mpcarm.solvers``."""


def _positive_vector(value: object, name: str, allow_zero: bool = False) -> np.ndarray:
    try:
        arr = np.broadcast_to(np.asarray(value, dtype=float), (NJ,)).copy()
    except (TypeError, ValueError) as exc:
        raise ParameterError(name, f"must be a number or 5 numbers, got {value!r}", value) from exc
    if not np.all(np.isfinite(arr)):
        raise ParameterError(name, "must be finite", value)
    if np.any(arr < 0.0) or (not allow_zero and np.any(arr == 0.0)):
        bound = ">= 0" if allow_zero else "> 0"
        raise ParameterError(name, f"every weight must be {bound}, got {arr.tolist()}", value)
    return arr


@dataclass(frozen=True)
class Weights:
    """Diagonal penalisation matrices of eq. (18) and (22).

    Attributes
    ----------
    qy : numpy.ndarray, shape (5,)
        Diagonal of Q_yW, per joint output weight (1/rad).
    qu : numpy.ndarray, shape (5,)
        Diagonal of Q_u, per joint input weight (s^2/rad). Must be > 0 so that the
        stacked matrix of eq. (27) has full column rank.
    """

    qy: np.ndarray = field(default_factory=lambda: np.ones(NJ))
    qu: np.ndarray = field(default_factory=lambda: np.full(NJ, 0.01))

    def __post_init__(self) -> None:
        object.__setattr__(self, "qy", _positive_vector(self.qy, "weights.qy", allow_zero=True))
        object.__setattr__(self, "qu", _positive_vector(self.qu, "weights.qu"))


@dataclass(frozen=True)
class StepResult:
    """Output of one controller step.

    Attributes
    ----------
    tau : numpy.ndarray, shape (5,)
        Planned joint torques ``M u + g`` (N m), before any actuator saturation.
    u : numpy.ndarray, shape (5,)
        First move of the auxiliary input (rad/s^2).
    U : numpy.ndarray, shape (N, 5)
        Planned input sequence.
    Y : numpy.ndarray, shape (N, 5)
        Predicted outputs (joint angles, rad) for steps k+1..k+N.
    cost : float
        ``J`` of eq. (18) at the optimum.
    c_z : numpy.ndarray
        Square-root residual, ``cost = c_z' c_z`` (eq. 28).
    timings : dict
        Seconds spent in ``model`` (dynamics, eq. 13-16), ``build`` (eq. 23-27),
        ``solve`` (eq. 28), ``total`` (including the torque of eq. 15).
    status : str
        ``"solved"``.
    """

    tau: np.ndarray
    u: np.ndarray
    U: np.ndarray
    Y: np.ndarray
    cost: float
    c_z: np.ndarray
    timings: dict[str, float]
    status: str = "solved"


class MPC:
    """Predictive controller of the arm (Section IV).

    Parameters
    ----------
    arm : Arm
        The controller's model of the arm (may differ from the plant).
    horizon : int
        Prediction horizon N (steps), 1..1000.
    Ts : float
        Sampling period (s).
    weights : Weights, optional
        Q_yW and Q_u. Defaults to ``Weights()``.
    solver : str
        ``"qr"``: the paper's unconstrained square-root solution.
    """

    def __init__(
        self,
        arm: Arm,
        horizon: int = 20,
        Ts: float = 0.01,
        weights: Weights | None = None,
        solver: str = "qr",
    ) -> None:
        if not isinstance(arm, Arm):
            raise ParameterError("arm", f"must be an Arm, got {type(arm).__name__}", arm)
        if isinstance(horizon, bool) or not isinstance(horizon, (int, np.integer)) or not 1 <= horizon <= 1000:
            raise ParameterError("horizon", f"must be an integer in [1, 1000], got {horizon!r}", horizon)
        try:
            Ts = float(Ts)
        except (TypeError, ValueError) as exc:
            raise ParameterError("Ts", f"must be a number of seconds, got {Ts!r}", Ts) from exc
        if not np.isfinite(Ts) or not 1e-5 <= Ts <= 1.0:
            raise ParameterError("Ts", f"must lie in [1e-5, 1] s, got {Ts}", Ts)
        if solver not in SOLVERS:
            raise SolverNotFound(solver, list(SOLVERS))
        self.arm = arm
        self.horizon = int(horizon)
        self.Ts = Ts
        self.weights = weights if weights is not None else Weights()
        if not isinstance(self.weights, Weights):
            raise ParameterError("weights", "must be a Weights instance", weights)
        self.solver = solver
        self._qyw = np.tile(self.weights.qy, self.horizon)
        self._qu_rev = np.tile(self.weights.qu, self.horizon)[::-1].copy()

    def check_inputs(self, x: object, w: object) -> tuple[np.ndarray, np.ndarray]:
        """Validate a state (10,) and a reference window (N, 5)."""
        x = np.asarray(x, dtype=float)
        if x.shape != (NX,) or not np.all(np.isfinite(x)):
            raise ParameterError("x", f"state must be 10 finite numbers [q, qd], got shape {x.shape}", x)
        w = np.asarray(w, dtype=float)
        if w.shape != (self.horizon, NJ) or not np.all(np.isfinite(w)):
            raise ParameterError(
                "w", f"reference window must be finite with shape ({self.horizon}, 5), got {w.shape}", w
            )
        return x, w

    def step(self, x: object, w: object) -> StepResult:
        """One control step.

        Parameters
        ----------
        x : array_like, shape (10,)
            Measured state ``[q, qd]`` (rad, rad/s).
        w : array_like, shape (N, 5)
            Joint-angle references for steps k+1..k+N (rad).
        """
        t0 = time.perf_counter()
        x, w = self.check_inputs(x, w)
        # Model (eq. 11, 13-16): dynamics at x_k, K = -M^-1 N, exact ZOH blocks of A_d, B_d.
        M, N, g = self.arm._rb.terms(x[:NJ], x[NJ:])  # x was validated above
        _, K, info = lapack.dposv(M, N)
        if info != 0:
            raise np.linalg.LinAlgError(f"mass matrix is not positive definite (dposv info={info})")
        E, phi1, phi2 = _kernel.zoh_blocks(-K, self.Ts)
        t1 = time.perf_counter()
        # Build (eq. 23-24, 27): Markov parameters, F x, and Q_YW G reversed for the QR.
        Wk, Hq, _, _ = _kernel.markov(E, phi1, phi2, self.horizon)
        Fx = _kernel.free_response(x, Wk)
        B = _kernel.reversed_scaled_toeplitz(Hq, self._qyw).T
        rhs = (self._qyw * (w.ravel() - Fx))[::-1]
        t2 = time.perf_counter()
        sol = solve_reversed(B, self._qu_rev, rhs, NJ)  # eq. (28)
        t3 = time.perf_counter()
        u = sol.U[:NJ]
        tau = M @ u + g  # eq. (15)
        Y = (Fx + _kernel.forced_response(Hq, sol.U)).reshape(self.horizon, NJ)
        t4 = time.perf_counter()
        timings = {"model": t1 - t0, "build": t2 - t1, "solve": t3 - t2, "total": t4 - t0}
        return StepResult(
            tau=tau, u=u, U=sol.U.reshape(self.horizon, NJ), Y=Y, cost=sol.cost, c_z=sol.c_z, timings=timings
        )
