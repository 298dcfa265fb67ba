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
import warnings
from dataclasses import dataclass, field

import numpy as np
from scipy.linalg import lapack

from mpcarm.arm.arm import Arm
from mpcarm.arm.parameters import NJ
from mpcarm.control import _kernel
from mpcarm.control.constraints import LimitSettings
from mpcarm.control.linear_like import NX
from mpcarm.control.qp import FORMULATIONS, QP, QPBuilder, StepModel
from mpcarm.control.square_root import solve_reversed
from mpcarm.exceptions import FormulationWarning, InfeasibleError, ParameterError, SolverError

FALLBACK_SHIFTED = "fallback_shifted"
FALLBACK_CLIPPED = "fallback_clipped"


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
        ``"solved"`` (or another backend status) when the plan was used;
        ``"fallback_shifted"`` or ``"fallback_clipped"`` when the solve failed and the step
        fell back (see :class:`MPC`).
    solver_status : str
        The backend's own status of this step's solve (``"solved"`` for "qr").
    iterations : int or None
        Solver iterations.
    fallback_reason : str
        Why the step fell back (empty when it did not).
    """

    tau: np.ndarray
    u: np.ndarray
    U: np.ndarray
    Y: np.ndarray
    cost: float
    c_z: np.ndarray | None
    timings: dict[str, float]
    status: str = "solved"
    solver_status: str = "solved"
    iterations: int | None = None
    fallback_reason: str = ""

    @property
    def fallback(self) -> bool:
        """True when the step used a fallback instead of this step's solution."""
        return self.status.startswith("fallback")


