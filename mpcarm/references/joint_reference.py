"""Joint references: the timed path mapped to the joints by the analytic inverse kinematics.

:func:`make_reference` builds a :class:`JointReference` sampled at ``Ts``:

1. :func:`check_path` validates the whole path before anything is timed: each segment is
   sampled every ``ds`` (2 mm by default), at least every 0.005 rad of orientation
   change, and at both ends; the batch goes through :meth:`mpcarm.Arm.ik`. A sample that
   is outside the reach or outside the joint ranges becomes a :class:`mpcarm.PathError`
   whose ``segment`` is the segment index, ``s`` the path parameter from the segment
   start (m), ``target`` the pose and ``reason`` the IK's reason. Samples close to a
   kinematic singularity (``cond(J) > 1e8``) or where the joint solution jumps are
   reported the same way (``reason`` ``"singular"`` or ``"joint jump"``).
2. Each segment gets a velocity limit: ``v_max``; on arcs at most ``sqrt(a_max R)`` (normal
   acceleration); and, with ``respect_joint_speed=True`` (the default), at most
   ``0.98 min_j qd_max_j / max_sigma |dq_j/dsigma|`` with ``dq/dsigma = J^-1 dg/dsigma``
   taken over the dense samples of step 1. Since ``qd = (dq/dsigma) sigma_dot``, this
   keeps every joint within its speed limit (the smoothed ``sigma_dot`` is an average
   of Ruckig's, so it stays within the segment's velocity limit).
3. Each segment is timed by a rest-to-rest Ruckig profile smoothed by a moving average
   over ``T_f = smoothing`` seconds (:mod:`mpcarm.references.timing`); the path stops at
   every junction with zero velocity, acceleration and jerk. The smoothing keeps the
   limits and makes the jerk continuous; every segment lasts ``T_f`` longer than its
   Ruckig profile. By default ``T_f = max(2 Ts, min(a_max / j_max, 0.1 s))`` rounded up
   to a whole number of samples (:func:`mpcarm.references.default_smoothing`);
   ``smoothing=0`` gives the unsmoothed Ruckig profiles (jerk piecewise constant).
4. At the samples: ``y = g(sigma)``, ``y_dot = g' sigma_dot``,
   ``y_ddot = g'' sigma_dot^2 + g' sigma_ddot``,
   ``y_dddot = g''' sigma_dot^3 + 3 g'' sigma_dot sigma_ddot + g' sigma_dddot``;
   ``q = ik(y)``, ``qd = J^-1 y_dot`` and ``qdd = J^-1 (y_ddot - Jdot qd)`` (batched
   ``numpy.linalg.solve``). With ``T_f > 0`` ``y_dddot`` is continuous, across the
   junctions too (``sigma_dot``, ``sigma_ddot`` and ``sigma_dddot`` vanish there).
   ``Jdot qd`` is the directional derivative of the analytic
   Jacobian along ``qd`` by a central difference,
   ``Jdot = |qd| (J(q + eta u) - J(q - eta u)) / (2 eta)``, ``u = qd / |qd|``,
   ``eta = 1e-5 rad`` (truncation error ~1e-10 relative).
5. The sampled joint speeds are checked against ``qd_max``. If one exceeds it, with
   ``respect_joint_speed=True`` the offending segment's velocity limit is scaled by
   ``0.98 qd_max / |qd|`` and the reference rebuilt (up to 5 times; in practice step 2
   already suffices); with ``respect_joint_speed=False`` a :class:`mpcarm.PathError`
   names the segment, the time and the joint (lower ``v_max``).
"""

from __future__ import annotations

import math
import time
import warnings
from dataclasses import dataclass

import numpy as np

from mpcarm._validate import number
from mpcarm.arm.arm import Arm
from mpcarm.exceptions import MpcarmError, ParameterError, PathError, PlannerWarning, UnreachableError
from mpcarm.references.limit_aware import (
    TIME_LAWS,
    JointLimits,
    LimitUsage,
    MarginNote,
    plan_limit_aware_segment,
)
from mpcarm.references.path import Path, SegmentGeometry, _fmt
from mpcarm.references.timing import (
    PathLimits,
    SegmentProfile,
    default_smoothing,
    plan_segment,
    whole_samples,
)

VALIDATION_STEP = 0.002
"""Default spacing (m) of the samples :func:`check_path` checks along each segment."""

