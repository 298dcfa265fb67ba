"""Closed-loop simulation: reference, controller, saturated actuators, nonlinear plant."""

from __future__ import annotations

import dataclasses
import json
import os
import platform
import time
from dataclasses import dataclass, field
from pathlib import Path as FsPath
from typing import Any

import numpy as np

from mpcarm.control.estimation import EstimatorSettings
from mpcarm.control.mpc import MPC
from mpcarm.control.settings import LimitSettings
from mpcarm.control.task_space import BINDING_TOL, check_start_and_goal, clearances, constraint_names
from mpcarm.exceptions import ParameterError, PathError, SimulationError, SolverNotFound
from mpcarm.problem import Problem
from mpcarm.references import JointReference
from mpcarm.simulation import divergence
from mpcarm.simulation.plant import Plant, make_plant
from mpcarm.solvers import Status

BEND_TOLERANCE = {"velocity": 1e-3, "position": 1e-3, "du": 1e-6}
"""What counts as a bent soft limit in :meth:`SimulationResult.soft_limit_bends`: rad/s, rad, rad/s^2 per step
past the limit the QP enforces."""
BEND_UNITS = {"velocity": "rad/s", "position": "rad", "du": "rad/s^2 per step"}


def _polyline_distance(points: np.ndarray, curve: np.ndarray) -> np.ndarray:
    """Distance (m) of each point (K, 3) from the polyline through ``curve`` (M, 3), M >= 1."""
    a, b = curve[:-1], curve[1:]
    if len(a) == 0:
        return np.linalg.norm(points - curve[0], axis=1)
    ab = b - a
    out = np.empty(len(points))
    denom = np.maximum(np.einsum("ij,ij->i", ab, ab), 1e-300)
    for k, p in enumerate(points):  # K x M: fine for runs of a few thousand samples
        s = np.clip(np.einsum("ij,ij->i", p - a, ab) / denom, 0.0, 1.0)
        out[k] = np.min(np.linalg.norm(a + s[:, None] * ab - p, axis=1))
    return out


def _atomic_write(path: FsPath, write: Any) -> None:
    """Write through a temporary file in the same folder, then rename over ``path``."""
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        write(tmp)
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()


