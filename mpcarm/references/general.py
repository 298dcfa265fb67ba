"""Joint references for any arm: a pose path or joint waypoints of a RobotModel, timed by the path law.

:func:`make_pose_reference` builds a :class:`~mpcarm.references.JointReference` sampled at ``Ts``
for any :class:`mpcarm.model.RobotModel` (a UR5, a Panda, the paper's arm with extra wrist
joints):

1. **Joint path.** For a :class:`~mpcarm.references.PosePath`, the differential IK of
   :mod:`mpcarm.references.diff_ik` (pink, refined by Gauss-Newton) gives ``q`` on a dense grid of
   each segment's path parameter (2 mm by default), within the URDF's joint position limits; a
   path that starts at a pose first gets its start configuration by IK from ``q_seed``. A cubic
   spline through the grid (``scipy.interpolate.CubicSpline``, not-a-knot) is ``q(sigma)``, with
   ``q'`` and ``q''`` its derivatives. For a :class:`~mpcarm.references.JointPath`, ``q(sigma)`` is
   the straight line itself. Poses out of reach and joints beyond their limits raise
   :class:`mpcarm.PathError` naming the segment (and the joint, and by how much).
2. **Speed caps.** Each segment's path-speed limit is ``v_max``; on an arc at most
   ``sqrt(a_max R)``; and (``respect_joint_speed``) at most
   ``0.98 min_j qd_max_j / max_sigma |q'_j(sigma)|`` (the maximum over the grid and its midpoints),
   so that ``qd = q' sigma_dot`` keeps every joint within ``qd_max`` -- the rule of
   :func:`mpcarm.references.make_reference`.
3. **Time law.** Each segment's ``sigma(t)`` is the rest-to-rest Ruckig profile smoothed by a
   moving average of :mod:`mpcarm.references.timing` (:func:`~mpcarm.references.plan_segment`,
   the default smoothing :func:`~mpcarm.references.default_smoothing`), exactly as for the paper's
   arm; the path stops at every junction.
4. **Samples.** At ``t = k Ts``: ``q = q(sigma)`` refined by Gauss-Newton to the exact pose
   (``FK(q) = pose(sigma)`` to about 1e-12 m and rad; the spline alone is within about 1e-9),
   ``qd = q'(sigma) sigma_dot`` and ``qdd = q''(sigma) sigma_dot^2 + q'(sigma) sigma_ddot``. The
   sampled speeds are checked; a segment that exceeds ``qd_max`` is slowed by the ratio and the
   reference rebuilt, or, with ``respect_joint_speed=False``, a :class:`mpcarm.PathError` names the
   segment, the time and the joint. With ``qdd_max``, a segment whose sampled ``|qdd_j|`` exceeds
   ``qdd_max_j`` by the ratio ``r`` is slowed down in time: ``v``, ``a``, ``j`` divided by
   ``lambda``, ``lambda^2``, ``lambda^3`` with ``lambda = sqrt(r / 0.98)`` (``qdd`` scales as
   ``1 / lambda^2``), and rebuilt (at most 8 rebuilds in all).

The reference's operation-space fields are those of the frame: ``y`` its position (K, 3),
``yd``, ``ydd``, ``yddd`` its time derivatives (exact, from the geometry by the chain rule; for a
joint path from the model's Jacobian and ``Jdot qd``, the third by a central difference in
``sigma``) and ``rotation`` its orientation (K, 3, 3); ``point`` is the frame's name.

``time_law="limits"`` re-times each segment within ``joint_limits`` (speeds, torques by the model's
inverse dynamics, accelerations) by TOPP-RA on the spline, filtered and verified as in
:mod:`mpcarm.references.limit_aware` (see :func:`make_pose_reference`).
"""

from __future__ import annotations

import math
import time
import warnings
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from scipy.interpolate import CubicSpline

from mpcarm._validate import joint_vector, number
from mpcarm.exceptions import MpcarmError, ParameterError, PathError, PlannerWarning
from mpcarm.model.base import RobotModel
from mpcarm.references.diff_ik import (
    ACCEPT_TOL,
    GRID_STEP,
    POSTURE_COST,
    REFINE_FROM,
    START_ITERATIONS,
    DiffIK,
    reach,
)
from mpcarm.references.joint_reference import SPEED_MARGIN, JointReference
from mpcarm.references.limit_aware import (
    FINE,
    TIME_LAWS,
    JointLimits,
    LimitAwareProfile,
    LimitUsage,
    MarginNote,
    _fits,
    reduced_fraction,
)
from mpcarm.references.limit_aware import GRID_STEP as TOPP_STEP
from mpcarm.references.path import _fmt
from mpcarm.references.pose_path import (
    JointPath,
    JointSegmentGeometry,
    Pose,
    PoseArc,
    PosePath,
    PoseSegmentGeometry,
)
from mpcarm.references.timing import PathLimits, SegmentProfile, default_smoothing, plan_segment, whole_samples