ORIENTATION_STEP = 0.005
"""Largest orientation change (rad) between two samples of :func:`check_path`."""

MAX_COND = 1e8
"""Condition number of the Jacobian above which a sample counts as singular."""

SPEED_MARGIN = 0.98
"""Fraction of ``qd_max`` the velocity caps aim at."""

_REPLANS = 5


@dataclass(frozen=True, eq=False)
class SegmentSamples:
    """Dense validation samples of one segment (from :func:`check_path`).

    Attributes
    ----------
    sigma : numpy.ndarray, shape (n,)
        Path parameter from the segment start (m), from 0 to the length.
    y : numpy.ndarray, shape (n, 5)
        Poses (m, m, m, rad, rad).
    q : numpy.ndarray, shape (n, nj)
        Joint angles (rad).
    dq_dsigma : numpy.ndarray, shape (n, nj)
        ``J^-1 dg/dsigma`` (rad/m): joint speed per unit path speed.
    """

    sigma: np.ndarray
    y: np.ndarray
    q: np.ndarray
    dq_dsigma: np.ndarray


def _unreachable(
    err: UnreachableError, segment: int, sigma: np.ndarray, y: np.ndarray
) -> PathError:
    k = int(err.index[0]) if err.index else 0
    where = "joint ranges" if err.reason == "joint range" else "workspace"
    joint = f", joint {err.joint}" if err.joint is not None else ""
    detail = str(err).split(f"({err.reason}): ", 1)[-1]  # drop the IK's batch index
    return PathError(
        segment,
        f"leaves the {where} at y = {_fmt(y[k])} ({err.reason}{joint}): {detail}",
        s=float(sigma[k]),
        target=np.array(y[k]),
        reason=err.reason,
    )


def _check_segment(
    arm: Arm, path: Path, geo: SegmentGeometry, elbow: str, ds: float
) -> SegmentSamples:
    turn = float(np.max(np.abs(geo.end[3:] - geo.start[3:])))
    p = arm.params
    reach = p.h0 + p.l1 + p.l2 + p.l3 + p.l4 + p.l5 + p.l6 + path.s  # no point of the arm is farther out
    # A segment inside the reach is at most a circle of that radius long, and the tool angles
    # (sums of joint angles) cannot turn by more than the joint ranges allow: anything beyond
    # leaves the workspace, and would need an absurd number of validation samples.
    if not (math.isfinite(geo.length) and math.isfinite(turn)) or geo.length > 2.0 * math.pi * reach \
            or turn > float(np.sum(p.q_max - p.q_min)):
        raise PathError(
            geo.index,
            f"from {_fmt(geo.start)} to {_fmt(geo.end)} is {geo.length:.3g} m long and turns the tool by "
            f"{turn:.3g} rad: it cannot stay inside the workspace (reach {reach:.3g} m); check the units (m, rad)",
            target=geo.end.copy(), reason="outside reach",
        )
    n = max(2, math.ceil(geo.length / ds) + 1, math.ceil(turn / ORIENTATION_STEP) + 1)
    sigma = np.linspace(0.0, geo.length, n)
    y, g1, _, _ = geo.evaluate(sigma)
    try:
        q = arm.ik(y, point=path.point, s=path.s, elbow=elbow)
    except UnreachableError as err:
        raise _unreachable(err, geo.index, sigma, y) from err
    J = arm.jacobian(q, point=path.point, s=path.s)
    cond = np.linalg.cond(J)
    bad = ~np.isfinite(cond) | (cond > MAX_COND)
    if np.any(bad):
        k = int(np.argmax(bad))
        raise PathError(
            geo.index,
            f"passes through a kinematic singularity at y = {_fmt(y[k])}, q = {_fmt(q[k])} "
            f"(cond(J) = {cond[k]:.3g})",
            s=float(sigma[k]), target=y[k].copy(), reason="singular",
        )
    dq = np.linalg.solve(J, g1[..., None])[..., 0]
    step = np.abs(np.diff(q, axis=0))
    expected = np.maximum(np.abs(dq[:-1]), np.abs(dq[1:])) * np.diff(sigma)[:, None]
    jump = step > 0.05 + 3.0 * expected
    if np.any(jump):
        k = int(np.argwhere(jump)[0, 0]) + 1
        raise PathError(
            geo.index,
            f"the inverse-kinematics solution jumps at y = {_fmt(y[k])} "
            f"(from q = {_fmt(q[k - 1])} to {_fmt(q[k])}): the path crosses a singularity",
            s=float(sigma[k]), target=y[k].copy(), reason="joint jump",
        )
    return SegmentSamples(sigma, y, q, dq)