@dataclass
class SimulationResult:
    """Everything a closed-loop run produced.

    Arrays have K + 1 samples for states (t = 0 .. K Ts) and K for per-step quantities; nj is the
    arm's number of joints.

    Attributes
    ----------
    problem : Problem
    solver : str
    t : numpy.ndarray, shape (K + 1,)
        Time (s).
    q, qd : numpy.ndarray, shape (K + 1, nj)
        Plant joint angles (rad) and speeds (rad/s).
    q_ref, qd_ref : numpy.ndarray, shape (K + 1, nj)
        Joint references.
    y, y_ref : numpy.ndarray, shape (K + 1, 5)
        Operation coordinates of the operating point, actual and reference.
    tau_planned, tau_applied : numpy.ndarray, shape (K, nj)
        Controller torque before and after actuator saturation (N m).
    step_times : numpy.ndarray, shape (K, 4)
        Controller timings (s): model, build, solve, total.
    status : numpy.ndarray of str, shape (K,)
        Controller status per step.
    cost : numpy.ndarray, shape (K,)
    integration_error : numpy.ndarray, shape (K,)
        Estimated local RK4 error per step (inf-norm of the state).
    reference : JointReference
    u : numpy.ndarray, shape (K, nj)
        The applied moves (the first move of each step's plan, rad/s^2), which the rate limit bounds.
    soft_limits : numpy.ndarray of str, shape (K,)
        Per step ``StepResult.soft_limits``: ``""``, ``"held"`` or ``"bent"`` (:mod:`mpcarm.control.soft`).
    rotation, rotation_ref : numpy.ndarray or None, shape (K + 1, 3, 3)
        A URDF arm's controlled frame: its orientation, actual and reference (None for the
        paper's arm, whose ``y`` holds its two tool angles). For a URDF arm ``y`` and ``y_ref``
        are the frame's position (K + 1, 3).
    plant : str
        The simulated arm: ``"rk4"`` (the model's dynamics by RK4) or ``"mujoco"``.
    prepare_time : float
        Seconds spent before the first step compiling or loading the run's kernels
        (:meth:`mpcarm.control.MPC.prepare`, the plant's); not in ``step_times``. 0 when the run
        was not prepared (``simulate(..., prepare=False)``).
    terminal : str
        The terminal weight of the run's last step (:attr:`mpcarm.control.mpc.MPC.terminal_weight`):
        ``"none"``, ``"plain"`` or ``"rate-aware"``.
    """

    problem: Problem
    solver: str
    horizon: int
    t: np.ndarray
    q: np.ndarray
    qd: np.ndarray
    q_ref: np.ndarray
    qd_ref: np.ndarray
    y: np.ndarray
    y_ref: np.ndarray
    tau_planned: np.ndarray
    tau_applied: np.ndarray
    step_times: np.ndarray
    status: np.ndarray
    cost: np.ndarray
    integration_error: np.ndarray
    reference: JointReference
    limits: LimitSettings
    wall_time: float = 0.0
    fallbacks: int = 0
    deadline_stops: int = 0
    iterations: np.ndarray | None = None
    formulation: str = "condensed"
    qps: list = field(default_factory=list)
    extra: dict[str, Any] = field(default_factory=dict)
    diverged: dict[str, Any] | None = None
    u: np.ndarray | None = None
    soft_limits: np.ndarray | None = None
    rotation: np.ndarray | None = None
    rotation_ref: np.ndarray | None = None
    plant: str = "rk4"
    prepare_time: float = 0.0
    terminal: str = "none"
    _task_clearances: np.ndarray | None = field(default=None, init=False, repr=False, compare=False)

    TIMING_PARTS = ("model", "build", "solve", "total")

    # -- metrics ------------------------------------------------------------------------
    def cartesian_error(self) -> np.ndarray:
        """Distance of the operating point from its reference (m), shape (K + 1,)."""
        return np.linalg.norm(self.y[:, :3] - self.y_ref[:, :3], axis=1)

    def orientation_error(self) -> np.ndarray | None:
        """Angle between the controlled frame's orientation and its reference (rad), shape (K + 1,).

        The angle of ``R_ref^T R`` (the geodesic distance on SO(3)); None for the paper's arm.
        """
        if self.rotation is None or self.rotation_ref is None:
            return None
        rel = np.einsum("kji,kjl->kil", self.rotation_ref, self.rotation)
        cos = np.clip((np.trace(rel, axis1=1, axis2=2) - 1.0) / 2.0, -1.0, 1.0)
        sin = np.linalg.norm(np.stack([rel[:, 2, 1] - rel[:, 1, 2], rel[:, 0, 2] - rel[:, 2, 0],
                                       rel[:, 1, 0] - rel[:, 0, 1]], axis=1), axis=1) / 2.0
        return np.arctan2(sin, cos)  # accurate at small angles, unlike arccos

    def path_deviation(self) -> np.ndarray:
        """Distance of the operating point from the geometric path (m), shape (K + 1,).

        The distance to the nearest point of the path's lines and arcs
        (:meth:`mpcarm.references.Path.distance`), whatever the timing: a controller that
        lags its reference but stays on the path has a small deviation.
        """
        path = self.problem.path
        if hasattr(path, "distance"):
            return path.distance(self.y[:, :3])
        return _polyline_distance(self.y[:, :3], self.reference.y[:, :3])  # a joint path: its tool curve

    def _path_end(self) -> np.ndarray:
        """Where the path ends (m): its last point, or for a joint path the reference's last tool position."""
        end = getattr(self.problem.path, "end", None)
        return np.asarray(end)[:3] if end is not None else self.reference.y[-1, :3]

    def limit_excess(self) -> dict[str, np.ndarray]:
        """Per step and joint, how far each soft-capable quantity is past the limit the QP enforces.

        ``velocity``, ``position`` (K + 1, nj): the plant's speeds and angles against the QP's backed-off
        bounds (:meth:`LimitSettings.qp_state_bounds`); ``du`` (K - 1, nj), when a rate limit is set: the
        applied moves' change per step against ``du_max`` (the first move of a run has no bound).
        Positive means past it, rad/s, rad, rad/s^2 per step.
        """
        lim = self.limits
        qd_max, q_min, q_max = lim.qp_state_bounds()
        out = {"velocity": np.abs(self.qd) - qd_max, "position": np.maximum(self.q - q_max, q_min - self.q)}
        if lim.du_max is not None and self.u is not None:
            out["du"] = np.abs(np.diff(self.u, axis=0)) - lim.du_max
        return out

    def task_clearances(self) -> np.ndarray | None:
        """The task-space constraints' exact clearances along the plant's angles (m), shape (K + 1, m).

        Column j is constraint j of ``problem.limits.task`` (:func:`mpcarm.control.task_space.clearances`:
        the signed distance of its point to its region, negative inside); None without constraints.
        """
        task = self.problem.limits.task
        if not task:
            return None
        if self._task_clearances is None:
            self._task_clearances = clearances(self.problem.controller_model(), task, self.q)
        return self._task_clearances

    def task_binding(self, tol: float = BINDING_TOL) -> np.ndarray | None:
        """Where each task-space constraint binds (its clearance within ``tol`` m of its margin), (K + 1, m) bool."""
        d = self.task_clearances()
        if d is None:
            return None
        return d <= np.array([c.margin for c in self.problem.limits.task]) + tol

    def soft_limit_bends(self) -> list[dict[str, Any]]:
        """The soft limits the run bent: per soft group and joint past :data:`BEND_TOLERANCE` (:meth:`limit_excess`).

        Each entry: ``group``, ``joint`` (1..nj), ``max_excess`` and its ``unit``, ``duration_s`` (the
        steps past the tolerance times Ts), ``first_s`` (the time of the first).
        """
        lim = self.limits
        out = []
        for group, exc in self.limit_excess().items():
            if not lim.soft.get(group, False) or group not in lim.enabled():
                continue
            tol = BEND_TOLERANCE[group]
            t = self.t[:len(exc)] if group != "du" else self.t[1:len(exc) + 1]
            for j in range(exc.shape[1]):
                over = exc[:, j] > tol
                if np.any(over):
                    out.append({"group": group, "joint": j + 1, "max_excess": float(np.max(exc[:, j])),
                                "unit": BEND_UNITS[group], "duration_s": float(np.sum(over) * self.problem.Ts),
                                "first_s": float(t[np.argmax(over)])})
        return out

    def summary(self) -> dict[str, Any]:
        """The run in numbers; the keys are documented in ``docs/simulation.md``."""
        e_cart = self.cartesian_error()
        e_rot = self.orientation_error()
        e_path = self.path_deviation()
        ref = self.reference
        e_joint = self.q - self.q_ref
        lim = self.limits
        step_ms = self.step_times[:, 3] * 1e3
        tau_excess = np.max(np.abs(self.tau_planned) - lim.tau_max)
        qd_excess = np.max(np.abs(self.qd) - lim.qd_max)
        q_excess = np.max(np.maximum(self.q - lim.q_max, lim.q_min - self.q))
        parts = {
            name: {"median": float(np.median(self.step_times[:, i]) * 1e3),
                   "p99": float(np.percentile(self.step_times[:, i], 99) * 1e3)}
            for i, name in enumerate(self.TIMING_PARTS)
        }
        statuses, counts = np.unique(self.status, return_counts=True)
        return {
            "problem": self.problem.name,
            "problem_file": None if self.problem.source is None else str(FsPath(self.problem.source).resolve()),
            "solver": self.solver,
            "formulation": {"qr": "square-root", "lqr": "riccati-recursion"}.get(self.solver, self.formulation),
            "terminal": self.terminal,
            "horizon": self.horizon,
            "Ts": self.problem.Ts,
            "point": self.problem.point,
            "robot": "paper arm" if self.problem.robot is None else self.problem.robot.name,
            "joints": int(self.q.shape[1]),
            "plant": self.plant,
            "steps": int(len(self.t) - 1),
            "duration_s": float(self.t[-1]),
            "cartesian_rms_mm": float(np.sqrt(np.mean(e_cart**2)) * 1e3),
            "cartesian_max_mm": float(np.max(e_cart) * 1e3),
            "orientation_rms_mrad": None if e_rot is None else float(np.sqrt(np.mean(e_rot**2)) * 1e3),
            "orientation_max_mrad": None if e_rot is None else float(np.max(e_rot) * 1e3),
            "path_deviation_max_mm": float(np.max(e_path) * 1e3),
            "path_deviation_rms_mm": float(np.sqrt(np.mean(e_path**2)) * 1e3),
            "end_error_mm": float(np.linalg.norm(self.y[-1, :3] - self._path_end()) * 1e3),
            "time_law": ref.time_law,
            "planned_duration_s": ref.planned_duration,
            "path_limits_duration_s": float(ref.path_limits_duration),
            "planning_s": float(ref.planning_time),
            "planner_warnings": [note.as_dict() for note in ref.planner_notes],
            "joint_rms_rad": float(np.sqrt(np.mean(e_joint**2))),
            "joint_max_rad": float(np.max(np.abs(e_joint))),
            "max_abs_tau": np.max(np.abs(self.tau_planned), axis=0).tolist(),
            "max_abs_tau_applied": np.max(np.abs(self.tau_applied), axis=0).tolist(),
            "tau_limit_excess": float(tau_excess),
            "qd_limit_excess": float(qd_excess),
            "q_limit_excess": float(q_excess),
            "step_ms": {
                "median": float(np.median(step_ms)),
                "p99": float(np.percentile(step_ms, 99)),
                "max": float(np.max(step_ms)),
            },
            "step_ms_parts": parts,
            "deadline_misses": int(np.sum(self.step_times[:, 3] > self.problem.Ts)),
            "fallbacks": int(self.fallbacks),
            "du_limit_excess": (float(np.max(np.abs(np.diff(self.u, axis=0)) - lim.du_max))
                                if lim.du_max is not None and self.u is not None and len(self.u) > 1 else None),
            "task_clearance_min_mm": self._task_summary("min"),
            "task_bound_s": self._task_summary("bound"),
            "soft_mode": lim.soft_mode,
            "soft_limit_bends": self.soft_limit_bends(),
            "soft_steps": ({k: int(np.sum(self.soft_limits == k)) for k in ("held", "bent")}
                           if self.soft_limits is not None else None),
            "inaccurate": int(np.sum(self.status == Status.SOLVED_INACCURATE.value)),
            "deadline_stops": int(self.deadline_stops),
            "iterations": ({"median": float(np.median(self.iterations)), "max": int(np.max(self.iterations))}
                           if self.iterations is not None and len(self.iterations) and np.all(self.iterations >= 0)
                           else None),
            "statuses": {str(s): int(c) for s, c in zip(statuses, counts, strict=True)},
            "diverged": None if self.diverged is None else dict(self.diverged),
            "integration_error_max": float(np.max(self.integration_error)) if len(self.integration_error) else 0.0,
            "energy_tau2_Ts": float(np.sum(self.tau_applied**2) * self.problem.Ts),
            "payload_kg": self.problem.simulation.payload,
            "controller_payload_kg": self.problem.simulation.controller_payload,
            "prepare_s": float(self.prepare_time),
            "wall_time_s": float(self.wall_time),
            "machine": {"python": platform.python_version(), "platform": platform.platform()},
        }

    def _task_summary(self, what: str) -> dict[str, float] | None:
        """Per task-space constraint (by name): its least clearance (mm) or how long it bound (s); None: none."""
        d = self.task_clearances()
        if d is None:
            return None
        names = constraint_names(self.problem.limits.task)
        if what == "min":
            return {n: float(np.min(d[:, j]) * 1e3) for j, n in enumerate(names)}
        bound = self.task_binding()
        dt = np.diff(self.t)
        return {n: float(np.sum(dt[bound[1:, j]])) for j, n in enumerate(names)}

    # -- files --------------------------------------------------------------------------
    def save(self, out_dir: str | FsPath) -> tuple[FsPath, FsPath]:
        """Write ``result.npz`` and ``summary.json`` into ``out_dir`` (atomically)."""
        out = FsPath(out_dir)
        out.mkdir(parents=True, exist_ok=True)
        arrays = {
            name: getattr(self, name)
            for name in ("t", "q", "qd", "q_ref", "qd_ref", "y", "y_ref", "tau_planned", "tau_applied",
                         "step_times", "cost", "integration_error", "iterations", "u", "rotation", "rotation_ref")
            if getattr(self, name) is not None
        }
        arrays["status"] = self.status.astype("U32")
        if self.soft_limits is not None:
            arrays["soft_limits"] = self.soft_limits.astype("U8")
        npz, summ = out / "result.npz", out / "summary.json"

        def _npz(tmp: FsPath) -> None:
            with tmp.open("wb") as fh:
                np.savez_compressed(fh, **arrays)

        _atomic_write(npz, _npz)
        _atomic_write(summ, lambda tmp: tmp.write_text(json.dumps(self.summary(), indent=2) + "\n"))
        return npz, summ


