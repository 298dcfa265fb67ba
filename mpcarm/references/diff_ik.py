"""Differential inverse kinematics along a pose path, with pink, refined to the exact pose.

:class:`DiffIK` tracks the pose of one frame of a Pinocchio model (:class:`mpcarm.model.PinocchioModel`)
along a :class:`~mpcarm.references.PoseSegmentGeometry`, on a dense grid of its path parameter:

1. **Grid.** ``sigma`` from 0 to the segment's length every ``ds`` (:data:`GRID_STEP` = 2 mm by
   default), at least every :data:`ORIENTATION_STEP` = 0.005 rad of orientation change, and at
   least :data:`MIN_POINTS` points, both ends included.
2. **Prediction.** Each grid point starts from the previous solution extrapolated linearly (the
   secant of the last two), clipped into the joint limits.
3. **pink.** The QP of :func:`pink.solve_ik` (:func:`pink.build_ik`, solved by qpsolvers, by default
   with ``daqp``) with a
   :class:`pink.tasks.FrameTask` on the frame (position cost 1 per m, orientation cost 1 per rad),
   and, for a redundant arm (``nq > 6``), a :class:`pink.tasks.PostureTask` of low weight
   (:data:`POSTURE_COST`) towards a posture (by default the start configuration; a posture given
   by the caller is blended in along the path, see :func:`mpcarm.references.make_pose_reference`,
   so that the null space turns towards it smoothly rather than jumping at the start). The QP keeps the
   joint position limits of the URDF (:class:`pink.limits.ConfigurationLimit`) and bounds each
   iteration's joint step by :data:`STEP_BOUND` (a :class:`pink.limits.VelocityLimit` used as a trust
   region: the joint *speed* limits act later, in the time law, where there is time). With gain 1 an
   iteration is a Gauss-Newton step on ``|J dq + e|^2 + w^2 |dq + q - q_posture|^2``: the posture
   part is corrected at once in the null space of ``J`` (its weight is irrelevant there, as long as it
   exceeds pink's damping), and costs the frame task only ``~ w^2``. Up to :data:`PINK_ITERATIONS`
   iterations, until the pose error is below :data:`PINK_TOL`, the step below :data:`PINK_STEP_TOL`
   (pink's fixed point, where the posture task leaves its ``~ w^2`` of pose error), or the error
   stops decreasing.
4. **Refinement.** Gauss-Newton with the minimum-norm step ``dq = J^+ e`` (``numpy.linalg.lstsq``)
   on the exact pose error ``e = [p* - p, log(R* R^T)]`` (base frame, with the model's
   LOCAL_WORLD_ALIGNED Jacobian), until ``|e| < REFINE_TOL`` (1e-12): the minimum-norm step leaves the
   null space (the posture) alone, and the grid's poses are exact to about 1e-12 m and rad.
5. **Checks.** A grid point whose pink error stays above :data:`REFINE_FROM`, whose refined error
   stays above :data:`ACCEPT_TOL`, or whose refined joints leave the limits by more than
   :data:`LIMIT_TOL`, fails the segment. The failure is then diagnosed by tracking the rest of the
   segment without position limits (pink, damped): if that reaches every pose, the path needs to
   leave the joint limits, and the :class:`mpcarm.PathError` names the joint, its limit and by how
   much the path would take it beyond (``reason == "joint range"``, ``joint`` 1-based); otherwise the
   pose is out of reach, and the error gives the remaining pose error (m, rad) where the tracking
   failed and the largest on the segment (``reason == "outside reach"``). A joint step between two
   grid points above :data:`JUMP` rad (plus ten times the previous step) is a jump of the solution
   (a singularity crossed, ``reason == "joint jump"``).

Everything is deterministic (the same path gives the same joints, bit for bit).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import pinocchio as pin

from mpcarm.exceptions import ModelError, ParameterError, PathError
from mpcarm.references.path import _fmt
from mpcarm.references.pose_path import Pose, PoseSegmentGeometry

GRID_STEP = 0.002
"""Default spacing (m) of the IK grid of the path parameter."""

ORIENTATION_STEP = 0.005
"""Largest orientation change (rad) between two grid points."""

MIN_POINTS = 9
"""Fewest grid points of a segment (a cubic spline through them is then well determined)."""

MAX_POINTS = 200_000
"""Most grid points of a segment: a longer one is refused (a unit mistake, mm for m)."""

POSTURE_COST = 1e-3
"""Weight (cost per rad) of the posture task of a redundant arm, against 1 per m and per rad of the pose."""

STEP_BOUND = 0.2
"""Largest joint step (rad, or m) of one pink iteration: a trust region that keeps the IK on its branch."""

LM_DAMPING = 1e-3
"""Levenberg-Marquardt damping of the frame task (active only while the pose error is large)."""

PINK_ITERATIONS = 12
"""Most pink iterations at a grid point."""

START_ITERATIONS = 300
"""Most pink iterations to find the start configuration of a path that starts at a pose."""

PINK_TOL = 1e-10
"""Pose error (m, rad) below which the pink iterations stop."""

PINK_STEP_TOL = 1e-9
"""Joint step (rad, or m) below which the pink iterations stop (a fixed point)."""

REFINE_FROM = 1e-4
"""Largest pose error (m, rad) pink may leave for the refinement to take over."""

REFINE_TOL = 1e-12
"""Pose error (m, rad) the Gauss-Newton refinement aims at."""

ACCEPT_TOL = 1e-8
"""Largest pose error (m, rad) of an accepted grid point."""

LIMIT_TOL = 1e-9
"""A refined joint may exceed its position limit by this much (rad, or m)."""

JUMP = 0.1
"""A joint step between grid points above this (rad) plus ten times the previous step is a jump."""

REFINE_ITERATIONS = 8
_DIAGNOSE_ITERATIONS = 40


def pinocchio_model(model: object) -> pin.Model:
    """The ``pinocchio.Model`` of a robot model (a :class:`mpcarm.model.PinocchioModel`'s ``model``).

    Raises
    ------
    ModelError
        The model has no Pinocchio model (pink needs one).
    """
    pm = getattr(model, "model", None)
    if not isinstance(pm, pin.Model):
        raise ModelError("model", f"pose references need a Pinocchio model (mpcarm.model.PinocchioModel), got "
                         f"{type(model).__name__}; for the paper's arm use PinocchioModel(paper_arm_urdf())", model)
    return pm


def reach(model: object, frame: str) -> float:
    """An upper bound (m) of the distance of ``frame``'s origin from the base origin, over every ``q``.

    The sum of the lengths of the joint placements on the chain to the frame, of the frame's
    placement on its joint, and of the prismatic joints' largest travel (``inf`` for one without
    limits).
    """
    pm = pinocchio_model(model)
    f = pm.frames[pm.getFrameId(frame)]
    total = float(np.linalg.norm(f.placement.translation))
    jid = f.parentJoint
    while jid > 0:
        total += float(np.linalg.norm(pm.jointPlacements[jid].translation))
        joint = pm.joints[jid]
        if joint.shortname().startswith("JointModelP"):
            i = joint.idx_q
            total += max(abs(float(pm.lowerPositionLimit[i])), abs(float(pm.upperPositionLimit[i])))
        jid = pm.parents[jid]
    return total


def _solver(name: str | None) -> str:
    import qpsolvers

    available = list(qpsolvers.available_solvers)
    if name is None:
        for pref in ("daqp", "quadprog", "proxqp", "clarabel", "osqp"):
            if pref in available:
                return pref
        raise ParameterError("solver", f"no QP solver for pink is installed (qpsolvers has {available})", name)
    if name not in available:
        raise ParameterError("solver", f"unknown QP solver {name!r} for pink; installed: {', '.join(available)}",
                             name)
    return name


@dataclass(frozen=True, eq=False)
class SegmentIK:
    """The joint path of one pose segment on its IK grid.

    Attributes
    ----------
    sigma : numpy.ndarray, shape (n,)
        Grid of the path parameter (m from the segment start).
    q : numpy.ndarray, shape (n, nq)
        Joint positions whose forward kinematics is the segment's pose at each grid point.
    position_error, rotation_error : float
        Largest remaining pose error on the grid (m, rad).
    pink_iterations : int
        pink iterations spent on the segment.
    """

    sigma: np.ndarray
    q: np.ndarray
    position_error: float
    rotation_error: float
    pink_iterations: int


class DiffIK:
    """Differential IK of one frame of a Pinocchio model with pink, refined by Gauss-Newton.

    Parameters
    ----------
    model : PinocchioModel
        The arm (a :class:`~mpcarm.model.RobotModel` with a Pinocchio ``model``).
    frame : str
        The frame to place.
    solver : str, optional
        qpsolvers solver of pink's QP; ``daqp`` by default (else the first installed of
        ``quadprog``, ``proxqp``, ``clarabel``, ``osqp``).
    posture : array_like, shape (nq,), optional
        Target of the posture task of a redundant arm; set by :meth:`track` callers (the start
        configuration by default, see :func:`mpcarm.references.make_pose_reference`).
    posture_cost : float
        Weight of the posture task (cost per rad, >= 0); used only when ``nq > 6``. 0 disables it.

    Raises
    ------
    ModelError
        The model has no Pinocchio model, or no frame ``frame``.
    ParameterError
        An unknown solver, a malformed posture or cost.
    """

    def __init__(self, model: object, frame: str, *, solver: str | None = None, posture: object = None,
                 posture_cost: float = POSTURE_COST) -> None:
        try:
            import pink
            from pink.limits import ConfigurationLimit, VelocityLimit
        except ImportError as exc:
            raise ModelError("pink", "pink (pin-pink), the differential IK of pose paths, is not installed; install "
                             "the extra: pip install 'mpcarm[robots]'", None) from exc
        import qpsolvers

        pm = pinocchio_model(model)
        self.model = model
        self.frame = model._frame(frame)  # type: ignore[attr-defined]
        self.nq = int(pm.nq)
        self.solver = _solver(solver)
        cost = float(posture_cost)
        if not math.isfinite(cost) or cost < 0.0:
            raise ParameterError("posture_cost", f"must be finite and >= 0, got {posture_cost!r}", posture_cost)
        self.posture_cost = cost
        self._pm = pm
        self.q_min = np.array(pm.lowerPositionLimit, dtype=float)
        self.q_max = np.array(pm.upperPositionLimit, dtype=float)
        self._config = pink.Configuration(pm, pm.createData(), pin.neutral(pm))
        self._frame_task = pink.FrameTask(self.frame, position_cost=1.0, orientation_cost=1.0,
                                          lm_damping=LM_DAMPING)
        self._posture_task = pink.PostureTask(cost=cost) if self.nq > 6 and cost > 0.0 else None
        self._step = VelocityLimit(pm, np.full(pm.nv, STEP_BOUND))
        self._limited = [ConfigurationLimit(pm), self._step]
        self._build_ik = pink.build_ik
        self._solve_problem = qpsolvers.solve_problem
        self.set_posture(pin.neutral(pm) if posture is None else posture)

    def set_posture(self, posture: object) -> None:
        """Set the posture task's target (nq,)."""
        q = self.model._vector(posture, "posture")  # type: ignore[attr-defined]
        self.posture = np.array(q, dtype=float)
        if self._posture_task is not None:
            self._posture_task.set_target(self.posture)

    # -- one pose -----------------------------------------------------------------------
    def pose_error(self, q: np.ndarray, position: np.ndarray, rotation: np.ndarray) -> np.ndarray:
        """``[p* - p, log(R* R^T)]`` (m, rad; base frame) of the frame at ``q``, shape (6,)."""
        p, R = self.model.frame_placement(q, self.frame)  # type: ignore[attr-defined]
        return np.concatenate([position - p, pin.log3(rotation @ R.T)])

    def clip(self, q: np.ndarray) -> np.ndarray:
        """``q`` clipped into the joint position limits."""
        return np.minimum(np.maximum(q, self.q_min), self.q_max)

    def pink(self, q: np.ndarray, position: np.ndarray, rotation: np.ndarray, iterations: int = PINK_ITERATIONS,
             limits: bool = True) -> tuple[np.ndarray, float, int]:
        """Run pink iterations towards the pose from ``q`` (clipped into the limits when ``limits``).

        Returns
        -------
        q : numpy.ndarray, shape (nq,)
            The last iterate.
        error : float
            Its pose error ``max(|p* - p|, |log(R* R^T)|)`` (m, rad).
        iterations : int
            Iterations done.
        """
        self._frame_task.set_target(pin.SE3(np.asarray(rotation, dtype=float), np.asarray(position, dtype=float)))
        tasks = [self._frame_task] if self._posture_task is None else [self._frame_task, self._posture_task]
        q = self.clip(q) if limits else np.array(q, dtype=float)
        cfg = self._config
        best = math.inf
        done = 0
        for done in range(1, iterations + 1):
            cfg.update(q)
            err = self._frame_error(cfg)
            if err < PINK_TOL or err > 0.999 * best and done > 3:
                break
            best = min(best, err)
            # pink.build_ik and the solve of pink.solve_ik, without its limit check (which logs a warning for
            # every iterate of the unconstrained diagnosis, outside the limits by design)
            problem = self._build_ik(cfg, tasks, 1.0, limits=self._limited if limits else [self._step])
            result = self._solve_problem(problem, solver=self.solver)
            if not result.found or result.x is None:
                break
            q = pin.integrate(self._pm, q, result.x)
            if limits:
                q = self.clip(q)
            if float(np.max(np.abs(result.x))) < PINK_STEP_TOL:
                cfg.update(q)
                break
        else:
            cfg.update(q)
        return q, self._frame_error(cfg), done

    def _frame_error(self, cfg: object) -> float:
        e = self._frame_task.compute_error(cfg)  # body twist log(T_bt): linear part in the frame, length kept
        return float(max(np.linalg.norm(e[:3]), np.linalg.norm(e[3:])))

    def refine(self, q: np.ndarray, position: np.ndarray, rotation: np.ndarray,
               iterations: int = REFINE_ITERATIONS) -> tuple[np.ndarray, float, float]:
        """Gauss-Newton with minimum-norm steps to the exact pose (no joint limits).

        Returns
        -------
        q : numpy.ndarray, shape (nq,)
        position_error, rotation_error : float
            ``|p* - p|`` (m) and ``|log(R* R^T)|`` (rad) at the returned ``q``.
        """
        q = np.array(q, dtype=float)
        e = self.pose_error(q, position, rotation)
        for _ in range(iterations):
            if max(np.linalg.norm(e[:3]), np.linalg.norm(e[3:])) < REFINE_TOL:
                break
            J = self.model.frame_jacobian(q, self.frame)  # type: ignore[attr-defined]
            dq = np.linalg.lstsq(J, e, rcond=None)[0]
            q_new = q + dq
            e_new = self.pose_error(q_new, position, rotation)
            if np.linalg.norm(e_new) >= np.linalg.norm(e):
                break
            q, e = q_new, e_new
        return q, float(np.linalg.norm(e[:3])), float(np.linalg.norm(e[3:]))

    def outside(self, q: np.ndarray) -> np.ndarray:
        """How far each joint is beyond its limits (rad, or m), 0 inside, shape (nq,)."""
        return np.maximum(np.maximum(self.q_min - q, q - self.q_max), 0.0)

    def solve(self, pose: Pose, q_seed: np.ndarray, iterations: int = PINK_ITERATIONS
              ) -> tuple[np.ndarray | None, float, float, int]:
        """The configuration placing the frame at ``pose``, from ``q_seed``, within the limits.

        Returns
        -------
        q : numpy.ndarray or None
            The refined configuration; ``None`` when it fails (error, or limits).
        position_error, rotation_error : float
            Of the last iterate (m, rad).
        iterations : int
            pink iterations done.
        """
        q, err, n = self.pink(q_seed, pose.position, pose.rotation, iterations)
        if err > REFINE_FROM:
            e = self.pose_error(q, pose.position, pose.rotation)
            return None, float(np.linalg.norm(e[:3])), float(np.linalg.norm(e[3:])), n
        q, ep, er = self.refine(q, pose.position, pose.rotation)
        if max(ep, er) > ACCEPT_TOL or np.any(self.outside(q) > LIMIT_TOL):
            return None, ep, er, n
        return q, ep, er, n

    # -- a segment ------------------------------------------------------------------------
    def grid(self, geo: PoseSegmentGeometry, ds: float = GRID_STEP) -> np.ndarray:
        """The IK grid of a segment (see the module), shape (n,)."""
        n = max(MIN_POINTS, math.ceil(geo.position_length / ds) + 1, math.ceil(geo.angle / ORIENTATION_STEP) + 1)
        if n > MAX_POINTS:
            raise PathError(geo.index, f"is {geo.length:.6g} m long: more than {MAX_POINTS} IK grid points at "
                            f"ds = {ds:g} m; check the units (m, rad)", reason="outside reach",
                            target=geo.end.transform)
        return np.linspace(0.0, geo.length, n)

    def track(self, geo: PoseSegmentGeometry, q0: np.ndarray, ds: float = GRID_STEP,
              posture: Callable[[float], np.ndarray] | None = None) -> SegmentIK:
        """Track a segment from the configuration ``q0`` (at its start pose) on its grid.

        Parameters
        ----------
        geo : PoseSegmentGeometry
            The segment.
        q0 : numpy.ndarray, shape (nq,)
            The configuration at its start.
        ds : float
            Grid spacing (m).
        posture : callable, optional
            ``posture(sigma)``: the posture target at each grid point (a redundant arm); by default
            the fixed :attr:`posture`.

        Raises
        ------
        PathError
            A pose out of reach, or a path that needs to leave the joint limits, or a jump of the
            solution (see the module); ``segment`` is ``geo.index``, ``s`` the path parameter where it
            fails (m from the segment start).
        """
        sigma = self.grid(geo, ds)
        p_all = geo.evaluate(sigma)[0]
        R_all = geo.rotation(sigma)
        qs = np.empty((len(sigma), self.nq))
        qs[0] = q0
        worst_p = worst_r = 0.0
        iters = 0
        for k in range(1, len(sigma)):
            pred = qs[k - 1] if k == 1 else 2.0 * qs[k - 1] - qs[k - 2]
            if posture is not None:
                self.set_posture(posture(float(sigma[k])))
            q, err, n = self.pink(pred, p_all[k], R_all[k])
            iters += n
            ok = err <= REFINE_FROM
            if ok:
                q, ep, er = self.refine(q, p_all[k], R_all[k])
                ok = max(ep, er) <= ACCEPT_TOL and not np.any(self.outside(q) > LIMIT_TOL)
            if not ok:
                raise self._diagnose(geo, sigma, p_all, R_all, k, qs[k - 1])
            step = float(np.max(np.abs(q - qs[k - 1])))
            before = float(np.max(np.abs(qs[k - 1] - qs[k - 2]))) if k > 1 else 0.0
            if step > JUMP + 10.0 * before:
                raise PathError(geo.index, f"the inverse-kinematics solution jumps by {step:.3g} rad between s = "
                                f"{sigma[k - 1]:.6g} m and {sigma[k]:.6g} m (from q = {_fmt(qs[k - 1])} to "
                                f"{_fmt(q)}): the path crosses a singularity", s=float(sigma[k]),
                                target=Pose(p_all[k], R_all[k]).transform, reason="joint jump")
            qs[k] = q
            worst_p, worst_r = max(worst_p, ep), max(worst_r, er)
        qs.setflags(write=False)
        sigma.setflags(write=False)
        return SegmentIK(sigma, qs, worst_p, worst_r, iters)

    def _diagnose(self, geo: PoseSegmentGeometry, sigma: np.ndarray, p_all: np.ndarray, R_all: np.ndarray, k0: int,
                  q_prev: np.ndarray) -> PathError:
        """Why tracking failed at grid point ``k0``: out of reach, or beyond a joint limit (by how much)."""
        q = np.array(q_prev, dtype=float)
        q_before = q.copy()
        beyond = np.zeros(self.nq)
        at = np.full(self.nq, -1)
        upper = np.zeros(self.nq, dtype=bool)
        first_miss = None
        worst = (0.0, 0.0, k0)
        for k in range(k0, len(sigma)):
            pred = q if k == k0 else 2.0 * q - q_before
            qk, err, _ = self.pink(pred, p_all[k], R_all[k], _DIAGNOSE_ITERATIONS, limits=False)
            if err <= REFINE_FROM:
                qk, ep, er = self.refine(qk, p_all[k], R_all[k])
            else:
                e = self.pose_error(qk, p_all[k], R_all[k])
                ep, er = float(np.linalg.norm(e[:3])), float(np.linalg.norm(e[3:]))
            if max(ep, er) > ACCEPT_TOL:
                if first_miss is None:
                    first_miss = (k, ep, er)
                if max(ep, er) > max(worst[0], worst[1]):
                    worst = (ep, er, k)
            out = self.outside(qk)
            grow = out > beyond
            beyond = np.where(grow, out, beyond)
            at = np.where(grow, k, at)
            upper = np.where(grow, qk > self.q_max, upper)
            q_before, q = q, qk
        s0 = float(sigma[k0])
        target = Pose(p_all[k0], R_all[k0]).transform
        if first_miss is not None:
            k, ep, er = first_miss
            ep_w, er_w, kw = worst
            return PathError(
                geo.index,
                f"the pose is out of reach of frame {self.frame!r} from s = {sigma[k]:.6g} m (position "
                f"{_fmt(p_all[k])}): the closest the arm gets leaves {ep:.3g} m and {er:.3g} rad of pose error "
                f"there, up to {ep_w:.3g} m and {er_w:.3g} rad at s = {sigma[kw]:.6g} m{self._few_joints()}",
                s=float(sigma[k]), target=Pose(p_all[k], R_all[k]).transform, reason="outside reach")
        if np.any(beyond > LIMIT_TOL):
            j = int(np.argmax(beyond))
            name = self.model.joint_names[j]  # type: ignore[attr-defined]
            k = int(at[j])
            side, lim = ("upper", self.q_max[j]) if upper[j] else ("lower", self.q_min[j])
            return PathError(
                geo.index,
                f"needs joint {j + 1} ({name!r}) beyond its {side} limit {lim:.6g} from s = {s0:.6g} m: by up to "
                f"{beyond[j]:.3g} rad (at s = {sigma[k]:.6g} m); change the path or its start configuration",
                s=s0, target=target, reason="joint range", joint=j + 1)
        # pink with the limits failed where the unconstrained tracking did not: the limits' QP stalled
        return PathError(geo.index, f"the IK within the joint limits does not converge at s = {s0:.6g} m (position "
                         f"{_fmt(p_all[k0])}), though the pose is reachable: the path runs (too) close to a joint "
                         "limit or a singularity", s=s0, target=target, reason="joint range")

    def _few_joints(self) -> str:
        """A note for an arm with fewer than 6 joints, which cannot follow an arbitrary pose path."""
        if self.nq >= 6:
            return ""
        return (f" (the arm has {self.nq} joints: it cannot place the frame in an arbitrary position and "
                f"orientation, only on its own {self.nq}-dimensional set of poses)")