def check_path(
    arm: Arm, path: Path, elbow: str = "up", ds: float = VALIDATION_STEP
) -> list[SegmentSamples]:
    """Check that the whole path is reachable inside the joint ranges.

    Parameters
    ----------
    arm : Arm
        The arm.
    path : Path
        The path.
    elbow : {"up", "down"}
        IK branch.
    ds : float
        Sample spacing along each segment (m), > 0. Both ends are always sampled.

    Returns
    -------
    list of SegmentSamples
        One per segment.

    Raises
    ------
    PathError
        With ``segment`` (0-based), ``s`` (m from the segment start), ``target`` (the
        pose) and ``reason`` (``"outside reach"``, ``"joint range"``,
        ``"too close to the base axis"``, ``"singular"`` or ``"joint jump"``).
    """
    if not isinstance(arm, Arm):
        raise ParameterError("arm", f"must be an Arm, got {type(arm).__name__}", arm)
    if not isinstance(path, Path):
        raise ParameterError("path", f"must be a Path, got {type(path).__name__}", path)
    ds = number("ds", ds, lower=0.0, strict=True)
    return [_check_segment(arm, path, geo, elbow, ds) for geo in path.geometry]




def _readonly(a: np.ndarray) -> np.ndarray:
    a = np.ascontiguousarray(a)
    a.setflags(write=False)
    return a


