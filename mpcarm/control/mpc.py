"""The model predictive controller of Section IV.

At every step the controller

1. evaluates the dynamics (M, N, g) at the measured state (eq. 11),
2. forms the linear-like model (13)-(15) and discretises it at Ts (eq. 16),
3. describes the step's optimal-control problem stage by stage (:class:`mpcarm.qp.StageProblem`;
   the model frozen over the horizon, as in the paper),
4. solves it: the paper's square-root method (25)-(28) (the "qr" backend), or a QP backend on the
   condensed or sparse formulation (:mod:`mpcarm.qp`), with the acceptance check and fallback of
   :mod:`mpcarm.control.safeguard`,
5. applies the first move ``u_k`` as torque ``tau = M u + g`` (eq. 15).

Settings (:class:`Weights`, :class:`LimitSettings`) live in :mod:`mpcarm.control.settings`.

The controller runs any serial arm: the paper's :class:`mpcarm.Arm` (its compiled dynamics, the
fast path) or any :class:`mpcarm.model.RobotModel` (a :class:`~mpcarm.model.PinocchioModel` of
a URDF), whose ``terms(q, qd)`` give M, N and g. Its sizes are the model's: ``nj = model.nq``
joints (inputs per stage), ``nx = 2 nj`` states ``[q, qd]``.
"""

from __future__ import annotations

import functools
import time
import warnings
from dataclasses import dataclass

import numpy as np
from scipy.linalg import lapack

from mpcarm import _validate
from mpcarm.arm.arm import Arm
from mpcarm.control import _kernel, safeguard, soft
from mpcarm.control import terminal as terminal_mod
from mpcarm.control.constraints import limit_groups, task_order
from mpcarm.control.estimation import EstimatorSettings, KalmanEstimator, static_offset_map
from mpcarm.control.ltv import check_prediction, model_stage_models, stage_models
from mpcarm.control.safeguard import FALLBACK_CLIPPED, FALLBACK_SHIFTED, Kind, Rejection
from mpcarm.control.settings import LimitSettings, Weights
from mpcarm.control.task_space import check_constraints, linearised_rows
from mpcarm.control.terminal import TerminalWeight, check_terminal, rate_limit_tight, rate_weight
from mpcarm.exceptions import FormulationWarning, ParameterError
from mpcarm.model.base import RobotModel
from mpcarm.model.paper import PaperArmModel
from mpcarm.qp import FORMULATIONS, QP, Layout, StageProblem, make_builder
from mpcarm.qp import _kernel as qp_kernel
from mpcarm.solvers import get_backend
from mpcarm.solvers.base import Backend, Solution, SolverSettings, Status
from mpcarm.solvers.qr_ import QRBackend

__all__ = ["FALLBACK_CLIPPED", "FALLBACK_SHIFTED", "MPC", "StepResult", "Weights"]


def _bound_signs(qp: QP, z: np.ndarray) -> np.ndarray:
    """Multipliers' signs guessed from a point: -1 on the rows at their lower bound, +1 at their upper, else 0.

    The warm start after a deadline stop before any solve returned multipliers (the rows a feasible
    point holds at a bound, such as the slacks' ``s >= 0`` at ``s = 0``, are the active set to try).
    The equality rows get 0.
    """
    Az = qp.A_dot(z)
    tol = 1e-9 * (1.0 + np.abs(np.where(np.isfinite(qp.l), qp.l, 0.0)) + np.abs(np.where(np.isfinite(qp.u), qp.u, 0.0)))
    y = np.zeros(qp.m)
    free = qp.l != qp.u
    y[free & (Az <= qp.l + tol)] = -1.0
    y[free & (Az >= qp.u - tol)] = 1.0
    return y


@dataclass(frozen=True)
class StepResult:
    """Output of one controller step.

    Attributes
    ----------
    tau : numpy.ndarray, shape (nj,)
        Planned joint torques ``M u + g`` (N m), before any actuator saturation.
    u : numpy.ndarray, shape (nj,)
        First move of the auxiliary input (rad/s^2).
    U : numpy.ndarray, shape (N, nj)
        Planned input sequence.
    Y : numpy.ndarray, shape (N, nj)
        Predicted outputs (joint angles, rad) for steps k+1..k+N.
    cost : float
        ``J`` of eq. (18) at the optimum.
    c_z : numpy.ndarray or None
        Square-root residual, ``cost = c_z' c_z`` (eq. 28), from "qr"; None from the other backends.
    timings : dict
        Seconds spent in ``model`` (dynamics, eq. 13-16, and the estimator's measurement
        update), ``build`` (eq. 23-27), ``solve`` (eq. 28), ``total`` (including the torque of
        eq. 15 and the estimator's time update).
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
    deadline_reason : str
        Set when a deadline stopped the step's solve (``MPC(time_budget=...)`` or the option
        ``deadline_iterations`` on a backend with deadlines): what stopped it and which plan the step
        used, the better by this step's QP objective (:class:`MPC`, Notes, "Deadlines"): the
        backend's best feasible iterate (status ``"solved_inaccurate"``, ``"...; the iterate used:
        ..."``) or the fallback's plan (status ``"fallback_shifted"`` / ``"fallback_clipped"``,
        ``"...; the fallback's plan used: ..."``). Empty otherwise.
    soft_limits : str
        What the step did with its soft limit groups (:mod:`mpcarm.control.soft`): ``""`` no slack
        came out positive (or there are none); ``"held"`` the soft solve bent a limit that the
        step's hard version keeps, and its plan was used (``soft_mode = "exact"``); ``"bent"``
        the plan bends a soft limit (the hard version infeasible or failed, or ``"penalty"``).
    soft_detail : str
        For ``"bent"`` in the exact mode: why the hard version's plan was not used.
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
    deadline_reason: str = ""
    soft_limits: str = ""
    soft_detail: str = ""

    @property
    def fallback(self) -> bool:
        """True when the step used a fallback instead of this step's solution."""
        return self.status.startswith("fallback")