class MPC:
    """Predictive controller of the arm (Section IV), unconstrained or constrained.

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
        ``"qr"``: the paper's unconstrained square-root solution (limits ignored); any other
        name of :func:`mpcarm.solvers.available` solves the constrained QP.
    formulation : {"auto", "condensed", "sparse"}
        QP formulation; "auto" takes the backend's preferred one.
    limits : LimitSettings, optional
        Limits to enforce (values default to the arm's). Ignored by "qr".
    settings : mpcarm.solvers.SolverSettings, optional
        Solver tolerances and options.
    time_budget : float, optional
        Seconds a solve may take; a slower solve makes the step fall back.
    strict : bool
        Raise :class:`mpcarm.SolverError` instead of falling back.
    check_kkt : bool
        Verify each solution's KKT residuals (when the backend returns multipliers) and
        treat a "solved" answer that fails the check as a failure.
    warm_start : bool
        Start each solve from the previous solution shifted by one step (backends that can).

    Notes
    -----
    **Failure policy.** A solve that raises, returns a non-success status, non-finite numbers,
    takes longer than ``time_budget`` or fails the KKT check makes the step fall back, in
    this order: (1) the previous plan shifted by one step (``"fallback_shifted"``), while
    one is left; (2) the unconstrained square-root solution with its torque clipped to the
    limits (``"fallback_clipped"``). The step's ``status`` records which; a simulation
    counts them in ``fallbacks``.
    """

    def __init__(
        self,
        arm: Arm,
        horizon: int = 20,
        Ts: float = 0.01,
        weights: Weights | None = None,
        solver: str = "qr",
        formulation: str = "auto",
        limits: LimitSettings | None = None,
        settings: object | None = None,
        time_budget: float | None = None,
        strict: bool = False,
        check_kkt: bool = True,
        warm_start: bool = True,
    ) -> None:
        if not isinstance(arm, Arm):
            raise ParameterError("arm", f"must be an Arm, got {type(arm).__name__}", arm)
        if isinstance(horizon, bool) or not isinstance(horizon, (int, np.integer)) or not 1 <= horizon <= 1000:
            raise ParameterError("horizon", f"must be an integer in [1, 1000], got {horizon!r}", horizon)
        try:
            if isinstance(Ts, (bool, str, bytes)):
                raise TypeError(type(Ts).__name__)
            Ts = float(Ts)
        except (TypeError, ValueError) as exc:
            raise ParameterError("Ts", f"must be a number of seconds, got {Ts!r}", Ts) from exc
        if not np.isfinite(Ts) or not 1e-5 <= Ts <= 1.0:
            raise ParameterError("Ts", f"must lie in [1e-5, 1] s, got {Ts}", Ts)
        if time_budget is not None:
            if isinstance(time_budget, bool) or not isinstance(time_budget, (int, float, np.integer, np.floating)) \
                    or not (np.isfinite(time_budget) and time_budget > 0):
                raise ParameterError("time_budget", f"must be a finite number of seconds > 0, got {time_budget!r}",
                                     time_budget)
            time_budget = float(time_budget)
        if not isinstance(solver, str):
            raise ParameterError("solver", f"must be a backend name (str), got {solver!r}", solver)
        if limits is not None and not isinstance(limits, LimitSettings):
            raise ParameterError("limits", f"must be a LimitSettings, got {type(limits).__name__}", limits)
        if settings is not None:
            from mpcarm.solvers.base import SolverSettings

            if not isinstance(settings, SolverSettings):
                raise ParameterError("settings", f"must be a SolverSettings, got {type(settings).__name__}",
                                     settings)
        if not isinstance(formulation, str) or formulation not in ("auto",) + FORMULATIONS:
            raise ParameterError("formulation", f"must be 'auto', 'condensed' or 'sparse', got {formulation!r}",
                                 formulation)
        self.arm = arm
        self.horizon = int(horizon)
        self.Ts = Ts
        self.weights = weights if weights is not None else Weights()
        if not isinstance(self.weights, Weights):
            raise ParameterError("weights", "must be a Weights instance", weights)
        self.solver = solver
        self.limits = (limits if limits is not None else LimitSettings()).resolved(arm.params)
        self.time_budget = time_budget
        self.strict = bool(strict)
        self.check_kkt = bool(check_kkt)
        self.use_warm_start = bool(warm_start)
        self._qyw = np.tile(self.weights.qy, self.horizon)
        self._qu_rev = np.tile(self.weights.qu, self.horizon)[::-1].copy()
        self.backend = None
        self.builder: QPBuilder | None = None
        self.formulation = "condensed"  # of the qr path
        if solver != "qr":
            from mpcarm.solvers import get_backend  # here: a missing backend only fails when asked for

            self.backend = get_backend(solver, settings)
            self.formulation = self.backend.preferred_formulation if formulation == "auto" else formulation
            poor = self.backend.poor_formulations.get(self.formulation)
            if poor:
                warnings.warn(f"{solver} on the {self.formulation} formulation: {poor}; formulation='auto' "
                              f"gives it the {self.backend.preferred_formulation} one",
                              FormulationWarning, stacklevel=2)
            self.builder = QPBuilder(self.formulation, self.horizon, self.weights.qy, self.weights.qu, self.limits,
                                     Ts=self.Ts)
            self.builder.want_ls = self.backend.needs_square_root_form
            self.builder.want_dense = self.backend.uses_dense_form
        self.reset()

    def reset(self) -> None:
        """Forget the previous plan and solver state (a new run)."""
        self._set_up = False
        self._plan: np.ndarray | None = None  # (N, 5) remaining planned moves
        self._z: np.ndarray | None = None
        self._y: np.ndarray | None = None
        self._u_prev: np.ndarray | None = None
        self.k = 0
        self.last_qp: QP | None = None

    def check_inputs(self, x: object, w: object) -> tuple[np.ndarray, np.ndarray]:
        """Validate a state (10,) and a reference window (N, 5)."""
        try:
            x = np.asarray(x, dtype=float)
        except (TypeError, ValueError) as exc:
            raise ParameterError("x", f"state must be 10 finite numbers [q, qd], got {x!r}", x) from exc
        if x.shape != (NX,) or not np.all(np.isfinite(x)):
            raise ParameterError("x", f"state must be 10 finite numbers [q, qd], got shape {x.shape}", x)
        try:
            w = np.asarray(w, dtype=float)
        except (TypeError, ValueError) as exc:
            raise ParameterError("w", f"reference window must be numbers of shape ({self.horizon}, 5)", w) from exc
        if w.shape != (self.horizon, NJ) or not np.all(np.isfinite(w)):
            raise ParameterError(
                "w", f"reference window must be finite with shape ({self.horizon}, 5), got {w.shape}", w
            )
        return x, w

    # -- the step ------------------------------------------------------------------------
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
        if not (np.all(np.isfinite(M)) and np.all(np.isfinite(N)) and np.all(np.isfinite(g))):
            raise ParameterError("x", "the dynamics at this state overflow (joint speeds far too large?); "
                                 "check the measured state", x)
        _, K, info = lapack.dposv(M, N)
        if info != 0:
            raise np.linalg.LinAlgError(f"mass matrix is not positive definite (dposv info={info})")
        E, phi1, phi2 = _kernel.zoh_blocks(-K, self.Ts)
        t1 = time.perf_counter()
        Wk, Hq, Ek, Hv = _kernel.markov(E, phi1, phi2, self.horizon)
        Fx = _kernel.free_response(x, Wk)
        if self.backend is None:
            res = self._step_qr(x, w, M, g, Fx, Hq, t0, t1)
        else:
            sm = StepModel(x=x, w=w, M=M, g=g, E=E, phi1=phi1, phi2=phi2, W=Wk, Hq=Hq, Ek=Ek, Hv=Hv,
                           u_prev=self._u_prev)
            res = self._step_qp(sm, Fx, t0, t1)
        if not (np.all(np.isfinite(res.tau)) and np.all(np.isfinite(res.U)) and np.all(np.isfinite(res.Y))):
            raise ParameterError("x", "the step gives non-finite torques or predictions at this state (joint "
                                 "speeds far too large?); check the measured state and its units (rad, rad/s)", x)
        self._u_prev = res.u.copy()
        self.k += 1
        return res

    def _square_root(self, w: np.ndarray, Fx: np.ndarray, Hq: np.ndarray):  # noqa: ANN202
        B = _kernel.reversed_scaled_toeplitz(Hq, self._qyw).T
        rhs = (self._qyw * (w.ravel() - Fx))[::-1]
        return B, rhs

    def _step_qr(self, x, w, M, g, Fx, Hq, t0, t1) -> StepResult:  # noqa: ANN001
        # Build (eq. 23-24, 27): Q_YW G reversed for the QR, and the right-hand side.
        B, rhs = self._square_root(w, Fx, Hq)
        t2 = time.perf_counter()
        sol = solve_reversed(B, self._qu_rev, rhs, NJ)  # eq. (28)
        t3 = time.perf_counter()
        u = sol.U[:NJ]
        tau = M @ u + g  # eq. (15)
        Y = (Fx + _kernel.forced_response(Hq, sol.U)).reshape(self.horizon, NJ)
        t4 = time.perf_counter()
        timings = {"model": t1 - t0, "build": t2 - t1, "solve": t3 - t2, "total": t4 - t0}
        self._plan = sol.U.reshape(self.horizon, NJ)
        return StepResult(tau=tau, u=u, U=self._plan.copy(), Y=Y, cost=sol.cost, c_z=sol.c_z, timings=timings,
                          iterations=1)

    def _shifted(self, z: np.ndarray) -> np.ndarray:
        """The previous QP solution shifted by one step (warm start)."""
        b = self.builder
        out = z.copy()
        U = z[b.u_off:b.s_off].reshape(self.horizon, NJ)
        out[b.u_off:b.s_off] = np.concatenate([U[1:], U[-1:]]).ravel()
        if b.formulation == "sparse":
            X = z[b.x_off:b.u_off].reshape(self.horizon, NX)
            out[b.x_off:b.u_off] = np.concatenate([X[1:], X[-1:]]).ravel()
        return out

    def _step_qp(self, sm: StepModel, Fx: np.ndarray, t0: float, t1: float) -> StepResult:
        qp = self.builder.update(sm)
        self.last_qp = qp
        t2 = time.perf_counter()
        backend = self.backend
        reason, sol = "", None
        try:
            if not self._set_up:
                backend.setup(qp)
                self._set_up = True
            else:
                backend.update(qp)
                if backend.supports_warm_start:
                    if self.use_warm_start and self._z is not None:
                        backend.warm_start(self._shifted(self._z), self._y)
                    elif not self.use_warm_start:  # a true cold start (solvers keep their last iterate)
                        backend.warm_start(np.zeros(qp.n), np.zeros(qp.m))
            ts = time.perf_counter()
            sol = backend.solve()
            solve_wall = time.perf_counter() - ts
            reason = self._reject(qp, sol, solve_wall)
        except Exception as exc:  # noqa: BLE001 - any solver failure falls back, never stops the run
            reason = f"exception: {type(exc).__name__}: {exc}"
            sol = None  # whatever the backend returned is not used
            self._set_up = False  # set up again at the next step
        t3 = time.perf_counter()
        if reason and self.strict:
            status = ("exception" if sol is None or reason.startswith("exception")
                      else sol.status.value if reason.startswith("status")
                      else "non_finite" if reason.startswith("non-finite")
                      else "time_budget" if reason.startswith("time budget")
                      else "kkt")
            if status in ("primal_infeasible", "dual_infeasible"):
                raise InfeasibleError(self.solver, status, reason + "; soften or widen the limits", step=self.k)
            raise SolverError(self.solver, status, reason, step=self.k)
        if not reason:
            z = sol.x
            U = qp.inputs(z)
            self._z, self._y = z, sol.y
            self._plan = U.reshape(self.horizon, NJ)
            status = sol.status.value
            cost = qp.objective(z)
        else:
            status, U = self._fallback(sm, Fx)
            self._z, self._y = None, None
            cost = float("nan")
        u = U[:NJ]
        tau = sm.M @ u + sm.g
        Y = (Fx + _kernel.forced_response(sm.Hq, U)).reshape(self.horizon, NJ)
        if reason:
            r = self._qyw * (Y.ravel() - sm.w.ravel())
            cost = float(r @ r + np.sum((np.tile(self.weights.qu, self.horizon) * U) ** 2))
        t4 = time.perf_counter()
        timings = {"model": t1 - t0, "build": t2 - t1, "solve": t3 - t2, "total": t4 - t0}
        return StepResult(
            tau=tau, u=u.copy(), U=U.reshape(self.horizon, NJ).copy(), Y=Y, cost=cost, c_z=None, timings=timings,
            status=status, solver_status=sol.status.value if sol is not None else "exception",
            iterations=sol.iterations if sol is not None else None, fallback_reason=reason,
        )

    def _reject(self, qp: QP, sol, solve_wall: float) -> str:  # noqa: ANN001
        """Why a solution cannot be used ('' when it can)."""
        if not sol.status.ok:
            return f"status {sol.status.value}"
        if not sol.is_finite() or sol.x.shape != (qp.n,):
            return "non-finite or malformed solution"
        if self.time_budget is not None and solve_wall > self.time_budget:
            return f"time budget: {solve_wall * 1e3:.3f} ms > {self.time_budget * 1e3:.3f} ms"
        if self.check_kkt:
            # primal residual within 1e-3 (1 + max |u|), dual (when the backend gives y) within
            # 1e-3 (1 + max |q|); one compiled pass over P and A (_kernel.kkt_check), or BLAS
            # products on the dense mirrors when the QP has them
            with_dual = sol.y is not None and sol.y.shape == (qp.m,) and bool(np.all(np.isfinite(sol.y)))
            y = sol.y if with_dual else np.zeros(qp.m)
            x = np.asarray(sol.x, dtype=float)
            if qp.A_dense is not None and qp.P_dense is not None:  # BLAS products on the dense mirrors
                if with_dual:  # A'y over the rows with nonzero multipliers only (a few dozen of hundreds)
                    active = np.flatnonzero(y)
                    r = qp.P_dense @ x + qp.q + qp.A_dense[active].T @ y[active]
                else:
                    r = np.zeros(qp.n)
                primal, u_scale, dual, q_scale = _kernel.kkt_reduce(qp.A_dense @ x, qp.l, qp.u, r, qp.q)
            else:
                P, A = qp.P, qp.A
                primal, u_scale, dual, q_scale = _kernel.kkt_check(
                    P.indptr, P.indices, P.data, qp.q, A.indptr, A.indices, A.data, qp.l, qp.u,
                    x, np.asarray(y, dtype=float), with_dual)
            if not primal <= 1e-3 * u_scale:
                return f"KKT check: primal residual {primal:.3g}"
            if with_dual and not dual <= 1e-3 * q_scale:
                return f"KKT check: dual residual {dual:.3g}"
        return ""

    def _fallback(self, sm: StepModel, Fx: np.ndarray) -> tuple[str, np.ndarray]:
        """The documented fallback order: shifted previous plan, then clipped unconstrained."""
        if self._plan is not None and len(self._plan) > 1:
            plan = self._plan[1:]  # what is left of the last good plan
            U = np.concatenate([plan, np.repeat(plan[-1:], self.horizon - len(plan), axis=0)])
            self._plan = plan
            return FALLBACK_SHIFTED, U.ravel()
        B, rhs = self._square_root(sm.w, Fx, sm.Hq)
        U = solve_reversed(B, self._qu_rev, rhs, NJ).U.reshape(self.horizon, NJ)
        lim = self.limits
        tau = np.clip(U[0] @ sm.M.T + sm.g, -lim.tau_max, lim.tau_max)
        U[0] = np.linalg.solve(sm.M, tau - sm.g)  # the first move with its torque clipped
        self._plan = None
        return FALLBACK_CLIPPED, U.ravel()