@dataclass(frozen=True, eq=False)
class JointReference:
    """A timed path at sample period ``Ts``, in operation and joint coordinates.

    Built by :func:`make_reference`. All arrays are read-only, with ``K = len(self)``
    samples at ``t = k Ts``.

    Attributes
    ----------
    Ts : float
        Sample period (s).
    t : numpy.ndarray, shape (K,)
        Sample times (s), ``t[k] = k Ts``.
    y, yd, ydd, yddd : numpy.ndarray, shape (K, 5) or (K, 3)
        Operation coordinates ``[x, y, z, b_y, c_x]`` (m, rad) and their first three
        time derivatives (per s, s^2, s^3). ``yddd`` is continuous when
        ``smoothing > 0`` (piecewise continuous, jumping where Ruckig's jerk switches,
        when ``smoothing == 0``). For a general arm
        (:func:`~mpcarm.references.make_pose_reference`) the position of the frame
        ``point`` (K, 3) (m) and its derivatives; its orientation is :attr:`rotation`.
    q, qd, qdd : numpy.ndarray, shape (K, nj)
        Joint references (rad, rad/s, rad/s^2).
    segment : numpy.ndarray of int, shape (K,)
        Index of the segment being traversed: segment ``i`` covers its start sample up to
        (not including) the start sample of segment ``i + 1``; the last segment includes
        its end sample. ``-1`` during the holds before and after the path.
    sigma, sigmad, sigmadd, sigmaddd : numpy.ndarray, shape (K,)
        Path parameter from the *path* start (m, cumulative over segments) and its
        derivatives (m/s, m/s^2, m/s^3).
    segment_times : numpy.ndarray, shape (n_segments, 2)
        Start and end time of each segment (s).
    segment_v_max : numpy.ndarray, shape (n_segments,)
        Velocity limit each segment was planned with (m/s), after the arc and joint
        speed caps.
    point : str
        Operating point of ``y`` (for a general arm: the name of the frame).
    s : float
        Gripper stroke (m); 0 for a general arm.
    elbow : str
        IK branch of ``q``; ``""`` for a general arm.
    path : Path, PosePath or JointPath
        The path.
    limits : PathLimits
        The limits it was timed with.
    smoothing : float
        Width ``T_f`` (s) of the moving average applied to each segment's Ruckig profile,
        a whole number of periods ``Ts``; 0 means none. Each segment lasts ``T_f`` longer
        than its Ruckig profile, and the snap of ``sigma`` is within ``2 j_max / T_f``.
    time_law : {"path", "limits"}
        ``"path"``: timed by the path-parameter limits only; ``"limits"``: also within
        ``joint_limits`` (:mod:`mpcarm.references.limit_aware`).
    path_limits_duration : float
        Duration (s) of the motion, holds excluded, that the path-parameter limits alone
        give (the ``"path"`` law); equals :attr:`planned_duration` for that law.
    planning_time : float
        Wall time (s) :func:`make_reference` took (validation, timing, sampling), without
        the one-off import of toppra and load of the dynamics kernels.
    joint_limits : JointLimits or None
        The joint limits of the ``"limits"`` law.
    limit_usage : tuple of LimitUsage or None
        Per segment, the verified share of each joint limit (``"limits"`` law).
    segment_law : tuple of str
        Per segment, ``"path"`` (the path law's Ruckig profile already kept every limit) or
        ``"limits"`` (re-timed by TOPP-RA).
    planner_notes : tuple of MarginNote
        ``"limits"`` law: the segments and joints planned with less than the torque margin
        ``1 - fraction`` because gravity (or the timing) needs more, each with the bound it was
        planned within (:class:`~mpcarm.references.MarginNote`); empty when every joint kept the
        margin. :func:`make_reference` issues one :class:`mpcarm.PlannerWarning` per note.
    rotation : numpy.ndarray or None, shape (K, 3, 3)
        Orientation of the frame ``point`` at the samples (its axes as columns, base frame), for a
        general arm (:func:`~mpcarm.references.make_pose_reference`); ``None`` for the paper's arm,
        whose orientation is in ``y``.
    """

    Ts: float
    t: np.ndarray
    y: np.ndarray
    yd: np.ndarray
    ydd: np.ndarray
    yddd: np.ndarray
    q: np.ndarray
    qd: np.ndarray
    qdd: np.ndarray
    segment: np.ndarray
    sigma: np.ndarray
    sigmad: np.ndarray
    sigmadd: np.ndarray
    sigmaddd: np.ndarray
    segment_times: np.ndarray
    segment_v_max: np.ndarray
    point: str
    s: float
    elbow: str
    path: Path
    limits: PathLimits
    smoothing: float = 0.0
    time_law: str = "path"
    path_limits_duration: float = math.nan
    planning_time: float = 0.0
    joint_limits: JointLimits | None = None
    limit_usage: tuple[LimitUsage, ...] | None = None
    segment_law: tuple[str, ...] = ()
    planner_notes: tuple[MarginNote, ...] = ()
    rotation: np.ndarray | None = None

    def __post_init__(self) -> None:
        for name in ("t", "y", "yd", "ydd", "yddd", "q", "qd", "qdd", "segment", "sigma",
                     "sigmad", "sigmadd", "sigmaddd", "segment_times", "segment_v_max"):
            object.__setattr__(self, name, _readonly(getattr(self, name)))
        if self.rotation is not None:
            object.__setattr__(self, "rotation", _readonly(self.rotation))

    def __len__(self) -> int:
        return int(self.t.shape[0])

    @property
    def duration(self) -> float:
        """Time of the last sample (s)."""
        return float(self.t[-1])

    @property
    def planned_duration(self) -> float:
        """Duration of the motion, from the start of the first segment to the end of the last (s)."""
        return float(self.segment_times[-1, 1] - self.segment_times[0, 0])

    @property
    def x0(self) -> np.ndarray:
        """Initial state ``[q[0], qd[0]]``, shape (2 nj,) (rad, rad/s)."""
        return np.concatenate([self.q[0], self.qd[0]])

    def window(self, k: int, N: int, which: str = "q") -> np.ndarray:
        """Return the references at samples ``k+1 .. k+N``, shape (N, nj) (N, 5 or N, 3 for the poses).

        Parameters
        ----------
        k : int
            Current sample, >= 0.
        N : int
            Horizon length, >= 1.
        which : {"q", "qd", "qdd", "y", "yd", "ydd"}
            Which reference (default the joint angles q, rad).

        Returns
        -------
        numpy.ndarray, shape (N, nj), or (N, 5) (the paper's arm) or (N, 3) (a general arm's frame position)
            A copy. Samples past the end repeat the last sample.
        """
        for name, val, low in (("k", k, 0), ("N", N, 1)):
            if isinstance(val, bool) or not isinstance(val, int | np.integer) or val < low:
                raise ParameterError(name, f"must be an integer >= {low}, got {val!r}", val)
        if which not in ("q", "qd", "qdd", "y", "yd", "ydd"):
            raise ParameterError("which", f"unknown reference {which!r}", which)
        idx = np.minimum(np.arange(int(k) + 1, int(k) + int(N) + 1), len(self) - 1)
        return np.array(getattr(self, which)[idx])

    def __repr__(self) -> str:
        return (f"JointReference(K={len(self)}, Ts={self.Ts}, duration={self.duration:.6g} s, "
                f"point={self.point!r}, segments={len(self.segment_times)})")