class MPC:
    """Predictive controller of the arm (Section IV), unconstrained or constrained.

    Parameters
    ----------
    arm : Arm or RobotModel
        The controller's model of the arm (may differ from the plant): the paper's :class:`mpcarm.Arm`
        (its compiled dynamics; a :class:`~mpcarm.model.PaperArmModel` is read as its Arm) or any
        :class:`mpcarm.model.RobotModel` of ``nj = nq`` joints (its ``terms``; the LTV stages by a
        loop over the stages). The sizes of everything below are the model's.
    horizon : int
        Prediction horizon N (steps), 1..1000.
    Ts : float
        Sampling period (s).
    weights : Weights, optional
        Q_yW and Q_u, of length nj. Defaults to ``Weights()`` (its values for every joint).
    solver : str
        ``"qr"``: the paper's unconstrained square-root solution (limits ignored); ``"lqr"``: the
        same solution by a Riccati recursion (:mod:`mpcarm.solvers.lqr_`); any other name of
        :func:`mpcarm.solvers.available` solves the constrained QP.
    formulation : {"auto", "condensed", "sparse"}
        QP formulation; "auto" takes the backend's preferred one.
    limits : LimitSettings, optional
        Limits to enforce (values default to the model's ``tau_max``, ``qd_max``, ``q_min``,
        ``q_max``), and its task-space constraints ``limits.task`` (Notes). Ignored by "qr".
    settings : mpcarm.solvers.SolverSettings, optional
        Solver tolerances and options.
    time_budget : float, optional
        Seconds a solve may take (measured around the backend's solve; the model and the build of
        the step come on top). A backend with deadlines (``backend.supports_deadline``: "riccati")
        gets it as its deadline and, stopped by it, returns its best iterate that satisfies the
        equalities and hard limits: the step uses it (``"solved_inaccurate"``,
        ``StepResult.deadline_reason``) unless the fallback's plan is better in the step's QP (Notes,
        "Deadlines"). With any other backend a slower solve makes the step fall back.
    strict : bool
        Raise :class:`mpcarm.SolverError` instead of falling back.
    check_kkt : bool
        Verify each solution's KKT residuals (when the backend returns multipliers) and
        treat a "solved" answer that fails the check as a failure.
    warm_start : bool
        Start each solve from the previous solution shifted by one step (backends that can).
    terminal : {"auto", "none", "dare"}
        Terminal cost: "dare" adds the cost-to-go of the frozen model beyond the horizon
        (:mod:`mpcarm.control.terminal`; rate-aware when a constrained backend has a ``du_max``
        rate limit that is tight against the reference, :attr:`terminal_weight`); "none" is the
        paper's criterion; "auto" (default) is "dare" for the constrained backends and "none" for "qr".
    terminal_tol : float
        The terminal weight is solved again when the step's model has moved by more than this
        (relative) from the one it was solved for (:class:`~mpcarm.control.terminal.TerminalWeight`);
        0 solves the step's own DARE at every step.
    estimator : EstimatorSettings, optional
        Estimate the state and a disturbance from the measurements with a Kalman filter
        (:mod:`mpcarm.control.estimation`: time-varying at the start, then steady-state; its
        prediction corrected for the model's change within the step) and plan from the estimate,
        offset-free: an input disturbance ``d`` enters every stage as ``c = B d`` with the input
        target ``u_ref = -d``; an output offset ``d_y`` shifts the references by ``-d_y``. None (default):
        the measured state, as in the paper. The input variant is solved in the variables
        ``v = u + d`` (Notes).
    prediction : {"frozen", "ltv"}
        "frozen" (default): the model of the measured state for every stage, as in the paper
        (eq. 17). "ltv": one model per stage, evaluated at the states the previous step's plan
        predicted (:mod:`mpcarm.control.ltv`; the frozen model at the first step and after a
        fallback). It needs stages that differ: a constrained backend on the sparse formulation
        ("auto" then takes the sparse one; "condensed" and the "qr" solver raise a ParameterError).

    Notes
    -----
    **The rate-aware terminal weight.** With "dare", a constrained backend and a ``du_max``, the
    terminal weight is the rate-aware one where the rate limit is tight against the moves the
    reference asks for (:func:`~mpcarm.control.terminal.rate_limit_tight`, with :attr:`rate_margin`),
    else the plain one. A run whose whole reference is known (:meth:`preview_reference`; a
    simulation gives it) takes the weight of that reference from its first step; otherwise the
    weight is the plain one until a step's window is tight, and the rate-aware one from that step
    to the end of the run (:meth:`reset` starts with the plain one again). Both are on
    ``[x_N; u_{N-1}]`` (the plain one with zeros on ``u_{N-1}``), so that the QP's layout stays
    that of the run.

    **Failure policy.** A solve that raises, returns a non-success status, non-finite numbers,
    takes longer than ``time_budget`` (a backend without deadlines; one with them stops in time and
    returns its best feasible iterate, or a failure status) or fails the KKT check makes the step fall back, in
    this order: (1) the previous plan shifted by one step (``"fallback_shifted"``), while
    one is left; (2) the unconstrained square-root solution with its torque clipped to the
    limits (``"fallback_clipped"``). The step's ``status`` records which; a simulation
    counts them in ``fallbacks``.

    **Deadlines.** A backend with deadlines stopped by one returns its best iterate that satisfies
    the QP's equalities and hard rows. The step then compares it, by this step's QP objective, with
    the plan the fallback would apply (the shifted previous plan while one is left, else the clipped
    unconstrained solution), made a point of the same QP as the iterates are (its moves kept, the
    states by the dynamics rows, the least slacks: :meth:`~mpcarm.solvers.base.Backend.feasible_point`):
    when that point is feasible and its objective is lower, the step falls back to it (the fallback's
    status, ``fallback_reason`` ``"deadline: ..."``), else it uses the iterate. Without an iterate
    the step falls back as before. Either way ``deadline_reason`` says what was used, and the next
    solve is warm-started from the plan used with the last multipliers a solve returned (zeros
    before any), so that one stopped solve does not make every later one cold. With ``strict=True``
    the iterate is used without the comparison (no iterate raises, as any rejection).

    **Soft limits.** With ``limits.soft_mode = "exact"`` (the default) a step whose soft groups'
    slacks come out positive solves its hard version too (:mod:`mpcarm.control.soft`, a second
    builder and backend instance): where that is feasible and accepted the slacks' weights are
    raised above its multipliers, which makes its plan the soft QP's optimum, and the soft QP is
    solved again from it (``StepResult.soft_limits == "held"``); otherwise the soft plan bends the
    limit (``"bent"``). The step's ``solve`` time includes every solve; the time budget covers them.

    **Task-space constraints.** Each of ``limits.task`` (:mod:`mpcarm.control.task_space`: a plane,
    a keep-out sphere or box on a frame of the model) is one row per stage of the QP's task groups,
    its clearance linearised at the angles :meth:`linearisation_points` gives (the previous plan
    shifted, predicted from the step's state; the step's angles without a plan): the tangent plane
    of the region at the closest point, through the frame's Jacobian there. The frames are checked
    on the model at construction (a :class:`~mpcarm.ModelError` lists the model's frames).

    **Preparation.** numba compiles the controller's kernels on their first call (or loads them
    from its disk cache): :meth:`prepare` takes every path before the first step, so that no step
    of a run pays for it; :func:`mpcarm.simulation.simulate` calls it.

    **The input disturbance as a change of variables.** With ``c = B d`` and ``u_ref = -d`` the
    problem in ``v = u + d`` is the paper's problem without an affine term or an input target:
    ``x_{i+1} = A_i x_i + B_i v_i``, ``|Q_u v_i|^2``, the terminal cost on ``v_{N-1}``, torque
    rows ``M_i v_i + (g_i - M_i d)``, rate rows with ``u_prev + d`` as the previous move. The
    controller describes and solves that problem (``last_problem``, ``last_qp`` are in v; the
    shift is ``input_shift``) and returns the moves ``U = V - d``: the same minimiser, without
    the cost of the affine term in every formulation.
    """

    def __init__(
        self,
        arm: Arm | RobotModel,
        horizon: int = 20,
        Ts: float = 0.01,
        weights: Weights | None = None,
        solver: str = "qr",
        formulation: str = "auto",
        limits: LimitSettings | None = None,
        settings: SolverSettings | None = None,
        time_budget: float | None = None,
        strict: bool = False,
        check_kkt: bool = True,
        warm_start: bool = True,
        terminal: str = "auto",
        estimator: EstimatorSettings | None = None,
        terminal_tol: float = 1e-3,
        prediction: str = "frozen",
    ) -> None:
        self._config = dict(arm=arm, horizon=horizon, Ts=Ts, weights=weights, solver=solver, formulation=formulation,
                            limits=limits, settings=settings, time_budget=time_budget, strict=strict,
                            check_kkt=check_kkt, warm_start=warm_start, terminal=terminal, estimator=estimator,
                            terminal_tol=terminal_tol, prediction=prediction)  # (prepare's twin)
        if isinstance(arm, PaperArmModel):
            arm = arm.arm  # the paper's arm: its compiled path
        if isinstance(arm, Arm):
            model: RobotModel = PaperArmModel(arm)
        elif isinstance(arm, RobotModel):
            model, arm = arm, None
        else:
            raise ParameterError("arm", f"must be an Arm or a RobotModel, got {type(arm).__name__}", arm)
        horizon = _validate.horizon("horizon", horizon)
        Ts = _validate.sampling_period("Ts", Ts)
        if time_budget is not None:
            time_budget = _validate.seconds("time_budget", time_budget, lo=0.0, lo_open=True)
        if not isinstance(solver, str):
            raise ParameterError("solver", f"must be a backend name (str), got {solver!r}", solver)
        if limits is not None and not isinstance(limits, LimitSettings):
            raise ParameterError("limits", f"must be a LimitSettings, got {type(limits).__name__}", limits)
        if settings is not None and not isinstance(settings, SolverSettings):
            raise ParameterError("settings", f"must be a SolverSettings, got {type(settings).__name__}", settings)
        if not isinstance(formulation, str) or formulation not in ("auto",) + FORMULATIONS:
            raise ParameterError("formulation", f"must be 'auto', 'condensed' or 'sparse', got {formulation!r}",
                                 formulation)
        self.arm: Arm | None = arm
        """The paper's arm when the controller runs it (its compiled path), else None."""
        self.model = model
        """The controller's model (a :class:`~mpcarm.model.PaperArmModel` of :attr:`arm` for the paper's arm)."""
        self.nj = nj = model.nq
        self.nx = 2 * nj
        if arm is not None:  # the compiled kernels of the paper's arm
            self._terms = arm.terms
            self._stage_models = functools.partial(stage_models, arm.dynamics_data)
        else:
            self._terms = model.terms
            self._stage_models = functools.partial(model_stage_models, model)
        self.horizon = horizon
        self.Ts = Ts
        weights = weights if weights is not None else Weights()
        if not isinstance(weights, Weights):
            raise ParameterError("weights", "must be a Weights instance", weights)
        self.weights = weights.for_joints(nj)  # one number repeated; a vector of another length refused
        self.solver = solver
        self.limits = (limits if limits is not None else LimitSettings()).resolved(  # lengths checked there
            arm.params if arm is not None else model)
        self.time_budget = time_budget
        self.strict = bool(strict)
        self.check_kkt = bool(check_kkt)
        self.use_warm_start = bool(warm_start)
        self.backend: Backend = get_backend(solver, settings)
        self.constrained = self.backend.enforces_limits
        if self.constrained and self.backend.reads_problem:
            raise ParameterError("solver", f"{solver} reads the stage-wise problem and keeps the limits; the "
                                 "controller's acceptance check needs a QP, so it takes such a backend only "
                                 "without limits (like 'qr')", solver)
        groups = limit_groups(self.limits) if self.constrained else ()
        # task-space constraints (LimitSettings.task): their frames checked on the model, their QP order
        self.task_constraints = check_constraints(model, self.limits.task) if self.constrained else ()
        """The task-space constraints the QP enforces (``limits.task``; none for "qr")."""
        self._task_order = np.asarray(task_order(self.limits), dtype=np.int64) if self.task_constraints else None
        self.last_task_clearance: np.ndarray | None = None
        """The exact clearances (N, m; m) at the last step's linearisation points, in ``limits.task``'s order."""
        if estimator is not None and not isinstance(estimator, EstimatorSettings):
            raise ParameterError("estimator", f"must be an EstimatorSettings or None, got {type(estimator).__name__}",
                                 estimator)
        if estimator is not None and estimator.frame is not None and estimator.frame not in model.frame_names:
            raise ParameterError("estimator.frame", f"{estimator.frame!r} is not a frame of the controller's model; "
                                 f"its frames are: {', '.join(model.frame_names)}", estimator.frame)
        self.estimator_settings = estimator
        terminal = check_terminal(terminal)
        if terminal == "auto":
            terminal = "dare" if self.constrained else "none"
        self.terminal = terminal
        self.prediction = prediction = check_prediction(prediction)
        ltv = prediction == "ltv"
        if ltv and not self.constrained:
            raise ParameterError("prediction", f"'ltv' needs stages that differ, which {solver} does not take (it "
                                 "reads one model for every stage); use a constrained backend on the sparse "
                                 "formulation, e.g. solver='clarabel'", prediction)
        if ltv and formulation == "condensed":
            raise ParameterError("prediction", "'ltv' needs stages that differ, which the condensed formulation "
                                 "does not take; use formulation='sparse' (or 'auto')", prediction)
        self._r_du = rate_weight(self.weights, self.limits) if terminal == "dare" and self.constrained else None
        self.layout = Layout(self.horizon, self.Ts, self.weights.qy, self.weights.qu, groups,
                             terminal_cost=terminal == "dare", terminal_size=nj * (2 if self._r_du is None else 3))
        self.rate_margin = float(terminal_mod.RATE_MARGIN)
        """The factor of :func:`~mpcarm.control.terminal.rate_limit_tight` (``RATE_MARGIN`` at construction;
        ``inf``: the rate-aware weight from the first step, 0: never)."""
        self._terminal_tol = _validate.number("terminal_tol", terminal_tol, lower=0.0)
        self._terminal: TerminalWeight | None = None
        self._qr = self.backend if isinstance(self.backend, QRBackend) else QRBackend()  # the fallback's solver
        self.builder = None
        self.formulation = "condensed"  # of the qr path
        if self.constrained:
            if ltv:  # the only formulation that takes stages that differ
                self.formulation = "sparse"
            else:
                self.formulation = self.backend.preferred_formulation if formulation == "auto" else formulation
            if self.formulation not in self.backend.formulations:  # would fall back at every step
                raise ParameterError("formulation", f"{solver} solves the {' or '.join(self.backend.formulations)} "
                                     f"formulation only, not the {self.formulation} one; use formulation='auto'",
                                     formulation)
            poor = self.backend.poor_formulations.get(self.formulation)
            if poor:
                hint = ("prediction='ltv' needs it" if ltv else
                        f"formulation='auto' gives it the {self.backend.preferred_formulation} one")
                warnings.warn(f"{solver} on the {self.formulation} formulation: {poor}; {hint}",
                              FormulationWarning, stacklevel=2)
            self.builder = make_builder(self.formulation, self.layout, time_varying=ltv)
            self.builder.want_ls = self.backend.needs_square_root_form
            self.builder.want_dense = self.backend.uses_dense_form
        self._hard: soft.HardVersion | None = None  # the exact soft mode's hard version
        self._slack_tol = None
        if self.builder is not None and self.builder.ns:
            self._slack_tol = soft.slack_tolerance(self.builder)
            if self.limits.soft_mode == "exact":
                self._hard = soft.HardVersion(self.builder, solver, settings, self.builder.want_ls,
                                              self.builder.want_dense)
        self.prepared = False
        """True once :meth:`prepare` has run (the kernels stay compiled for the process; :meth:`reset` keeps it)."""
        self.prepare_time: float | None = None
        """Seconds the first :meth:`prepare` took (None before it)."""
        self.reset()

    def reset(self) -> None:
        """Forget the previous plan and solver state (a new run)."""
        self._set_up = False
        self._plan: np.ndarray | None = None  # (N, nj) remaining planned moves
        self._z: np.ndarray | None = None
        self._y: np.ndarray | None = None
        self._u_prev: np.ndarray | None = None
        self._y_last: np.ndarray | None = None  # the last multipliers a solve returned (a deadline's warm start)
        self.k = 0
        self.last_qp: QP | None = None
        self.last_problem: StageProblem | None = None
        self.estimator = (None if self.estimator_settings is None
                          else KalmanEstimator(self.Ts, self.estimator_settings))
        self.d_hat: np.ndarray | None = None
        self.input_shift: np.ndarray | None = None
        self.disturbance_offset: float | None = None
        """The static offset (m) of the controlled point the estimated disturbance would leave if ignored
        (:meth:`_material`; None before the significance test first engaged or without the test)."""
        self._disturbance_material = False
        self._offset_map: np.ndarray | None = None  # (nj, nj): d to the rest angles, while the gate is engaged
        self._zero_shift = np.zeros(self.nj)
        if self.layout.terminal_cost:  # (with r_du: the plain weight until the rate limit is tight)
            self._terminal = TerminalWeight(self.weights.qy, self.weights.qu, self._r_du, self._terminal_tol,
                                            rate_aware=False if self._r_du is not None else None)
        self._x_lin: np.ndarray | None = None  # "ltv": the states x_{k+1..k+N-1} the last plan predicted
        if self._hard is not None:
            self._hard.reset()
        self._hard_last = False  # the last step used the hard version's plan

    @property
    def terminal_weight(self) -> str:
        """The terminal weight the last step used: ``"none"``, ``"plain"`` (DARE) or ``"rate-aware"``."""
        if self._terminal is None:
            return "none"
        return "rate-aware" if self._terminal.rate_aware else "plain"

    def preview_reference(self, q: object) -> None:
        """Tell the controller the run's whole joint reference ahead, after :meth:`reset`.

        The terminal weight is then chosen for the run from its first step: the rate-aware one when
        the rate limit is tight against this reference (:func:`~mpcarm.control.terminal.rate_limit_tight`
        on all of it), else the plain one, which a later window can still find tight. Without a
        rate-aware terminal weight (no ``du_max``, ``terminal="none"``, "qr") it changes nothing.

        Parameters
        ----------
        q : array_like, shape (K, nj)
            The joint-angle references of consecutive steps (rad), e.g. ``JointReference.q``.
        """
        try:
            q = np.asarray(q, dtype=float)
        except (TypeError, ValueError) as exc:
            raise ParameterError("q", f"reference must be numbers of shape (K, {self.nj}), got {q!r}", q) from exc
        if q.ndim != 2 or q.shape[1] != self.nj or not _validate.all_finite(q):
            raise ParameterError("q", f"reference must be finite with shape (K, {self.nj}), got {q.shape}", q)
        term = self._terminal
        if term is not None and self._r_du is not None and not term.rate_aware:
            term.rate_aware = rate_limit_tight(q, self.limits.du_max, self.Ts, self.rate_margin)

    def check_inputs(self, x: object, w: object) -> tuple[np.ndarray, np.ndarray]:
        """Validate a state (nx,) and a reference window (N, nj)."""
        nj, nx = self.nj, self.nx
        if (type(x) is np.ndarray and type(w) is np.ndarray and x.dtype == np.float64 and w.dtype == np.float64
                and x.shape == (nx,) and w.shape == (self.horizon, nj) and x.flags.carray and w.flags.carray
                and _validate.all_finite(x, w)):
            return x, w  # (the controller's own arrays: one compiled check)
        # anything else as a C-ordered, writeable float64 copy: the kernels see the array types that
        # prepare() compiled for, whatever the caller's layout (a Fortran-ordered or read-only w)
        try:
            x = np.array(x, dtype=float, order="C")
        except (TypeError, ValueError) as exc:
            raise ParameterError("x", f"state must be {nx} finite numbers [q, qd], got {x!r}", x) from exc
        if x.shape != (nx,) or not _validate.all_finite(x):
            raise ParameterError("x", f"state must be {nx} finite numbers [q, qd], got shape {x.shape}", x)
        try:
            w = np.array(w, dtype=float, order="C")
        except (TypeError, ValueError) as exc:
            raise ParameterError("w", f"reference window must be numbers of shape ({self.horizon}, {nj})", w) from exc
        if w.shape != (self.horizon, nj) or not _validate.all_finite(w):
            raise ParameterError(
                "w", f"reference window must be finite with shape ({self.horizon}, {nj}), got {w.shape}", w
            )
        return x, w

    # -- preparation ---------------------------------------------------------------------
    def prepare(self, x: object | None = None, w: object | None = None) -> float:
        """Compile, or load from numba's disk cache, every kernel this controller's steps can call.

        The controller's compiled kernels (its model, the problem's blocks, the builder's gathers,
        the backend, the terminal cost, the estimator, the acceptance check, the fallback) are
        compiled by numba on their first call with each type signature, or loaded from its disk
        cache when an earlier process compiled them: without this call that happens inside the
        first steps that reach each path, which then take from tens of milliseconds (a warm
        cache) to a minute (a new joint count for the riccati kernels). ``prepare`` takes every
        compiled path the controller can take for its configuration before the first step, so
        that a run compiles nothing in its loop. It runs the steps on a private controller of
        the same configuration (a *twin*: the same model object, settings and array types), so
        this controller's state is not touched: a run after ``prepare()`` is bit for bit the run
        without it. On the twin:

        * three steps from ``x`` with the references ``w``: the first step (set-up, the terminal
          cost's DARE, the estimator's start) and the later ones (warm starts: riccati's
          active-set check and its polish, daqp's; the estimator's measurement update; the
          terminal weight's model test; with ``prediction="ltv"`` the stage models along the plan);
        * with an estimator of the input disturbance behind its gate, two steps with the
          estimate engaged (the plan in ``v = u + d``);
        * with soft limits in the exact mode, two steps through the hard version (its solve, the
          raised weights, the soft QP solved again from its plan; then its warm start);
        * with a backend that has deadlines and a time budget (or an iteration cap), a solve the
          deadline stops (the best iterate made feasible);
        * for a constrained backend, two steps whose solve fails: the fallbacks, the previous
          plan shifted and the clipped "qr" solution (the infeasibility tests are inside the
          solvers' own kernels, which the steps above compiled);
        * the input checks' path for arrays that are not C-ordered float64 (which are copied to
          C-ordered ones: the kernels see the types compiled here).

        Idempotent: a second call does nothing and returns 0. The kernels stay compiled for the
        process, so :meth:`reset` does not undo it, and a new controller of the same
        configuration finds them loaded (its own ``prepare`` then costs its twin's few steps,
        milliseconds to tens of milliseconds). The cost of the first call in a process is
        numba's: loading the cached kernels from disk, a few tenths of a second; on a machine
        (or a source tree) whose cache does not have them, compiling them: tens of seconds, and
        for the riccati kernels about a minute per new joint count
        (:func:`mpcarm.solvers._riccati.dims_for`). :func:`mpcarm.simulation.simulate` calls it
        before its loop and reports the time as ``prepare_s``.

        Parameters
        ----------
        x : array_like, shape (nx,), optional
            A state ``[q, qd]`` (rad, rad/s) to take the steps from: the run's first state is a
            good one. Default: the middle of the position limits (for a joint without both, 0
            within its one limit), at rest.
        w : array_like, shape (N, nj), optional
            Joint-angle references for those steps (rad). Default: ``x``'s angles held. Give
            both ``x`` and ``w`` or neither.

        Returns
        -------
        float
            Seconds spent (0.0 when the controller was already prepared); also kept in
            :attr:`prepare_time` (the first call's).

        Raises
        ------
        ParameterError
            ``x`` or ``w`` not as :meth:`step` takes them, or only one of them given.
        """
        if self.prepared:
            return 0.0
        t0 = time.perf_counter()
        if (x is None) != (w is None):
            raise ParameterError("x" if x is None else "w", "give both the state x and the references w to prepare "
                                 "from, or neither (the middle of the position limits, at rest)", None)
        if x is None:
            x, w = self._rest_point()
        x, w = self.check_inputs(x, w)
        _exercise(self._twin(), x, w)
        self.prepared = True
        self.prepare_time = time.perf_counter() - t0
        return self.prepare_time

    def _rest_point(self) -> tuple[np.ndarray, np.ndarray]:
        """``prepare``'s default: the middle of the position limits (0 where a side is missing), at rest; held."""
        lo, hi = np.asarray(self.limits.q_min, dtype=float), np.asarray(self.limits.q_max, dtype=float)
        q = np.where(np.isfinite(lo) & np.isfinite(hi), 0.5 * (lo + hi), np.clip(0.0, lo, hi))
        q = np.where(np.isfinite(q), q, 0.0)
        return np.concatenate([q, np.zeros(self.nj)]), np.tile(q, (self.horizon, 1))

    def _twin(self) -> MPC:
        """A controller of this configuration (the constructor's arguments; the public switches as they are now)."""
        with warnings.catch_warnings():  # (this controller's construction gave its warnings)
            warnings.simplefilter("ignore")
            twin = MPC(**self._config)
        twin.time_budget, twin.check_kkt, twin.use_warm_start = self.time_budget, self.check_kkt, self.use_warm_start
        twin.strict = False  # its forced failures fall back
        return twin

    # -- the step ------------------------------------------------------------------------
    def _material(self, x: np.ndarray, d: np.ndarray, E: np.ndarray, phi1: np.ndarray, phi2: np.ndarray) -> bool:
        """The estimator's materiality test (:class:`~mpcarm.control.estimation.EstimatorSettings` ``offset_tol``).

        Called while the significance test has the input disturbance engaged: True once the static
        offset of the controlled point that ``d`` would leave under the controller that ignores it
        (:func:`~mpcarm.control.estimation.static_offset_map`, of the model at the step the gate
        engaged, through the frame's Jacobian at the measured angles) reaches ``offset_tol``; it
        then stays True until the significance test releases the disturbance. True at once for the
        other disturbance models, ``offset_tol = 0`` or no frame.
        """
        s = self.estimator_settings
        if self._disturbance_material or s.disturbance != "input" or s.offset_tol == 0.0 or s.frame is None:
            return True
        nj = self.nj
        if self._offset_map is None:  # the model's rest-state map, solved once per engagement of the gate
            try:
                self._offset_map = static_offset_map(E, phi1, phi2, self.weights.qy, self.weights.qu)[:nj]
            except np.linalg.LinAlgError:  # no LQ law for these weights (qu = 0, ...): no test, d is used
                self._disturbance_material = True
                return True
        J = self.model.frame_jacobian(x[:nj], s.frame)[:3]
        self.disturbance_offset = float(np.linalg.norm(J @ (self._offset_map @ d)))
        self._disturbance_material = self.disturbance_offset >= s.offset_tol
        return self._disturbance_material

    def problem(self, x: np.ndarray, w: np.ndarray) -> StageProblem:
        """The stage-wise problem of a step at state x (nx,) with references w (N, nj): eq. (11), (13)-(16).

        With task-space constraints, their rows linearised along the prediction (:meth:`_task_rows`).
        """
        pb = self._problem(x, w)
        if self._task_order is not None:
            self._task_rows(pb)
        return pb

    def linearisation_points(self, pb: StageProblem) -> np.ndarray:
        """The joint angles (N, nj) the task-space rows of a step are linearised at.

        The previous step's plan shifted by one step (its last move repeated), predicted from this
        step's state with this step's model; the step's state ``q_k`` for every stage when there is no
        plan (the first step of a run, after the clipped fallback).
        """
        if self._plan is None:
            return np.tile(pb.x0[:self.nj], (self.horizon, 1))
        U = np.concatenate([self._plan[1:], self._plan[-1:]]).ravel()
        return self._predict(pb, self._moves(U, sign=1.0))

    def _task_rows(self, pb: StageProblem) -> None:
        """Set the problem's ``task_rows``, ``task_lower`` (:mod:`mpcarm.control.task_space`, "row i")."""
        Qbar = self.linearisation_points(pb)
        C, lower, d = linearised_rows(self.model, self.task_constraints, Qbar)
        self.last_task_clearance = d
        order = self._task_order
        pb.task_rows = np.ascontiguousarray(C[:, order])
        pb.task_lower = np.ascontiguousarray(lower[:, order])

    def _problem(self, x: np.ndarray, w: np.ndarray) -> StageProblem:
        nj = self.nj
        M, N, g = self._terms(x[:nj], x[nj:])
        if not _validate.all_finite(M, N, g):
            raise ParameterError("x", "the dynamics at this state overflow (joint speeds far too large?); "
                                 "check the measured state", x)
        _, K, info = lapack.dposv(M, N)
        if info != 0:
            raise np.linalg.LinAlgError(f"mass matrix is not positive definite (dposv info={info})")
        if not _validate.all_finite(K):  # M^-1 N overflows at absurd speeds (its discretisation would not end)
            raise ParameterError("x", "the dynamics at this state overflow (joint speeds far too large?); "
                                 "check the measured state", x)
        E, phi1, phi2 = _kernel.zoh_blocks(-K, self.Ts)
        term = self._terminal
        if term is not None and self._r_du is not None and not term.rate_aware:  # the rule, until it holds
            term.rate_aware = rate_limit_tight(w, self.limits.du_max, self.Ts, self.rate_margin)
        shift = None
        g_plan = g
        if self.estimator is not None:  # plan from the estimate (the model at the measured state)
            x_hat, d, g_hat = self.estimator.correct_step(x, E, phi1, phi2, M, g, K=K)  # tau = M v + (g - M d)
            self.d_hat = d  # (a read-only view of this step's estimate)
            if not self.estimator.engaged:  # released (or not yet engaged): the materiality test starts again
                self._disturbance_material = False
                self._offset_map = None
            if self.estimator.engaged and self._material(x, d, E, phi1, phi2):  # (else the measurement, as
                x, g_plan = x_hat, g_hat                                          # without the estimator)
                if self.estimator_settings.disturbance == "input":
                    shift = d  # plan in v = u + d (the class docstring)
                elif self.estimator_settings.disturbance == "output":
                    w = w - d  # the model's angles plus the offset follow w
        self.input_shift = shift
        u_prev = self._u_prev if shift is None or self._u_prev is None else self._u_prev + shift
        if self._x_lin is not None:  # "ltv" with a previous plan (it shifts every stage's g itself)
            return self._ltv_problem(x, w, E, phi1, phi2, M, g, u_prev)
        g = g_plan
        P_N = self._terminal(E, phi1, phi2) if self._terminal is not None else None
        x_N_ref = None
        if P_N is not None and self.horizon > 1:  # the reference's own speed at the horizon's end
            x_N_ref = np.concatenate([w[-1], (w[-1] - w[-2]) / self.Ts])
        return StageProblem.frozen(self.layout, x, w, E, phi1, phi2, M, g, u_prev=u_prev, P_N=P_N, x_N_ref=x_N_ref,
                                   P_N_root=None if P_N is None else self._terminal.root)

    def _ltv_problem(self, x: np.ndarray, w: np.ndarray, E: np.ndarray, phi1: np.ndarray, phi2: np.ndarray,
                     M: np.ndarray, g: np.ndarray, u_prev: np.ndarray | None) -> StageProblem:
        """The "ltv" problem: stage 0 at x (the frozen model's blocks), stage i at the last plan's x_{k+i}."""
        n = self.horizon
        nj = self.nj
        Es, F1, F2, Ms = (np.empty((n, nj, nj)) for _ in range(4))
        gs = np.empty((n, nj))
        Es[0], F1[0], F2[0], Ms[0], gs[0] = E, phi1, phi2, M, g
        self._stage_models(self._x_lin, self.Ts, (Es[1:], F1[1:], F2[1:], Ms[1:], gs[1:]))
        if self.input_shift is not None:  # every stage's torque rows in v = u + d
            gs -= Ms @ self.input_shift
        # the cost-to-go of the last stage's model
        P_N = self._terminal(Es[-1], F1[-1], F2[-1]) if self._terminal is not None else None
        x_N_ref = None
        if P_N is not None and n > 1:
            x_N_ref = np.concatenate([w[-1], (w[-1] - w[-2]) / self.Ts])
        return StageProblem(layout=self.layout, x0=x, w=w, E=Es, phi1=F1, phi2=F2, M=Ms, g=gs, u_prev=u_prev,
                            time_invariant=False, P_N=P_N, x_N_ref=x_N_ref,
                            P_N_root=None if P_N is None else self._terminal.root)

    def step(self, x: object, w: object) -> StepResult:
        """One control step.

        Parameters
        ----------
        x : array_like, shape (nx,)
            Measured state ``[q, qd]`` (rad, rad/s).
        w : array_like, shape (N, nj)
            Joint-angle references for steps k+1..k+N (rad).
        """
        t0 = time.perf_counter()
        x, w = self.check_inputs(x, w)
        pb = self.problem(x, w)
        self.last_problem = pb
        t1 = time.perf_counter()
        res = self._step_qp(pb, t0, t1) if self.constrained else self._step_qr(pb, t0, t1)
        if not _validate.all_finite(res.tau, res.U, res.Y):
            raise ParameterError("x", "the step gives non-finite torques or predictions at this state (joint "
                                 "speeds far too large?); check the measured state and its units (rad, rad/s)", x)
        self._u_prev = res.u.copy()
        if self.estimator is not None:  # the time update with the move the saturated actuators apply
            pb = self.last_problem  # (anti-windup: else saturation looks like a disturbance)
            self.estimator.predict_applied(res.u, res.tau, pb.M[0], pb.g[0], self.limits.tau_max,
                                           self._zero_shift if self.input_shift is None else self.input_shift,
                                           pb.E[0], pb.phi1[0], pb.phi2[0])
        res.timings["total"] = time.perf_counter() - t0  # the whole step (checks, time update)
        self.k += 1
        return res

    def _moves(self, V: np.ndarray, sign: float = -1.0) -> np.ndarray:
        """The moves ``U = V - d`` (N nj,) of a plan V in the problem's variables (input disturbance d).

        ``sign=+1`` maps back: the plan ``V = U + d`` of moves U.
        """
        if self.input_shift is None:
            return V
        return (V.reshape(self.horizon, self.nj) + sign * self.input_shift).ravel()

    def _predict(self, pb: StageProblem, U: np.ndarray) -> np.ndarray:
        """Predicted outputs (N, nj) of the plan U (N nj,): ``F x + G U`` (eq. 23-24)."""
        if not pb.time_invariant:
            return pb.simulate(U)[:, :self.nj]
        _, Hq, _, _ = pb.markov()
        Fx, _ = pb.free_response(speeds=False)
        return (Fx + qp_kernel.forced_response(Hq, U)).reshape(self.horizon, self.nj)

    def _step_qr(self, pb: StageProblem, t0: float, t1: float) -> StepResult:
        pb.markov()  # eq. (23)-(24): the build
        pb.free_response(speeds=False)
        t2 = time.perf_counter()
        self.backend.update(pb)  # "qr" (or "lqr": the same minimiser)
        sol = self.backend.solve()  # eq. (27)-(28)
        t3 = time.perf_counter()
        V = sol.x
        if pb.time_invariant:  # tau (eq. 15), Y (eq. 24) and U = V - d in one call (V: this solve's own)
            _, Hq, _, _ = pb.markov()
            Fx, _ = pb.free_response(speeds=False)
            shift = self.input_shift
            tau, Y = _kernel.plan_outputs(pb.M[0], pb.g[0], V, Fx, Hq,
                                          self._zero_shift if shift is None else shift, shift is not None)
            U = V
        else:
            tau = pb.M[0] @ V[:self.nj] + pb.g[0]  # eq. (15)
            Y = self._predict(pb, V)
            U = self._moves(V)
        u = U[:self.nj]
        t4 = time.perf_counter()
        timings = {"model": t1 - t0, "build": t2 - t1, "solve": t3 - t2, "total": t4 - t0}
        self._plan = U.reshape(self.horizon, self.nj)
        return StepResult(tau=tau, u=u, U=self._plan.copy(), Y=Y, cost=sol.obj, c_z=getattr(sol.raw, "c_z", None),
                          timings=timings, iterations=1)

    def _shifted(self, z: np.ndarray) -> np.ndarray:
        """The previous QP solution shifted by one step (warm start)."""
        b = self.builder
        out = z.copy()
        U = z[b.u_off:b.s_off].reshape(self.horizon, self.nj)
        out[b.u_off:b.s_off] = np.concatenate([U[1:], U[-1:]]).ravel()
        if b.formulation == "sparse":
            X = z[b.x_off:b.u_off].reshape(self.horizon, self.nx)
            out[b.x_off:b.u_off] = np.concatenate([X[1:], X[-1:]]).ravel()
        return out

    def _solve(self, qp: QP, warm: tuple[np.ndarray, np.ndarray | None] | None = None,
               budget: float | None = None) -> tuple[object, Rejection | None]:
        """Set up or update the backend, warm-start it (from ``warm``, else the shifted last solution), solve, check.

        ``budget``: the seconds this solve may take (default ``time_budget``).
        """
        budget = self.time_budget if budget is None else budget
        backend = self.backend
        try:
            if not self._set_up:
                backend.setup(qp)
                self._set_up = True
            else:
                backend.update(qp)
                if backend.supports_warm_start:
                    if warm is not None and self.use_warm_start:
                        backend.warm_start(*warm)
                    elif self.use_warm_start and self._z is not None:
                        backend.warm_start(self._shifted(self._z), self._y)
                    elif not self.use_warm_start:  # a true cold start (solvers keep their last iterate)
                        backend.warm_start(np.zeros(qp.n), np.zeros(qp.m))
            return safeguard.timed_solve(backend, qp, budget, self.check_kkt)
        except Exception as exc:  # noqa: BLE001 - any solver failure falls back, never stops the run
            self._set_up = False  # set up again at the next step
            return None, safeguard.exception_rejection(exc)  # whatever the backend returned is not used

    def _exact_soft(self, pb: StageProblem, qp: QP, sol: Solution, t_solve: float) -> tuple[Solution, str, str]:
        """The exact soft mode on an accepted soft solution: ``(solution used, soft_limits, soft_detail)``."""
        hv = self._hard
        if not hv.bends(qp, sol.x):
            self._hard_last = False
            return sol, "", ""
        if sol.deadline:  # a deadline's best iterate is used as it is (its slacks are those of an unconverged point)
            self._hard_last = False
            return sol, soft.BENT, "a deadline stopped the solve: the hard version not tried"
        left = None
        if self.time_budget is not None:
            left = self.time_budget - (time.perf_counter() - t_solve)
            if left <= 0:
                self._hard_last = False
                return sol, soft.BENT, "no time left for the hard version"
        if self._hard_last and hv.last is not None and self.use_warm_start:
            warm = (self._shifted(hv.last[0]), hv.last[1])  # the shifted previous hard plan
        else:
            warm = hv.warm_from_soft(sol.x, sol.y) if self.use_warm_start else None
        hqp, hsol, rej = hv.solve(pb, warm, left, self.check_kkt)
        if rej is not None:  # the limits cannot all be kept: the soft plan, and the base weights from now on
            self._hard_last = False
            hv.lower_weights()
            return sol, soft.BENT, f"hard version: {rej.detail}"
        self._hard_last = True
        hv.raise_weights(hsol.y, qp)  # the soft QP's optimum is now the hard plan
        z, y = hv.lift(qp, hsol.x, hsol.y)
        parts = [sol, hsol]
        left = None if self.time_budget is None else self.time_budget - (time.perf_counter() - t_solve)
        if hsol.y is not None and (left is None or left > 0):
            # the soft QP at the raised weights, from the lifted point: the step's plan by the step's own solver
            again, rej2 = self._solve(qp, warm=(z, y), budget=left)
            # (a deadline's iterate worse than the lifted hard plan, which is feasible, is not used)
            worse = rej2 is None and again.deadline and again.obj > float(0.5 * z @ qp.hess_dot(z) + qp.q @ z)
            if rej2 is None and not worse:
                parts.append(again)
                z, y = again.x, again.y
        it = None if all(p.iterations is None for p in parts) else sum(p.iterations or 0 for p in parts)
        used = Solution(status=parts[-1].status, x=z, y=y, obj=float(0.5 * z @ qp.hess_dot(z) + qp.q @ z),
                        iterations=it, setup_time=sum(p.setup_time for p in parts),
                        solve_time=sum(p.solve_time for p in parts),
                        raw={"soft": sol.raw, "hard": hsol.raw, "again": parts[2].raw if len(parts) > 2 else None},
                        deadline=parts[-1].deadline)
        return used, soft.HELD, ""

    def _step_qp(self, pb: StageProblem, t0: float, t1: float) -> StepResult:
        qp = self.builder.update(pb)
        self.last_qp = qp
        t2 = time.perf_counter()
        sol, rejection = self._solve(qp)
        deadline_reason, plan, point = "", None, None
        if sol is not None and sol.deadline:  # a deadline stopped the solve: the iterate or the fallback's plan
            rejection, deadline_reason, plan, point = self._deadline_rule(pb, qp, sol, rejection)
        soft_limits, soft_detail = "", ""
        if rejection is None and self._hard is not None:
            sol, soft_limits, soft_detail = self._exact_soft(pb, qp, sol, t2)
        elif rejection is None and self._slack_tol is not None and np.any(soft.slacks(qp, sol.x) > self._slack_tol):
            soft_limits = soft.BENT
        t3 = time.perf_counter()
        if rejection is not None and self.strict:
            safeguard.raise_for(rejection, self.solver, self.k)
        if rejection is None:
            z = sol.x
            V = qp.inputs(z)
            self._z, self._y = z, sol.y
            if sol.y is not None:
                self._y_last = sol.y
            status = sol.status.value
            cost = qp.objective(z)
            if self.prediction == "ltv":  # the plan's states x_{k+1..k+N} (sparse: e_i + [w_i; 0])
                X = z[self.builder.x_off:self.builder.u_off].reshape(self.horizon, self.nx).copy()
                X[:, :self.nj] += pb.w
                self._x_lin = X[1:]
                Y = X[:, :self.nj]
        else:
            status, V = self._fallback(pb, plan)
            self._z, self._y = None, None
            self._hard_last = False
            self._x_lin = None  # the frozen model at the next step
        if deadline_reason and self.use_warm_start:  # the next solve warm: from the plan used, the last multipliers
            self._z = sol.x if rejection is None else point.x
            self._y = self._y_last if self._y_last is not None else _bound_signs(qp, self._z)
        nj = self.nj
        tau = pb.M[0] @ V[:nj] + pb.g[0]
        if self.prediction != "ltv" or rejection is not None:
            Y = self._predict(pb, V)
        if rejection is not None:
            cost = pb.cost(V)
        U = self._moves(V)
        if rejection is None:
            self._plan = U.reshape(self.horizon, nj)
        u = U[:nj]
        t4 = time.perf_counter()
        timings = {"model": t1 - t0, "build": t2 - t1, "solve": t3 - t2, "total": t4 - t0}
        return StepResult(
            tau=tau, u=u.copy(), U=U.reshape(self.horizon, nj).copy(), Y=Y, cost=cost, c_z=None, timings=timings,
            status=status, solver_status=sol.status.value if sol is not None else "exception",
            iterations=sol.iterations if sol is not None else None,
            fallback_reason="" if rejection is None else rejection.detail,
            deadline_reason=deadline_reason or (sol.deadline if rejection is None else ""),
            soft_limits=soft_limits, soft_detail=soft_detail,
        )

    def _deadline_rule(self, pb: StageProblem, qp: QP, sol: Solution, rejection: Rejection | None
                       ) -> tuple[Rejection | None, str, tuple, object]:
        """A solve a deadline stopped: its best feasible iterate, or the fallback's plan where that is better.

        The class docstring, Notes, "Deadlines". Returns ``(rejection, deadline_reason, the fallback's
        plan (for :meth:`_fallback`), that plan as a point of the QP (a FeasiblePoint))``; the rejection
        is the solve's own (no iterate), one of kind ``deadline`` (the fallback's plan is better) or None
        (the iterate is used).
        """
        if self.strict:  # (a rejection raises)
            return rejection, f"{sol.deadline}; the iterate used (strict: not compared with the fallback)", None, None
        plan = self._fallback_plan(pb)
        kind, V, _ = plan
        what = "the shifted previous plan" if kind == FALLBACK_SHIFTED else "the clipped unconstrained plan"
        z = np.zeros(qp.n)
        z[qp.u_slice] = V / qp.u_scale
        point = self.backend.feasible_point(z)
        if rejection is not None:  # no iterate (or it failed the acceptance check): the fallback, as before
            return rejection, f"{sol.deadline}; the fallback's plan used ({what})", plan, point

        def J(obj: float) -> str:  # the QP's criterion J (scaled, with its constant)
            return f"{qp.scale * obj + qp.constant:.6g}"

        if point.feasible and point.objective < sol.obj:
            detail = f"objective {J(point.objective)} < {J(sol.obj)} of the best feasible iterate"
            return (Rejection(Kind.DEADLINE, f"deadline: {what} is better ({detail})", sol.status.value),
                    f"{sol.deadline}; the fallback's plan used ({what}: {detail})", plan, point)
        if point.feasible:
            note = f"objective {J(sol.obj)} <= {J(point.objective)} of {what}"
        else:
            note = f"{what} is not feasible for this QP (its hard rows violated by {point.violation:.3g})"
        return None, f"{sol.deadline}; the iterate used ({note})", plan, point

    def _fallback_plan(self, pb: StageProblem) -> tuple[str, np.ndarray, np.ndarray | None]:
        """The plan the fallback would apply, without applying it: ``(status, V, the plan left after it)``.

        The documented order: the shifted previous plan while one is left, then the clipped unconstrained
        solution. V is in the problem's variables (``V = U + d``, :meth:`_moves`).
        """
        shifted = safeguard.shifted_plan(self._plan, self.horizon)
        if shifted is not None:
            U, rest = shifted
            return FALLBACK_SHIFTED, self._moves(U, sign=1.0), rest
        self._qr.update(pb if pb.time_invariant else pb.first_stage_frozen())
        U = self._qr.solve().x.reshape(self.horizon, self.nj)
        U = safeguard.clip_first_move(U, pb.M[0], pb.g[0], self.limits.tau_max)
        return FALLBACK_CLIPPED, U.ravel(), None

    def _fallback(self, pb: StageProblem, plan: tuple | None = None) -> tuple[str, np.ndarray]:
        """The documented fallback order: shifted previous plan, then clipped unconstrained.

        Returns the plan in the problem's variables (``V = U + d``, :meth:`_moves`); ``plan``: the one
        :meth:`_fallback_plan` gave for this step (else it is made here).
        """
        status, V, self._plan = self._fallback_plan(pb) if plan is None else plan
        return status, V