_REPLANS = 8
_RETRIES = 12
_Y3_STEP = 1e-4  # step in sigma of the central difference of a joint path's d2y/dsigma2


@dataclass(frozen=True, eq=False)
class _Curve:
    """``q(sigma)`` of one segment with its first two derivatives, and the grid it was built on."""

    geo: PoseSegmentGeometry | JointSegmentGeometry
    grid: np.ndarray
    spline: CubicSpline | None  # None: a joint segment (exact line)

    def evaluate(self, sigma: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        if self.spline is None:
            return self.geo.evaluate(sigma)  # type: ignore[return-value]
        s = np.clip(sigma, 0.0, self.geo.length)
        return self.spline(s), self.spline(s, 1), self.spline(s, 2)

    def fine(self) -> np.ndarray:
        """The grid and its midpoints."""
        g = self.grid
        return np.sort(np.concatenate([g, 0.5 * (g[1:] + g[:-1])]))


# -- the joint path --------------------------------------------------------------------------
def _check_joints(model: RobotModel, q: np.ndarray, segment: int, what: str) -> None:
    lo, hi = np.asarray(model.q_min), np.asarray(model.q_max)
    below, above = lo - q, q - hi
    bad = np.maximum(below, above)
    if np.any(bad > 0.0):
        j = int(np.argmax(bad))
        side, lim = ("lower", lo[j]) if below[j] > above[j] else ("upper", hi[j])
        raise PathError(segment, f"{what} puts joint {j + 1} ({model.joint_names[j]!r}) at {q[j]:.6g}, "
                        f"{bad[j]:.3g} beyond its {side} limit {lim:.6g}", reason="joint range", joint=j + 1)


def _default_seed(model: RobotModel) -> np.ndarray:
    lo, hi = np.asarray(model.q_min, dtype=float), np.asarray(model.q_max, dtype=float)
    mid = np.where(np.isfinite(lo) & np.isfinite(hi), 0.5 * (lo + hi), 0.0)
    return np.clip(mid, lo, hi)


def _check_reach(model: RobotModel, path: PosePath) -> None:
    r = reach(model, path.frame)
    for geo, seg in zip(path.geometry, path.segments, strict=True):
        points = [geo.end.position] + ([seg.via] if isinstance(seg, PoseArc) else [])
        for p in points:
            d = float(np.linalg.norm(p))
            if d > r * (1.0 + 1e-9) + 1e-9:
                raise PathError(geo.index, f"reaches {_fmt(p)}, {d:.6g} m from the base of {model.name}, beyond "
                                f"the reach of frame {path.frame!r} ({r:.6g} m at most)", reason="outside reach",
                                target=geo.end.transform)
        if geo.length > 2.0 * math.pi * r + 1e-9 and geo.kind != "rotation":
            raise PathError(geo.index, f"is {geo.length:.6g} m long: it cannot stay within the reach of frame "
                            f"{path.frame!r} ({r:.6g} m); check the units (m, rad)", reason="outside reach",
                            target=geo.end.transform)


def _pose_curves(model: RobotModel, path: PosePath, q_seed: object, posture: object, posture_cost: float,
                 solver: str | None, ds: float) -> tuple[list[_Curve], DiffIK]:
    ik = DiffIK(model, path.frame, solver=solver, posture_cost=posture_cost)
    _check_reach(model, path)
    if path.q_start is not None:
        if q_seed is not None:
            raise ParameterError("q_seed", "the path starts at a joint vector: it needs no IK seed", q_seed)
        if path.q_start.shape != (model.nq,):
            raise ParameterError("path.q_start", f"has {path.q_start.shape[0]} joints, {model.name} has {model.nq}",
                                 path.q_start)
        q0 = np.array(path.q_start, dtype=float)
        _check_joints(model, q0, 0, "the start configuration")
    else:
        seed = _default_seed(model) if q_seed is None else np.array(model._vector(q_seed, "q_seed"))
        ik.set_posture(seed)
        q0, ep, er, _ = ik.solve(path.start, ik.clip(seed), iterations=START_ITERATIONS)
        if q0 is None:
            free = _free_solve(ik, path.start, seed)
            if free is not None and np.any(ik.outside(free) > 0.0):
                out = ik.outside(free)
                j = int(np.argmax(out))
                raise PathError(0, f"the start pose {path.start!r} needs joint {j + 1} ({model.joint_names[j]!r}) "
                                f"{out[j]:.3g} beyond its limits [{ik.q_min[j]:.6g}, {ik.q_max[j]:.6g}] (IK from "
                                f"q_seed {_fmt(seed)}); give another q_seed or start at a joint vector",
                                s=0.0, target=path.start.transform, reason="joint range", joint=j + 1)
            raise PathError(0, f"the start pose {path.start!r} is out of reach of frame {path.frame!r} from q_seed "
                            f"{_fmt(seed)}: {ep:.3g} m and {er:.3g} rad of pose error remain; give another q_seed "
                            "or start at a joint vector", s=0.0, target=path.start.transform, reason="outside reach")
    ik.set_posture(q0)
    blend = None
    if posture is not None:  # from q0 to the posture along the whole path, by a smoothstep
        target = np.array(model._vector(posture, "posture"), dtype=float)
        total = path.length

        def blend(offset: float) -> Callable[[float], np.ndarray]:
            def at(sigma: float) -> np.ndarray:
                lam = min(max((offset + sigma) / total, 0.0), 1.0)
                return q0 + lam * lam * (3.0 - 2.0 * lam) * (target - q0)
            return at
    curves = []
    q = q0
    offset = 0.0
    for geo in path.geometry:
        seg = ik.track(geo, q, ds, posture=None if blend is None else blend(offset))
        curves.append(_Curve(geo, seg.sigma, CubicSpline(seg.sigma, seg.q, axis=0)))
        q = seg.q[-1]
        offset += geo.length
    return curves, ik


def _free_solve(ik: DiffIK, pose: Pose, seed: np.ndarray) -> np.ndarray | None:
    """The start pose's IK without joint limits (to tell a limit from the reach), or None if it fails too."""
    q, err, _ = ik.pink(seed, pose.position, pose.rotation, START_ITERATIONS, limits=False)
    if err > REFINE_FROM:
        return None
    q, ep, er = ik.refine(q, pose.position, pose.rotation)
    return q if max(ep, er) <= ACCEPT_TOL else None


def _joint_curves(model: RobotModel, path: JointPath) -> tuple[list[_Curve], str]:
    if path.nq != model.nq:
        raise ParameterError("path.waypoints", f"have {path.nq} joints, {model.name} has {model.nq}",
                             path.waypoints)
    for i, w in enumerate(path.waypoints):
        _check_joints(model, w, max(i - 1, 0), f"waypoint {i}")
    frame = model.frame_names[-1] if path.frame is None else model._frame(path.frame)
    return [_Curve(g, np.array([0.0, g.length]), None) for g in path.geometry], frame


# -- timing ----------------------------------------------------------------------------------
def _timeline(profiles: list, lengths: np.ndarray, Ts: float, n_start: int, n_end: int) -> dict[str, np.ndarray]:
    """Per sample: the segment (-1 in the holds), the one to evaluate, local sigma and its derivatives."""
    n_path = sum(p.n_samples for p in profiles)
    K = n_start + n_path + 1 + n_end
    seg = np.full(K, -1, dtype=int)
    which = np.zeros(K, dtype=int)
    local, s1, s2, s3 = np.zeros(K), np.zeros(K), np.zeros(K), np.zeros(K)
    offset = np.zeros(K)
    times = np.zeros((len(profiles), 2))
    k0 = n_start
    start = 0.0
    for i, prof in enumerate(profiles):
        last = i == len(profiles) - 1
        n = prof.n_samples + (1 if last else 0)
        ks = np.arange(k0, k0 + n)
        tau = (ks - k0) * Ts
        if last:
            tau[-1] = prof.duration  # exactly at rest at the end
        local[ks], s1[ks], s2[ks], s3[ks] = prof.evaluate(tau)
        seg[ks] = which[ks] = i
        offset[ks] = start
        times[i] = (k0 * Ts, (k0 + prof.n_samples) * Ts)
        start += float(lengths[i])
        k0 += prof.n_samples
    tail = slice(k0 + 1, K)
    which[tail] = len(profiles) - 1
    local[tail] = lengths[-1]
    offset[tail] = start - lengths[-1]
    return {"t": np.arange(K) * Ts, "segment": seg, "which": which, "local": local, "sigmad": s1, "sigmadd": s2,
            "sigmaddd": s3, "sigma": offset + local, "segment_times": times}


def _joint_samples(curves: list[_Curve], tl: dict[str, np.ndarray], nq: int
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    K = len(tl["t"])
    q, qd, qdd = np.empty((K, nq)), np.empty((K, nq)), np.empty((K, nq))
    for i, c in enumerate(curves):
        m = tl["which"] == i
        if not np.any(m):
            continue
        q0, q1, q2 = c.evaluate(tl["local"][m])
        s1, s2 = tl["sigmad"][m][:, None], tl["sigmadd"][m][:, None]
        q[m], qd[m], qdd[m] = q0, q1 * s1, q2 * s1**2 + q1 * s2
    return q, qd, qdd


def _caps(curves: list[_Curve], limits: PathLimits, qd_max: np.ndarray, respect_joint_speed: bool
          ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per segment ``(v, a, j)`` within the arc cap and the joint-speed cap."""
    n = len(curves)
    v, a, j = np.full(n, limits.v_max), np.full(n, limits.a_max), np.full(n, limits.j_max)
    for i, c in enumerate(curves):
        if math.isfinite(getattr(c.geo, "radius", math.inf)):
            v[i] = min(v[i], math.sqrt(limits.a_max * c.geo.radius))
        q1 = c.evaluate(c.fine())[1]
        sens = np.max(np.abs(q1), axis=0)
        if respect_joint_speed:
            with np.errstate(divide="ignore", over="ignore"):
                v[i] = min(v[i], SPEED_MARGIN * float(np.min(qd_max / sens)))
    return v, a, j


def _segment_of(tl: dict[str, np.ndarray], k: int) -> int:
    """The segment of sample ``k`` (in a hold: the segment next to it)."""
    return int(tl["segment"][k]) if tl["segment"][k] >= 0 else int(tl["which"][k])


# -- operation space -------------------------------------------------------------------------
def _refine_samples(ik: DiffIK, curves: list[_Curve], tl: dict[str, np.ndarray], q: np.ndarray) -> np.ndarray:
    out = np.array(q)
    for i, c in enumerate(curves):
        m = np.flatnonzero(tl["which"] == i)
        if not m.size:
            continue
        sig = tl["local"][m]
        uniq, first, inv = np.unique(sig, return_index=True, return_inverse=True)  # the holds repeat one sigma
        p = c.geo.evaluate(uniq)[0]
        R = c.geo.rotation(uniq)
        done = np.empty((len(uniq), q.shape[1]))
        for u in range(len(uniq)):
            done[u] = ik.refine(q[m[first[u]]], p[u], R[u])[0]
        out[m] = done[inv]
    return out


def _pose_outputs(curves: list[_Curve], tl: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    K = len(tl["t"])
    y, yd, ydd, yddd = (np.zeros((K, 3)) for _ in range(4))
    rot = np.empty((K, 3, 3))
    for i, c in enumerate(curves):
        m = tl["which"] == i
        if not np.any(m):
            continue
        sig = tl["local"][m]
        s1, s2, s3 = (tl[k][m][:, None] for k in ("sigmad", "sigmadd", "sigmaddd"))
        p, p1, p2, p3 = c.geo.evaluate(sig)
        y[m], yd[m] = p, p1 * s1
        ydd[m] = p2 * s1**2 + p1 * s2
        yddd[m] = p3 * s1**3 + 3.0 * p2 * s1 * s2 + p1 * s3
        rot[m] = c.geo.rotation(sig)
    return {"y": y, "yd": yd, "ydd": ydd, "yddd": yddd, "rotation": rot}


def _joint_outputs(model: RobotModel, frame: str, curves: list[_Curve], tl: dict[str, np.ndarray], q: np.ndarray
                   ) -> dict[str, np.ndarray]:
    K = len(tl["t"])
    y, yd, ydd, yddd = (np.zeros((K, 3)) for _ in range(4))
    rot = np.empty((K, 3, 3))
    h = _Y3_STEP
    for k in range(K):
        c = curves[tl["which"][k]]
        u = c.geo.direction  # type: ignore[union-attr]
        y[k], rot[k] = model.frame_placement(q[k], frame)
        s1, s2, s3 = tl["sigmad"][k], tl["sigmadd"][k], tl["sigmaddd"][k]
        if s1 == 0.0 and s2 == 0.0 and s3 == 0.0:
            continue
        y1 = model.frame_jacobian(q[k], frame)[:3] @ u
        y2 = model.frame_jdot_qd(q[k], u, frame)[:3]
        y3 = (model.frame_jdot_qd(q[k] + h * u, u, frame)[:3] - model.frame_jdot_qd(q[k] - h * u, u, frame)[:3]) \
            / (2.0 * h)
        yd[k] = y1 * s1
        ydd[k] = y2 * s1**2 + y1 * s2
        yddd[k] = y3 * s1**3 + 3.0 * y2 * s1 * s2 + y1 * s3
    return {"y": y, "yd": yd, "ydd": ydd, "yddd": yddd, "rotation": rot}


# -- the limit-aware law, for n joints --------------------------------------------------------
def _usage(model: RobotModel, curve: _Curve, profile: object, jl: JointLimits, Ts: float) -> LimitUsage:
    n = int(round(profile.duration / Ts)) * FINE  # type: ignore[attr-defined]
    tau = np.arange(n + 1) * (Ts / FINE)
    s0, s1, s2, _ = profile.evaluate(tau)  # type: ignore[attr-defined]
    q, q1, q2 = curve.evaluate(s0)
    qd = q1 * s1[:, None]
    qdd = q2 * (s1**2)[:, None] + q1 * s2[:, None]
    nq = q.shape[1]
    at: dict = {}

    def share(values: np.ndarray, lim: np.ndarray | None, key: str) -> np.ndarray:
        if lim is None:
            return np.zeros(nq)
        with np.errstate(divide="ignore", invalid="ignore"):
            r = np.abs(values) / lim
        r = np.where(np.abs(values) <= 1e-12, 0.0, r)
        k, j = np.unravel_index(int(np.argmax(r)), r.shape)
        at[key] = (float(s0[k]), int(j))
        return r.max(axis=0)

    tau_share = np.zeros(nq)
    if jl.tau_max is not None:
        torques = np.array([model.inverse_dynamics(q[k], qd[k], qdd[k]) for k in range(len(q))])
        tau_share = share(torques, jl.tau_max, "tau")
    return LimitUsage(qd=share(qd, jl.qd_max, "qd"), tau=tau_share, qdd=share(qdd, jl.qdd_max, "qdd"), at=at)


def _plan_limits(model: RobotModel, curve: _Curve, limits: PathLimits, jl: JointLimits, Ts: float, T_f: float,
                 candidate: SegmentProfile) -> tuple[SegmentProfile | LimitAwareProfile, LimitUsage,
                                                     tuple[MarginNote, ...]]:
    """One segment within the path limits and ``fraction`` of the joint limits: the candidate, or TOPP-RA.

    A joint whose gravity torque alone needs more than ``fraction tau_max`` somewhere on the segment,
    but no more than ``tau_max``, is planned within the reduced bound of
    :func:`~mpcarm.references.limit_aware.reduced_fraction` (``g_peak + fraction (tau_max - g_peak)``),
    as on the paper's arm, and gets a :class:`~mpcarm.references.MarginNote`; gravity beyond
    ``tau_max`` (the arm cannot hold the pose) is a :class:`mpcarm.PathError`.
    """
    import toppra

    f = jl.fraction
    geo = curve.geo
    nq = model.nq
    grid = np.linspace(0.0, geo.length, int(np.clip(math.ceil(geo.length / TOPP_STEP) + 1, 101, 3001)))
    q_grid = curve.evaluate(grid)[0]
    moving = np.max(np.abs(curve.evaluate(grid)[1]), axis=0) > 1e-9
    tau_frac = np.full(nq, f)
    g_peak = None
    if jl.tau_max is not None:
        grav = np.array([model.gravity(qk) for qk in q_grid])
        g_peak = np.abs(grav).max(axis=0)
        share = g_peak / jl.tau_max
        if np.any(share > 1.0):
            j = int(np.argmax(share))
            k = int(np.argmax(np.abs(grav[:, j])))
            raise PathError(geo.index, f"the gravity torque of joint {j + 1} ({model.joint_names[j]!r}) reaches "
                            f"{grav[k, j]:.6g} N m, more than its tau_max = {jl.tau_max[j]:.6g} N m: the arm "
                            "cannot hold this pose, so no speed keeps the joint within its torque limit (a "
                            "stronger drive, a [limits] tau_max above it, another path, or time_law='path')",
                            s=float(grid[k]), reason="torque", joint=j + 1)
        tau_frac = np.where(share > f, reduced_fraction(g_peak, jl.tau_max, f), f)

    def notes(usage: LimitUsage) -> tuple[MarginNote, ...]:
        if g_peak is None:
            return ()
        return tuple(MarginNote(segment=geo.index, joint=j + 1, reason="gravity", gravity=float(g_peak[j]),
                                tau_max=float(jl.tau_max[j]), fraction=f, bound=float(tau_frac[j] * jl.tau_max[j]),
                                torque=float(usage.tau[j] * jl.tau_max[j]))
                     for j in range(nq) if tau_frac[j] > f)

    usage = _usage(model, curve, candidate, jl, Ts)
    if _fits(usage, f, tau_frac):
        return candidate, usage, notes(usage)

    class _Augmented(toppra.interpolator.AbstractGeometricPath):
        def __call__(self, path_positions: object, order: int = 0) -> np.ndarray:
            s = np.asarray(path_positions, dtype=float)
            sig = np.atleast_1d(s)
            qs = curve.evaluate(sig)[order]
            extra = {0: sig, 1: np.ones_like(sig), 2: np.zeros_like(sig)}[order]
            out = np.column_stack([qs, extra])
            return out[0] if s.ndim == 0 else out

        @property
        def dof(self) -> int:
            return nq + 1

        @property
        def path_interval(self) -> np.ndarray:
            return np.array([0.0, geo.length])

    tpath = _Augmented()
    qd_lim = np.where(moving, f * jl.qd_max, 1.0)
    tau_lim = None if jl.tau_max is None else tau_frac * jl.tau_max
    qdd_lim = None if jl.qdd_max is None else f * jl.qdd_max
    v_cap = limits.v_max
    if math.isfinite(getattr(geo, "radius", math.inf)):
        v_cap = min(v_cap, math.sqrt(limits.a_max * geo.radius))
    for _ in range(_RETRIES):
        cons = [toppra.constraint.JointVelocityConstraint(np.concatenate([qd_lim, [v_cap]])),
                _second_order(model, tau_lim, limits.a_max, qdd_lim)]
        algo = toppra.algorithm.TOPPRA(cons, tpath, gridpoints=grid, solver_wrapper="seidel")
        _, sd, _ = algo.compute_parameterization(0.0, 0.0)
        if sd is None or algo.problem_data.return_code != toppra.algorithm.ParameterizationReturnCode.Ok \
                or np.min(np.asarray(sd)[1:-1] ** 2) <= 0.0:
            raise PathError(geo.index, f"no timing keeps limit_fraction {f:g} of the joint limits (TOPP-RA finds no "
                            "parameterization): loosen them, or use time_law='path'", reason="limits")
        x = np.maximum(np.asarray(sd, dtype=float) ** 2, 0.0)
        prof = LimitAwareProfile(grid, x, Ts, limits.j_max, T_f if T_f > 0.0 else Ts)
        usage = _usage(model, curve, prof, jl, Ts)
        if _fits(usage, f, tau_frac):
            return prof, usage, notes(usage)
        qd_lim = qd_lim * np.minimum(1.0, f / np.maximum(usage.qd, 1e-300) * 0.995)
        if tau_lim is not None:
            tau_lim = tau_lim * np.minimum(1.0, tau_frac / np.maximum(usage.tau, 1e-300) * 0.995)
        if qdd_lim is not None:
            qdd_lim = qdd_lim * np.minimum(1.0, f / np.maximum(usage.qdd, 1e-300) * 0.995)
    worst = max(float(np.max(usage.qd)), float(np.max(usage.qdd)), float(np.max(usage.tau / tau_frac * f)))
    raise PathError(geo.index, f"could not keep limit_fraction {f:g} of the joint limits after {_RETRIES} re-plans "
                    f"(uses {worst:.4g}): loosen them, or use time_law='path'", reason="limits")


def _second_order(model: RobotModel, tau_lim: np.ndarray | None, a_max: float, qdd_lim: np.ndarray | None):  # noqa: ANN202
    import toppra

    nq = model.nq

    def inv_dyn(qa: np.ndarray, qda: np.ndarray, qdda: np.ndarray) -> np.ndarray:
        parts = []
        if tau_lim is not None:
            q, qd = np.ascontiguousarray(qa[:nq], dtype=float), np.ascontiguousarray(qda[:nq], dtype=float)
            M, C, g = model.terms(q, qd)
            parts.append(M @ qdda[:nq] + C @ qd + g)
        parts.append(qdda[nq:])
        if qdd_lim is not None:
            parts.append(qdda[:nq])
        return np.concatenate(parts)

    hi = ([] if tau_lim is None else [tau_lim]) + [[a_max]] + ([] if qdd_lim is None else [qdd_lim])
    hi = np.concatenate(hi)
    m = len(hi)
    F = np.vstack([np.eye(m), -np.eye(m)])
    gv = np.concatenate([hi, hi])
    return toppra.constraint.SecondOrderConstraint(
        inv_dyn, lambda _q: F, lambda _q: gv, nq + 1,
        discretization_scheme=toppra.constraint.DiscretizationType.Interpolation)


# -- the entry point -------------------------------------------------------------------------
def make_pose_reference(
    model: RobotModel,
    path: PosePath | JointPath,
    limits: PathLimits,
    Ts: float = 0.01,
    hold_start: float = 0.0,
    hold_end: float = 0.0,
    *,
    time_law: str = "path",
    joint_limits: JointLimits | None = None,
    qdd_max: object = None,
    respect_joint_speed: bool = True,
    smoothing: float | None = None,
    q_seed: object = None,
    posture: object = None,
    posture_cost: float = POSTURE_COST,
    solver: str | None = None,
    ds: float = GRID_STEP,
) -> JointReference:
    """Time a pose path (or joint waypoints) of any arm and sample its joint reference at ``Ts``.

    Parameters
    ----------
    model : RobotModel
        The arm. A :class:`~mpcarm.references.PosePath` needs a Pinocchio model
        (:class:`mpcarm.model.PinocchioModel`: pink's IK); a :class:`~mpcarm.references.JointPath`
        any RobotModel. Its ``q_min``, ``q_max`` bound the joints, its ``qd_max`` the speeds.
    path : PosePath or JointPath
        The path.
    limits : PathLimits
        Limits on the path parameter (m/s, m/s^2, m/s^3 for a pose path; rad/s, ... in joint space
        for a joint path).
    Ts : float
        Sample period (s), in (0, 1].
    hold_start, hold_end : float
        Time at rest before and after the path (s), >= 0; rounded up to whole samples.
    time_law : {"path", "limits"}
        ``"path"`` (default): the path limits, the joint-speed caps and ``qdd_max`` (see the module).
        ``"limits"``: each segment whose path-law timing uses more than ``joint_limits.fraction`` of a
        joint limit (speed, torque by :meth:`RobotModel.terms`, acceleration; verified on a grid
        twice as fine as ``Ts``) is re-timed by TOPP-RA on ``[q(sigma), sigma]`` and the two moving
        averages of :class:`~mpcarm.references.LimitAwareProfile`, re-planned with lowered limits
        until the verification passes (at most 12 times). Unlike the paper arm's law, a segment on
        which a joint's gravity torque alone needs more than ``fraction tau_max`` (but not more than
        ``tau_max``) is planned within a reduced margin, as on the paper's arm (``ref.planner_notes``,
        a :class:`mpcarm.PlannerWarning` each); gravity beyond ``tau_max`` is refused
        (``reason == "torque"``).
    joint_limits : JointLimits, optional
        The limits of ``time_law="limits"``; by default the model's ``qd_max`` and ``tau_max`` (and
        ``qdd_max``) at :data:`~mpcarm.references.DEFAULT_FRACTION`.
    qdd_max : array_like or float, optional
        Joint acceleration limits (rad/s^2, > 0) the path law keeps (step 2 of the module).
    respect_joint_speed : bool
        Lower each segment's speed so that the joints keep ``qd_max`` (default); if False a path that
        exceeds them raises.
    smoothing : float, optional
        Width of the moving average (s); default :func:`~mpcarm.references.default_smoothing`.
    q_seed : array_like, shape (nq,), optional
        Seed of the start pose's IK when ``path`` starts at a pose (default: the middle of each
        joint's range, 0 where it has none).
    posture : array_like, shape (nq,), optional
        Posture target of a redundant arm's null space. By default the start configuration (the
        null space then stays as close to it as the path allows). A posture given here is blended
        in along the path, ``q_start + b(lambda) (posture - q_start)`` with ``lambda`` the fraction
        of the path's length travelled and ``b = 3 lambda^2 - 2 lambda^3``, so that the arm turns
        its null space towards it smoothly and ends closest to it.
    posture_cost : float
        Weight of the posture task (see :mod:`mpcarm.references.diff_ik`).
    solver : str, optional
        qpsolvers solver for pink (default ``daqp``).
    ds : float
        Spacing of the IK grid (m), > 0.

    Returns
    -------
    JointReference
        ``q``, ``qd``, ``qdd`` (K, nq); ``y``, ``yd``, ``ydd``, ``yddd`` the frame's position and its
        derivatives (K, 3); ``rotation`` (K, 3, 3); ``point`` the frame; ``elbow`` ``""``, ``s`` 0.

    Raises
    ------
    PathError
        A pose out of reach (``reason`` ``"outside reach"``), a path or waypoint beyond the joint
        limits (``"joint range"``, ``joint`` 1-based), a jump of the IK (``"joint jump"``), joint
        speeds beyond ``qd_max`` with ``respect_joint_speed=False`` (``"joint speed"``), or no
        limit-aware timing (``"limits"``, ``"torque"``); ``segment`` names the segment.
    ParameterError
        Malformed arguments (a :class:`~mpcarm.ModelError` for a model without Pinocchio or an
        unknown frame).
    """
    if time_law == "limits":  # one-off cost, not planning
        import toppra  # noqa: F401
    t_start = time.perf_counter()
    if not isinstance(model, RobotModel):
        raise ParameterError("model", f"must be a RobotModel, got {type(model).__name__}", model)
    if not isinstance(path, PosePath | JointPath):
        raise ParameterError("path", f"must be a PosePath or a JointPath, got {type(path).__name__}", path)
    if not isinstance(limits, PathLimits):
        raise ParameterError("limits", f"must be PathLimits, got {type(limits).__name__}", limits)
    if time_law not in TIME_LAWS:
        raise ParameterError("time_law", f"must be one of {TIME_LAWS}, got {time_law!r}", time_law)
    Ts = number("Ts", Ts, lower=0.0, strict=True)
    if Ts > 1.0:
        raise ParameterError("Ts", f"must lie in (0, 1] s, got {Ts}", Ts)
    hold_start = number("hold_start", hold_start, lower=0.0)
    hold_end = number("hold_end", hold_end, lower=0.0)
    ds = number("ds", ds, lower=0.0, strict=True)
    T_f = default_smoothing(limits, Ts) if smoothing is None else \
        whole_samples(number("smoothing", smoothing, lower=0.0), Ts) * Ts
    nq = model.nq
    qdd_lim = None if qdd_max is None else joint_vector("qdd_max", qdd_max, nq, positive=True)
    if time_law == "limits":
        if joint_limits is None:
            joint_limits = JointLimits(qd_max=np.asarray(model.qd_max), tau_max=np.asarray(model.tau_max),
                                       qdd_max=qdd_lim)
        if not isinstance(joint_limits, JointLimits):
            raise ParameterError("joint_limits", f"must be JointLimits, got {type(joint_limits).__name__}",
                                 joint_limits)
        joint_limits = joint_limits.for_joints(nq)
    qd_max = np.asarray(model.qd_max, dtype=float)

    ik: DiffIK | None = None
    if isinstance(path, PosePath):
        curves, ik = _pose_curves(model, path, q_seed, posture, posture_cost, solver, ds)
        frame = path.frame
    else:
        if q_seed is not None:
            raise ParameterError("q_seed", "a joint path starts at its first waypoint: it needs no IK seed", q_seed)
        curves, frame = _joint_curves(model, path)
    lengths = np.array([c.geo.length for c in curves])
    v, a, j = _caps(curves, limits, qd_max, respect_joint_speed)
    n_start, n_end = whole_samples(hold_start, Ts), whole_samples(hold_end, Ts)
    for _ in range(_REPLANS + 1):
        profiles = []
        for i in range(len(curves)):
            try:
                profiles.append(plan_segment(lengths[i], v[i], a[i], j[i], Ts, smoothing=T_f))
            except MpcarmError as exc:
                if isinstance(exc, ParameterError | PathError):
                    raise
                raise PathError(i, f"cannot be timed: {exc}; check the path limits and Ts", reason="timing") from exc
        tl = _timeline(profiles, lengths, Ts, n_start, n_end)
        q, qd, qdd = _joint_samples(curves, tl, nq)
        with np.errstate(divide="ignore", invalid="ignore"):
            r_v = np.where(np.abs(qd) > 0.0, np.abs(qd) / qd_max, 0.0)
            r_a = np.zeros_like(r_v) if qdd_lim is None else np.abs(qdd) / qdd_lim
        seg = tl["segment"]
        worst_v = np.array([r_v[seg == i].max(initial=0.0) for i in range(len(curves))])
        worst_a = np.array([r_a[seg == i].max(initial=0.0) for i in range(len(curves))])
        if np.all(worst_v <= 1.0 + 1e-9) and np.all(worst_a <= 1.0 + 1e-9):
            break
        if not respect_joint_speed and np.any(worst_v > 1.0 + 1e-9):
            k, jj = np.unravel_index(int(np.argmax(r_v)), r_v.shape)
            i = _segment_of(tl, int(k))
            raise PathError(i, f"joint {jj + 1} ({model.joint_names[jj]!r}) speed {qd[k, jj]:.6g} exceeds qd_max = "
                            f"{qd_max[jj]:.6g} at t = {tl['t'][k]:.6g} s: lower v_max (or use "
                            "respect_joint_speed=True)", reason="joint speed", joint=int(jj) + 1)
        for i in range(len(curves)):
            if worst_v[i] > 1.0 + 1e-9:
                v[i] *= SPEED_MARGIN / worst_v[i]
            if worst_a[i] > 1.0 + 1e-9:
                lam = math.sqrt(worst_a[i] / SPEED_MARGIN)
                v[i], a[i], j[i] = v[i] / lam, a[i] / lam**2, j[i] / lam**3
    else:  # pragma: no cover - the a-priori caps already suffice
        raise PathError(int(np.argmax(worst_v)), "could not bring the joints within qd_max (and qdd_max) by slowing "
                        "the segment", reason="joint speed")

    path_duration = float(sum(p.duration for p in profiles))
    usage = None
    notes: tuple[MarginNote, ...] = ()
    laws: tuple[str, ...] = ("path",) * len(curves)
    if time_law == "limits":
        assert joint_limits is not None
        timed = [_plan_limits(model, c, limits, joint_limits, Ts, T_f, p) for c, p in zip(curves, profiles,
                                                                                           strict=True)]
        profiles = [p for p, _, _ in timed]
        usage = tuple(u for _, u, _ in timed)
        notes = tuple(n for _, _, seg_notes in timed for n in seg_notes)
        laws = tuple("path" if isinstance(p, SegmentProfile) else "limits" for p in profiles)
        v = np.array([p.v_max for p in profiles])
        tl = _timeline(profiles, lengths, Ts, n_start, n_end)
        q, qd, qdd = _joint_samples(curves, tl, nq)

    if ik is not None:
        q = _refine_samples(ik, curves, tl, q)
        out = _pose_outputs(curves, tl)
    else:
        out = _joint_outputs(model, frame, curves, tl, q)
    ref = JointReference(
        Ts=Ts, t=tl["t"], q=q, qd=qd, qdd=qdd, segment=tl["segment"], sigma=tl["sigma"], sigmad=tl["sigmad"],
        sigmadd=tl["sigmadd"], sigmaddd=tl["sigmaddd"], segment_times=tl["segment_times"],
        segment_v_max=np.array(v, dtype=float), point=frame, s=0.0, elbow="", path=path, limits=limits,
        smoothing=T_f, time_law=time_law, path_limits_duration=path_duration,
        planning_time=time.perf_counter() - t_start, joint_limits=joint_limits if time_law == "limits" else None,
        limit_usage=usage, segment_law=laws, planner_notes=notes, **out,
    )
    for note in notes:  # once the whole path is planned: a refused path warns of nothing
        warnings.warn(note.message(), PlannerWarning, stacklevel=2)
    return ref