def _sample(path: Path, profiles: list[SegmentProfile], Ts: float, n_start: int, n_end: int
            ) -> dict[str, np.ndarray]:
    """Operation-space samples of the timed path."""
    n_path = sum(p.n_samples for p in profiles)
    K = n_start + n_path + 1 + n_end
    y = np.empty((K, 5))
    yd, ydd, yddd = np.zeros((K, 5)), np.zeros((K, 5)), np.zeros((K, 5))
    seg = np.full(K, -1, dtype=int)
    sig, sigd, sigdd, sigddd = np.zeros(K), np.zeros(K), np.zeros(K), np.zeros(K)
    times = np.zeros((len(profiles), 2))
    y[: n_start + 1] = path.start
    k0 = n_start
    offset = 0.0
    for i, (geo, prof) in enumerate(zip(path.geometry, profiles, strict=True)):
        last = i == len(profiles) - 1
        n = prof.n_samples + (1 if last else 0)
        ks = np.arange(k0, k0 + n)
        tau = (ks - k0) * Ts
        if last:
            tau[-1] = prof.duration  # exactly at rest at the end
        s0, s1, s2, s3 = prof.evaluate(tau)
        g, g1, g2, g3 = geo.evaluate(s0)
        y[ks] = g
        yd[ks] = g1 * s1[:, None]
        ydd[ks] = g2 * (s1**2)[:, None] + g1 * s2[:, None]
        yddd[ks] = g3 * (s1**3)[:, None] + 3.0 * g2 * (s1 * s2)[:, None] + g1 * s3[:, None]
        seg[ks] = i
        sig[ks], sigd[ks], sigdd[ks], sigddd[ks] = offset + s0, s1, s2, s3
        times[i] = (k0 * Ts, (k0 + prof.n_samples) * Ts)
        offset += geo.length
        k0 += prof.n_samples
    y[k0 + 1:] = path.end
    sig[k0 + 1:] = offset
    return {"t": np.arange(K) * Ts, "y": y, "yd": yd, "ydd": ydd, "yddd": yddd, "segment": seg,
            "sigma": sig, "sigmad": sigd, "sigmadd": sigdd, "sigmaddd": sigddd,
            "segment_times": times}