def _failed_solve() -> Solution:
    """A solve that failed (:func:`_exercise`'s fallbacks)."""
    return Solution(status=Status.ERROR, raw={"reason": "MPC.prepare: a failure on purpose"})


def _exercise(c: MPC, x: np.ndarray, w: np.ndarray) -> None:
    """Take the compiled paths of :meth:`MPC.prepare` on the controller ``c`` (a twin: its state is spent)."""
    c.check_inputs(x.tolist(), w.tolist())  # the copying path of the input checks
    for _ in range(3):  # the first step; warm ones; a warm one from a warm one
        c.step(x, w)
    est = c.estimator
    if est is not None and not est.engaged:  # the gate closed: the steps with the estimate engaged
        thresholds = est.engage_threshold, est.release_threshold
        est.engage_threshold = est.release_threshold = -np.inf
        for i in range(3):  # the materiality test's (its DARE); then the plan from the estimate, twice
            c._disturbance_material = i > 0
            c.step(x, w)
        est.engage_threshold, est.release_threshold = thresholds
    if c._hard is not None:  # the exact soft mode's hard version, as if every soft solve bent a limit
        tolerance = c._hard.tolerance
        c._hard.tolerance = np.full_like(tolerance, -np.inf)
        for _ in range(2):  # from the soft plan; from the previous hard plan
            c.step(x, w)
        c._hard.tolerance = tolerance
    if not c.constrained:
        return
    backend = c.backend
    if backend.supports_deadline and (c.time_budget is not None
                                      or backend.settings.options.get("deadline_iterations") is not None):
        budget = c.time_budget
        c.time_budget = 1e-12  # stopped after its first iteration
        c._z = None  # a cold solve (a warm start's active-set check ignores the deadline)
        c.step(x, w)
        c.time_budget = budget
        c.step(x, w)
    solve = backend.solve
    backend.solve = _failed_solve  # type: ignore[method-assign]
    try:
        if c._plan is None:
            c.step(x, w)  # (a plan to shift)
        c.step(x, w)  # the previous plan shifted
        c._plan = None
        c.step(x, w)  # the clipped unconstrained solution
    finally:
        backend.solve = solve  # type: ignore[method-assign]