def _with_frame(estimator: EstimatorSettings | None, point: str) -> EstimatorSettings | None:
    """The estimator's settings with the problem's controlled point for its materiality test, unless they name one."""
    if estimator is None or estimator.frame is not None:
        return estimator
    return dataclasses.replace(estimator, frame=point)


def simulate(
    problem: Problem,
    solver: str | None = None,
    horizon: int | None = None,
    reference: JointReference | None = None,
    formulation: str | None = None,
    strict: bool = False,
    settings: object | None = None,
    capture_every: int | None = None,
    warm_start: bool = True,
    prepare: bool = True,
) -> SimulationResult:
    """Run the closed loop of a problem.

    Parameters
    ----------
    problem : Problem
        The run (see :func:`mpcarm.problem.load_problem`).
    solver : str, optional
        Overrides the problem's solver.
    horizon : int, optional
        Overrides the problem's horizon N.
    reference : JointReference, optional
        A precomputed reference for this problem (saves planning it again).
    formulation : str, optional
        Overrides the problem's QP formulation ("auto", "condensed", "sparse").
    strict : bool
        Stop on the first solver failure (:class:`mpcarm.SolverError`) instead of falling back.
    settings : mpcarm.solvers.SolverSettings, optional
        Solver tolerances.
    capture_every : int, optional
        Keep a copy of the QP of every ``capture_every``-th step in ``result.qps`` (a list
        of ``(step, QP)``); constrained solvers only.
    warm_start : bool
        Warm-start the solver from the shifted previous solution.
    prepare : bool
        Before the first step, compile (or load from numba's disk cache) every kernel the run can
        call: :meth:`mpcarm.control.MPC.prepare` and the plant's (:meth:`Plant.prepare`); the
        time is the summary's ``prepare_s``. False: the kernels compile in the steps that first
        reach them (their times then include it; the run itself is the same, bit for bit).

    Returns
    -------
    SimulationResult
    """
    if not isinstance(problem, Problem):
        raise ParameterError("problem", f"must be a Problem, got {type(problem).__name__}", problem)
    solver_of_file = solver is None
    solver = problem.solver if solver is None else solver
    horizon = problem.horizon if horizon is None else horizon
    sim = problem.simulation
    ctrl_arm = problem.controller_model()
    plant = make_plant(problem)
    try:
        ctrl = MPC(ctrl_arm, horizon=horizon, Ts=problem.Ts, weights=problem.weights, solver=solver,
                   formulation=problem.formulation if formulation is None else formulation, limits=problem.limits,
                   settings=settings, time_budget=problem.time_budget, strict=strict, warm_start=warm_start,
                   terminal=problem.terminal, estimator=_with_frame(problem.estimator, problem.point),
                   prediction=problem.prediction)
    except SolverNotFound as exc:  # the problem file's solver: name the file, as its schema errors do
        if solver_of_file:
            exc.in_problem(problem.source, "mpc.solver")
        raise
    qps: list = []
    if reference is None:
        try:
            reference = problem.make_reference(ctrl_arm)
        except PathError as exc:  # the problem file's path
            exc.in_problem(problem.source, f"path.segments[{exc.segment}]")
            raise
    if problem.limits.task:  # a start or a goal that violates a hard task-space constraint: refused, named
        try:
            check_start_and_goal(ctrl.model, problem.limits.task, reference.q[0], reference.q[-1])
        except ParameterError as exc:
            names = constraint_names(problem.limits.task)
            if exc.field in names and len(problem.constraint_keys) == len(names):
                exc.in_problem(problem.source, problem.constraint_keys[names.index(exc.field)])
            raise
    limits = problem.limits.resolved(problem.limit_model())
    rng = np.random.default_rng(sim.seed)
    nj = ctrl.nj
    noise = np.concatenate([np.full(nj, sim.noise_q), np.full(nj, sim.noise_qd)])

    # Every kernel of the run compiled, or loaded from numba's disk cache, before the first step
    # (MPC.prepare: the controller's state untouched), and the plant's: nothing compiles in the loop.
    t_prepare = time.perf_counter()
    if prepare:
        ctrl.prepare(reference.x0, reference.window(0, horizon))
        if isinstance(plant, Plant):
            plant.prepare(reference.x0)
    prepare_time = time.perf_counter() - t_prepare if prepare else 0.0
    ctrl.preview_reference(reference.q)  # (the terminal weight of the whole run)
    K = len(reference) - 1
    X = np.empty((K + 1, 2 * nj))
    X[0] = reference.x0
    tau_planned = np.empty((K, nj))
    tau_applied = np.empty((K, nj))
    step_times = np.empty((K, 4))
    cost = np.empty(K)
    err = np.empty(K)
    status = np.empty(K, dtype="U32")
    moves = np.empty((K, nj))
    soft_limits = np.empty(K, dtype="U8")
    iterations = np.full(K, -1, dtype=np.int64)
    deadline_stops = 0
    t_wall = time.perf_counter()
    diverged = None
    for k in range(K):
        x_meas = X[k] + noise * rng.standard_normal(2 * nj) if sim.noise_q or sim.noise_qd else X[k]
        res = ctrl.step(x_meas, reference.window(k, horizon))
        if capture_every and ctrl.last_qp is not None and k % capture_every == 0:
            qps.append((k, ctrl.last_qp.copy()))
        tau_planned[k] = res.tau
        tau_applied[k] = np.clip(res.tau, -limits.tau_max, limits.tau_max)  # actuator saturation
        try:
            X[k + 1], err[k] = plant.step(X[k], tau_applied[k])
            why = divergence.check(tau_planned[k], X[k + 1], err[k], limits)
        except (np.linalg.LinAlgError, FloatingPointError) as exc:  # non-finite numbers inside the integrator
            X[k + 1], err[k] = np.nan, np.inf
            why = f"the plant's integration failed ({type(exc).__name__}: {exc})"
        step_times[k] = [res.timings[p] for p in SimulationResult.TIMING_PARTS]
        cost[k] = res.cost
        status[k] = res.status
        moves[k] = res.u
        soft_limits[k] = res.soft_limits
        iterations[k] = -1 if res.iterations is None else res.iterations
        deadline_stops += bool(res.deadline_reason)
        if why:  # stop cleanly (docs/simulation.md): keep the step if its state is finite, else the ones before
            diverged = {"step": k, "t_s": float(reference.t[k]), "reason": why}
            K = k + 1 if np.all(np.isfinite(X[k + 1])) and np.isfinite(err[k]) else k
            if K == 0:
                raise SimulationError(f"the run diverged at its first step: {why}")
            X, tau_planned, tau_applied = X[: K + 1], tau_planned[:K], tau_applied[:K]
            step_times, cost, status, iterations, err = (step_times[:K], cost[:K], status[:K], iterations[:K],
                                                         err[:K])
            moves, soft_limits = moves[:K], soft_limits[:K]
            break
    wall = time.perf_counter() - t_wall

    q = X[:, :nj]
    y, rotation = problem.tool_poses(q)
    return SimulationResult(
        problem=problem, solver=solver, horizon=horizon, t=reference.t[: K + 1].copy(), q=q.copy(),
        qd=X[:, nj:].copy(), q_ref=reference.q[: K + 1].copy(), qd_ref=reference.qd[: K + 1].copy(),
        y=y, y_ref=reference.y[: K + 1].copy(), tau_planned=tau_planned, tau_applied=tau_applied,
        step_times=step_times, status=status, cost=cost, integration_error=err, reference=reference,
        limits=limits, wall_time=wall, fallbacks=int(np.sum(np.char.startswith(status, "fallback"))),
        deadline_stops=deadline_stops, iterations=iterations, formulation=ctrl.formulation, qps=qps, diverged=diverged,
        u=moves, soft_limits=soft_limits, rotation=rotation,
        rotation_ref=None if getattr(reference, "rotation", None) is None else reference.rotation[: K + 1].copy(),
        plant=sim.plant, prepare_time=prepare_time, terminal=ctrl.terminal_weight,
    )