def make_reference(
    arm: Arm,
    path: Path,
    limits: PathLimits,
    Ts: float = 0.01,
    hold_start: float = 0.0,
    hold_end: float = 0.0,
    *,
    respect_joint_speed: bool = True,
    elbow: str = "up",
    ds: float = VALIDATION_STEP,
    smoothing: float | None = None,
    time_law: str = "path",
    joint_limits: JointLimits | None = None,
) -> JointReference:
    """Time a path with Ruckig and map it to joint references sampled at ``Ts``.

    Parameters
    ----------
    arm : Arm
        The arm (geometry, joint ranges, ``params.qd_max``).
    path : Path
        The path in operation space.
    limits : PathLimits
        Velocity, acceleration and jerk limits on the path parameter.
    Ts : float
        Sample period (s), > 0.
    hold_start, hold_end : float
        Time at rest at the start and at the end of the path (s), >= 0; rounded up to a
        whole number of samples.
    respect_joint_speed : bool
        Lower each segment's velocity limit so that the joint speeds stay within
        ``arm.params.qd_max`` (default). If False, a path that exceeds them raises.
    elbow : {"up", "down"}
        IK branch.
    ds : float
        Spacing of the validation samples (m).
    smoothing : float or None
        Width ``T_f`` (s) of the moving average that smooths each segment's Ruckig
        profile, >= 0, rounded up to a whole number of samples. ``None`` (default):
        ``max(2 Ts, min(a_max / j_max, 0.1 s))`` rounded up to a whole number of samples
        (:func:`~mpcarm.references.default_smoothing`; 0.1 s for the demo limits).
        ``0``: no smoothing, the jerk is Ruckig's piecewise-constant one. The value used
        is ``ref.smoothing``.
    time_law : {"path", "limits"}
        ``"path"`` (default): the path-parameter limits only (steps 1-5 above).
        ``"limits"``: each segment is re-timed within the path-parameter limits *and*
        ``joint_limits.fraction`` of ``joint_limits`` (speeds, torques by the inverse
        dynamics of ``arm``, accelerations), by TOPP-RA and two moving averages, verified
        on a grid twice as fine as ``Ts`` (:mod:`mpcarm.references.limit_aware`). A
        segment whose path-law profile already keeps those limits keeps that profile.
    joint_limits : JointLimits, optional
        Required by ``time_law="limits"``.

    Returns
    -------
    JointReference

    Raises
    ------
    PathError
        The path leaves the workspace or the joint ranges, crosses a singularity (see
        :func:`check_path`), or, with ``respect_joint_speed=False``, exceeds a joint speed
        limit (``reason == "joint speed"``; the message names the segment, the time and
        the joint). With ``time_law="limits"``: no timing keeps the joint limits (a joint
        that must move has ``qd_max = 0``, a gravity torque above ``tau_max``, no timing within
        ``tau_max``, ...; the message names the segment and the joint, and how to proceed).
    ParameterError
        Malformed arguments.

    Warns
    -----
    PlannerWarning
        With ``time_law="limits"``, once per segment and joint planned with less than the
        torque margin ``1 - fraction`` (gravity leaves less, but not more than ``tau_max``):
        the message names the segment, the joint and the margin left (``ref.planner_notes``).
    """
    if time_law == "limits":  # one-off costs, not planning: toppra's import, the dynamics kernels' load
        import toppra  # noqa: F401

        if isinstance(arm, Arm):
            zero = np.zeros(len(arm.params.qd_max))
            arm.inverse_dynamics(zero, zero, zero)
    t_start = time.perf_counter()
    if time_law not in TIME_LAWS:
        raise ParameterError("time_law", f"must be one of {TIME_LAWS}, got {time_law!r}", time_law)
    if time_law == "limits" and not isinstance(joint_limits, JointLimits):
        raise ParameterError("joint_limits", "time_law='limits' needs JointLimits, got "
                             f"{type(joint_limits).__name__}", joint_limits)
    if isinstance(joint_limits, JointLimits) and isinstance(arm, Arm):
        joint_limits = joint_limits.for_joints(len(arm.params.qd_max))
    if not isinstance(limits, PathLimits):
        raise ParameterError("limits", f"must be PathLimits, got {type(limits).__name__}", limits)
    Ts = number("Ts", Ts, lower=0.0, strict=True)
    if Ts > 1.0:  # the controller's bound too (MPC); Ruckig cannot discretise much coarser
        raise ParameterError("Ts", f"must lie in (0, 1] s, got {Ts}", Ts)
    hold_start = number("hold_start", hold_start, lower=0.0)
    hold_end = number("hold_end", hold_end, lower=0.0)
    if smoothing is None:
        T_f = default_smoothing(limits, Ts)
    else:
        T_f = whole_samples(number("smoothing", smoothing, lower=0.0), Ts) * Ts
    samples = check_path(arm, path, elbow=elbow, ds=ds)
    qd_max = np.asarray(arm.params.qd_max, dtype=float)

    v_seg = np.full(len(path), limits.v_max)
    for i, geo in enumerate(path.geometry):
        if geo.kind == "arc":
            v_seg[i] = min(v_seg[i], math.sqrt(limits.a_max * geo.radius))
        if respect_joint_speed:
            sens = np.max(np.abs(samples[i].dq_dsigma), axis=0)  # rad/m per joint
            with np.errstate(divide="ignore", over="ignore"):
                cap = SPEED_MARGIN * float(np.min(qd_max / sens))
            v_seg[i] = min(v_seg[i], cap)

    n_start = whole_samples(hold_start, Ts)
    n_end = whole_samples(hold_end, Ts)
    for _ in range(_REPLANS + 1):
        profiles = []
        for i, (g, v) in enumerate(zip(path.geometry, v_seg, strict=True)):
            try:
                profiles.append(plan_segment(g.length, v, limits.a_max, limits.j_max, Ts, smoothing=T_f))
            except MpcarmError as exc:  # Ruckig failed (extreme limits or Ts): name the segment
                if isinstance(exc, (PathError, ParameterError)):
                    raise
                raise PathError(i, f"cannot be timed: {exc}; check the path limits (v_max, a_max, j_max) and Ts",
                                reason="timing") from exc
        data = _sample(path, profiles, Ts, n_start, n_end)
        y, seg = data["y"], data["segment"]
        try:
            q = arm.ik(y, point=path.point, s=path.s, elbow=elbow)
        except UnreachableError as err:  # pragma: no cover - check_path samples densely
            k = int(err.index[0]) if err.index else 0
            i = max(int(seg[k]), 0)
            local = data["sigma"] - np.concatenate([[0.0], np.cumsum(path.lengths)])[i]
            raise _unreachable(err, i, local, y) from err
        J = arm.jacobian(q, point=path.point, s=path.s)
        qd = np.linalg.solve(J, data["yd"][..., None])[..., 0]
        ratio = np.abs(qd) / qd_max
        worst = np.array([ratio[seg == i].max(initial=0.0) for i in range(len(path))])
        if np.all(worst <= 1.0 + 1e-9):
            break
        if not respect_joint_speed:
            k, j = np.unravel_index(int(np.argmax(ratio)), ratio.shape)
            i = int(seg[k])
            start = float(np.sum(path.lengths[:i]))
            raise PathError(
                i,
                f"joint {j + 1} speed {qd[k, j]:.6g} rad/s exceeds qd_max = {qd_max[j]:.6g} rad/s "
                f"at t = {data['t'][k]:.6g} s, y = {_fmt(y[k])}: lower v_max "
                "(or use respect_joint_speed=True)",
                s=float(data["sigma"][k] - start), target=y[k].copy(), reason="joint speed",
            )
        over = worst > 1.0 + 1e-9
        v_seg[over] *= SPEED_MARGIN / worst[over]
    else:  # pragma: no cover - the a-priori cap already suffices
        raise PathError(int(np.argmax(worst)), "could not bring the joint speeds within qd_max by lowering v_max",
                        reason="joint speed")

    path_duration = float(sum(p.duration for p in profiles))
    usage: tuple[LimitUsage, ...] | None = None
    notes: tuple[MarginNote, ...] = ()
    laws: tuple[str, ...] = ("path",) * len(path)
    if time_law == "limits":
        assert joint_limits is not None
        timed = []
        for i, geo in enumerate(path.geometry):
            sens = np.max(np.abs(samples[i].dq_dsigma), axis=0)
            with np.errstate(divide="ignore", over="ignore", invalid="ignore"):
                cap = SPEED_MARGIN * joint_limits.fraction * float(np.nanmin(joint_limits.qd_max / sens))
            v = min(v_seg[i], cap)
            candidate = (plan_segment(geo.length, v, limits.a_max, limits.j_max, Ts, smoothing=T_f)
                         if v > 0.0 else None)
            timed.append(plan_limit_aware_segment(arm, path, geo, limits, joint_limits, Ts, T_f, elbow,
                                                  candidate=candidate))
        profiles = [p for p, _, _ in timed]
        usage = tuple(u for _, u, _ in timed)
        notes = tuple(n for _, _, seg_notes in timed for n in seg_notes)
        laws = tuple("path" if isinstance(p, SegmentProfile) else "limits" for p in profiles)
        v_seg = np.array([p.v_max for p in profiles])
        data = _sample(path, profiles, Ts, n_start, n_end)
        y = data["y"]
        q = arm.ik(y, point=path.point, s=path.s, elbow=elbow)
        J = arm.jacobian(q, point=path.point, s=path.s)
        qd = np.linalg.solve(J, data["yd"][..., None])[..., 0]

    rhs = data["ydd"] - arm.jacobian_dot_qd(q, qd, path.point, path.s)
    qdd = np.linalg.solve(J, rhs[..., None])[..., 0]
    ref = JointReference(
        Ts=Ts, q=q, qd=qd, qdd=qdd, segment_v_max=v_seg.copy(), point=path.point, s=path.s,
        elbow=elbow, path=path, limits=limits, smoothing=T_f, time_law=time_law,
        path_limits_duration=path_duration, planning_time=time.perf_counter() - t_start,
        joint_limits=joint_limits if time_law == "limits" else None, limit_usage=usage, segment_law=laws,
        planner_notes=notes, **data,
    )
    for note in notes:  # once the whole path is planned: a refused path warns of nothing
        warnings.warn(note.message(), PlannerWarning, stacklevel=2)
    return ref
