"""Limit-aware time law: TOPP-RA for the speed profile, a double box filter for the jerk.

The path-parameter time law (:mod:`mpcarm.references.timing`) knows only ``v_max``,
``a_max`` and ``j_max`` of the path parameter. This one re-times the same geometric path
(lines, arcs, orientation) so that the joint speeds, the joint torques through the inverse
dynamics of the controller's model (payload included) and, if given, the joint
accelerations stay within a fraction ``fraction`` of their limits, while the path-parameter
limits still hold. Each segment is timed on its own, rest to rest, as by the path law.

Per segment:

1. **Geometric path in joint space.** ``q(sigma)`` is the analytic inverse kinematics of
   ``g(sigma)``; its derivatives are exact, ``q' = J^-1 g'`` and
   ``q'' = J^-1 (g'' - Jdot(q') q')``. TOPP-RA sees the augmented path ``[q(sigma), sigma]``
   (6 coordinates), so that the path parameter's own limits are constraints like the joints'.
2. **Candidate: the path law.** The Ruckig profile of the path law (speed cap
   ``0.98 fraction qd_max / max |q'|``) is checked against every limit on a fine grid
   (below). If it keeps them it is used as it is: it is already time-optimal under the
   path-parameter limits alone, so the joint limits cost nothing on that segment.
3. **TOPP-RA** (``toppra.algorithm.TOPPRA``, ``seidel`` solver) on a grid of ``sigma``
   with ``JointVelocityConstraint`` (``fraction qd_max`` and ``v_cap`` for ``sigma``, with
   ``v_cap = min(v_max, sqrt(a_max R))`` on arcs) and one ``SecondOrderConstraint`` whose
   rows are the five torques (``fraction tau_max``, by :meth:`mpcarm.Arm.inverse_dynamics`),
   the path acceleration (``a_max``) and, if given, the joint accelerations
   (``fraction qdd_max``). The result is the time-optimal ``sigma(t)`` with piecewise
   constant ``sigma_ddot`` (between grid points).
4. **Jerk limit, exactly.** ``sigma(t)`` is stretched in time by the factor ``lambda >= 1``
   that makes its duration a whole number of samples, then filtered by two moving
   averages of widths ``T1`` and ``T2`` (whole numbers of samples):
   ``sigma_f = B_T2 * B_T1 * sigma``. A moving average keeps the bounds of every derivative
   it averages, so ``0 <= sigma_dot <= v_cap`` and ``|sigma_ddot| <= a_max`` still hold; the
   first filter turns the jumps of ``sigma_ddot`` into ramps, with
   ``|sigma_dddot| <= (max sigma_ddot - min sigma_ddot) / T1``, and ``T1`` is chosen so that
   this is ``<= j_max``; the second (``T2``, the path law's default smoothing) makes the
   jerk continuous, its snap within ``2 j_max / T2``. The construction is exact: ``sigma``
   is a ``scipy.interpolate.PPoly`` and the filters are differences of its exact
   antiderivatives. It starts and ends at rest with zero acceleration and jerk, exactly at
   the segment's end.
5. **Verification.** The filter lags the time-optimal profile a little, so it may ask for
   slightly more than TOPP-RA allowed. The profile is mapped through the inverse
   kinematics on a grid ``FINE = 2`` times finer than ``Ts`` (the reference's samples included):
   ``qd = J^-1 g' sigma_dot``, ``qdd = J^-1 (g'' sigma_dot^2 + g' sigma_ddot - Jdot qd)``,
   ``tau = M qdd + N qd + g``. Where a limit is exceeded, the limit given to TOPP-RA for
   that joint is lowered by the ratio and step 3 is repeated (at most 12 times, else
   :class:`mpcarm.PathError`). The reference returned keeps ``fraction`` of every limit on
   that grid.

Infeasible paths raise :class:`mpcarm.PathError` with the segment, ``s`` and the joint: a
joint that must move but has a zero speed limit, a gravity torque above ``fraction
tau_max`` somewhere on the segment (no speed is slow enough), or a segment TOPP-RA finds
infeasible (the joint found by checking each joint's torque rows alone).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.interpolate import PPoly

from mpcarm._validate import joint_vector, number
from mpcarm.arm.arm import Arm
from mpcarm.arm.parameters import NJ
from mpcarm.exceptions import ParameterError, PathError
from mpcarm.references.path import Path, SegmentGeometry, _fmt
from mpcarm.references.timing import PathLimits, SegmentProfile, whole_samples

TIME_LAWS = ("path", "limits")
"""``"path"``: path-parameter limits only (:mod:`~mpcarm.references.timing`);
``"limits"``: also the joint limits (this module)."""

DEFAULT_FRACTION = 0.9
"""Default share of each joint limit the limit-aware reference may use."""

GRID_STEP = 0.002
"""Spacing (m) of TOPP-RA's grid of the path parameter (at least 100, at most 3000 points a segment)."""

FINE = 2
"""The verification grid is ``FINE`` times finer than the sample period."""

_RETRIES = 12
_TINY_SPEED = 1e-9  # rad/m: a joint whose dq/dsigma stays below this does not move


@dataclass(frozen=True, eq=False)
class JointLimits:
    """The joint limits a limit-aware reference keeps, and the share of them it may use.

    Parameters
    ----------
    qd_max : array_like, shape (5,)
        Joint speed limits (rad/s), >= 0 (0: the joint must not move).
    tau_max : array_like or None, shape (5,)
        Torque limits (N m), > 0, through the inverse dynamics of the arm the reference is
        planned for; ``None``: no torque limit.
    qdd_max : array_like or None, shape (5,)
        Joint acceleration limits (rad/s^2), > 0; ``None`` (default): none.
    fraction : float
        Share of each limit the reference may use, in (0, 1] (default 0.9); the rest is the
        controller's margin.

    Raises
    ------
    ParameterError
        A malformed limit or fraction; ``field`` names it.
    """

    qd_max: np.ndarray
    tau_max: np.ndarray | None = None
    qdd_max: np.ndarray | None = None
    fraction: float = DEFAULT_FRACTION

    def __post_init__(self) -> None:
        for name, lower_ok in (("qd_max", True), ("tau_max", False), ("qdd_max", False)):
            v = getattr(self, name)
            if v is None:
                if name == "qd_max":
                    raise ParameterError(name, "joint speed limits are required", v)
                continue
            arr = joint_vector(name, v, positive=True, allow_zero=lower_ok)
            arr.setflags(write=False)
            object.__setattr__(self, name, arr)
        f = number("fraction", self.fraction, lower=0.0, strict=True)
        if f > 1.0:
            raise ParameterError("fraction", f"must lie in (0, 1], got {f}", f)
        object.__setattr__(self, "fraction", f)


class LimitAwareProfile:
    """A rest-to-rest ``sigma(tau)`` from TOPP-RA, stretched and filtered twice (see the module).

    Has the interface of :class:`~mpcarm.references.timing.SegmentProfile` that
    :func:`~mpcarm.references.make_reference` uses (``evaluate``, ``snap``, ``duration``,
    ``n_samples``, ``length``, ``smoothing``).

    Attributes
    ----------
    length : float
        Segment length (m).
    Ts : float
        Sample period (s).
    topp_duration : float
        Duration of the stretched TOPP-RA profile (s), a whole number of samples.
    stretch : float
        Time-stretch factor ``lambda >= 1`` applied to TOPP-RA's profile.
    T1, T2 : float
        Widths of the two moving averages (s), whole numbers of samples.
    smoothing : float
        ``T1 + T2`` (s): how much longer the segment lasts than the stretched TOPP-RA profile.
    duration : float
        ``topp_duration + T1 + T2`` (s).
    n_samples : int
        ``round(duration / Ts)``.
    v_max, a_max, j_max : float
        Bounds that hold exactly on ``sigma``'s derivatives (m/s, m/s^2, m/s^3).
    """

    def __init__(self, grid: np.ndarray, x: np.ndarray, Ts: float, j_max: float, T2: float) -> None:
        sd = np.sqrt(np.maximum(x, 0.0))
        ds = np.diff(grid)
        u = (x[1:] - x[:-1]) / (2.0 * ds)
        dt = 2.0 * ds / (sd[:-1] + sd[1:])
        T0 = float(np.sum(dt))
        n0 = max(1, whole_samples(T0, Ts))
        lam = n0 * Ts / T0
        dt, sd, u = dt * lam, sd / lam, u / lam**2
        tb = np.concatenate([[0.0], np.cumsum(dt)])
        tb[-1] = n0 * Ts
        self.length = float(grid[-1])
        self.Ts = Ts
        self.stretch = lam
        self.topp_duration = n0 * Ts
        a_lo, a_hi = min(0.0, float(u.min())), max(0.0, float(u.max()))
        self.T1 = max(1, whole_samples((a_hi - a_lo) / j_max, Ts)) * Ts
        self.T2 = max(1, whole_samples(T2, Ts)) * Ts
        self.smoothing = self.T1 + self.T2
        self.duration = self.topp_duration + self.smoothing
        self.n_samples = n0 + round(self.smoothing / Ts)
        self.v_max, self.a_max = float(sd.max()), max(-a_lo, a_hi)
        self.j_max = (a_hi - a_lo) / self.T1
        # sigma(t) as a PPoly: 0 before, the TOPP-RA quadratics, L after (long enough for the filters)
        pad = self.smoothing + 1.0
        breaks = np.concatenate([[-pad], tb, [tb[-1] + pad]])
        n = len(tb) - 1
        c = np.zeros((3, n + 2))
        c[0, 1:-1] = u / 2.0
        c[1, 1:-1] = sd[:-1]
        c[2, 1:-1] = grid[:-1]
        c[2, -1] = self.length
        self._P = PPoly(c, breaks)
        self._P2 = self._P.antiderivative(2)
        self._derivs = [self._P2.derivative(k) for k in range(5)]  # P2, P1, P, P', P''

    def _combo(self, k: int, tau: np.ndarray) -> np.ndarray:
        f = self._derivs[k]
        T1, T2 = self.T1, self.T2
        return (f(tau) - f(tau - T1) - f(tau - T2) + f(tau - T1 - T2)) / (T1 * T2)

    def evaluate(self, tau: object) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Path parameter and its first three derivatives at local times ``tau`` (s).

        Returns
        -------
        sigma, sigma_d, sigma_dd, sigma_ddd : numpy.ndarray, shape (...)
            m, m/s, m/s^2, m/s^3; at rest (0, or ``length``) outside ``[0, duration]``.
        """
        tau = np.asarray(tau, dtype=float)
        inside = (tau > 0.0) & (tau < self.duration)
        sigma = np.where(tau >= self.duration, self.length,
                         np.where(inside, np.clip(self._combo(0, tau), 0.0, self.length), 0.0))
        out = [np.where(inside, self._combo(k, tau), 0.0) for k in (1, 2, 3)]
        out[0] = np.maximum(out[0], 0.0)
        return sigma, out[0], out[1], out[2]

    def snap(self, tau: object) -> np.ndarray:
        """Fourth derivative of ``sigma`` (m/s^4): piecewise linear-free, within ``2 j_max / T2``."""
        tau = np.asarray(tau, dtype=float)
        inside = (tau > 0.0) & (tau < self.duration)
        return np.where(inside, self._combo(4, tau), 0.0)

    def __repr__(self) -> str:
        return (f"LimitAwareProfile(length={self.length:.6g} m, topp={self.topp_duration:.6g} s, "
                f"T1={self.T1:.6g} s, T2={self.T2:.6g} s, duration={self.duration:.6g} s)")


# -- the joint path seen by TOPP-RA --------------------------------------------------------
def _joint_path_terms(arm: Arm, geo: SegmentGeometry, path: Path, elbow: str, sigma: np.ndarray
                      ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """``q, q', q''`` (exact) and ``g, g', g''`` at ``sigma``."""
    from mpcarm.references.joint_reference import _jdot_qd

    g, g1, g2, _ = geo.evaluate(sigma)
    q = arm.ik(g, point=path.point, s=path.s, elbow=elbow)
    J = arm.jacobian(q, point=path.point, s=path.s)
    q1 = np.linalg.solve(J, g1[..., None])[..., 0]
    q2 = np.linalg.solve(J, (g2 - _jdot_qd(arm, q, q1, path.point, path.s))[..., None])[..., 0]
    return q, q1, q2, g, g1, g2


def _toppra_path(arm: Arm, geo: SegmentGeometry, path: Path, elbow: str):  # noqa: ANN202 - toppra class
    import toppra

    class _AugmentedPath(toppra.interpolator.AbstractGeometricPath):
        """``[q(sigma), sigma]`` with exact derivatives (toppra's geometric-path interface)."""

        def __call__(self, path_positions: object, order: int = 0) -> np.ndarray:
            s = np.asarray(path_positions, dtype=float)
            sig = np.atleast_1d(s)
            q, q1, q2, *_ = _joint_path_terms(arm, geo, path, elbow, sig)
            extra = {0: sig, 1: np.ones_like(sig), 2: np.zeros_like(sig)}[order]
            out = np.column_stack([(q, q1, q2)[order], extra])
            return out[0] if s.ndim == 0 else out

        @property
        def dof(self) -> int:
            return NJ + 1

        @property
        def path_interval(self) -> np.ndarray:
            return np.array([0.0, geo.length])

    return _AugmentedPath()


def _second_order(arm: Arm, tau_lim: np.ndarray | None, a_max: float, qdd_lim: np.ndarray | None,
                  joints: tuple[int, ...] | None = None):  # noqa: ANN202 - toppra constraint
    """One ``SecondOrderConstraint``: torques, path acceleration, joint accelerations."""
    import toppra

    rows_tau = list(range(NJ)) if joints is None else list(joints)

    def inv_dyn(q6: np.ndarray, qd6: np.ndarray, qdd6: np.ndarray) -> np.ndarray:
        parts = []
        if tau_lim is not None:  # (toppra calls this at every grid point: Arm.terms, without input checks)
            q, qd = np.ascontiguousarray(q6[:NJ], dtype=float), np.ascontiguousarray(qd6[:NJ], dtype=float)
            M, N, g = arm.terms(q, qd)
            parts.append((M @ qdd6[:NJ] + N @ qd + g)[rows_tau])
        if joints is None:
            parts.append(qdd6[NJ:])
            if qdd_lim is not None:
                parts.append(qdd6[:NJ])
        return np.concatenate(parts)

    hi = []
    if tau_lim is not None:
        hi.append(tau_lim[rows_tau])
    if joints is None:
        hi.append([a_max])
        if qdd_lim is not None:
            hi.append(qdd_lim)
    hi = np.concatenate(hi)
    m = len(hi)
    F = np.vstack([np.eye(m), -np.eye(m)])
    gv = np.concatenate([hi, hi])
    return toppra.constraint.SecondOrderConstraint(
        inv_dyn, lambda _q: F, lambda _q: gv, NJ + 1,
        discretization_scheme=toppra.constraint.DiscretizationType.Interpolation)


def _run_toppra(constraints: list, tpath: object, grid: np.ndarray) -> np.ndarray | None:
    """Squared path speeds at the grid points, or None when TOPP-RA finds no parameterization."""
    import toppra

    algo = toppra.algorithm.TOPPRA(constraints, tpath, gridpoints=grid, solver_wrapper="seidel")
    _, sd, _ = algo.compute_parameterization(0.0, 0.0)
    if sd is None or algo.problem_data.return_code != toppra.algorithm.ParameterizationReturnCode.Ok:
        return None
    x = np.maximum(np.asarray(sd, dtype=float) ** 2, 0.0)
    return x


# -- verification ---------------------------------------------------------------------------
@dataclass(frozen=True)
class LimitUsage:
    """Largest use of each joint limit by a timed segment, as a share of the limit.

    Attributes
    ----------
    qd, tau, qdd : numpy.ndarray, shape (5,)
        ``max |qd_j| / qd_max_j``, ``max |tau_j| / tau_max_j``, ``max |qdd_j| / qdd_max_j``
        over the verification grid (0 where there is no limit; ``inf`` for a moving joint
        with ``qd_max = 0``).
    at : dict
        ``{"qd" | "tau" | "qdd": (sigma, joint)}`` of the worst value (m from the segment start,
        0-based joint).
    """

    qd: np.ndarray
    tau: np.ndarray
    qdd: np.ndarray
    at: dict

    def worst(self) -> float:
        """Largest share over every limit."""
        return float(max(self.qd.max(), self.tau.max(), self.qdd.max()))


def segment_usage(arm: Arm, path: Path, geo: SegmentGeometry, profile: object, limits: JointLimits,
                  Ts: float, elbow: str = "up", stop_above: float = math.inf) -> LimitUsage:
    """How much of each joint limit a timed segment uses, on a grid ``FINE`` times finer than ``Ts``.

    Parameters
    ----------
    arm : Arm
        The arm whose inverse dynamics give the torques (the controller's model).
    path : Path
        The path ``geo`` belongs to.
    geo : SegmentGeometry
        The segment.
    profile : SegmentProfile or LimitAwareProfile
        Its time law.
    limits : JointLimits
        The limits (the fraction is not applied: shares are of the full limits).
    Ts : float
        Sample period (s).
    elbow : {"up", "down"}
        IK branch.
    stop_above : float
        If the speeds or accelerations already use more than this share, the torques are
        not computed (their shares are returned as ``inf``).

    Returns
    -------
    LimitUsage
    """
    from mpcarm.references.joint_reference import _jdot_qd

    n = int(round(profile.duration / Ts)) * FINE
    tau = np.arange(n + 1) * (Ts / FINE)
    s0, s1, s2, _ = profile.evaluate(tau)
    q, q1, _, g, g1, g2 = _joint_path_terms(arm, geo, path, elbow, s0)
    del g
    qd = q1 * s1[:, None]
    J = arm.jacobian(q, point=path.point, s=path.s)
    rhs = g2 * (s1**2)[:, None] + g1 * s2[:, None] - _jdot_qd(arm, q, qd, path.point, path.s)
    qdd = np.linalg.solve(J, rhs[..., None])[..., 0]
    at: dict = {}

    def share(values: np.ndarray, lim: np.ndarray | None, key: str) -> np.ndarray:
        if lim is None:
            return np.zeros(NJ)
        with np.errstate(divide="ignore", invalid="ignore"):
            r = np.abs(values) / lim
        r = np.where(np.abs(values) <= 1e-12, 0.0, r)  # a joint at rest uses no share, even of a zero limit
        k, j = np.unravel_index(int(np.argmax(r)), r.shape)
        at[key] = (float(s0[k]), int(j))
        return r.max(axis=0)

    qd_share, qdd_share = share(qd, limits.qd_max, "qd"), share(qdd, limits.qdd_max, "qdd")
    tau_share = np.zeros(NJ)
    if limits.tau_max is not None:
        if max(qd_share.max(), qdd_share.max()) > stop_above:
            tau_share = np.full(NJ, np.inf)
        else:
            torques = arm.inverse_dynamics_many(q, qd, qdd)
            tau_share = share(torques, limits.tau_max, "tau")
    return LimitUsage(qd=qd_share, tau=tau_share, qdd=qdd_share, at=at)


# -- planning ---------------------------------------------------------------------------------
def _infeasible_joint(arm: Arm, tpath: object, grid: np.ndarray, tau_lim: np.ndarray, a_max: float) -> int | None:
    """The joint whose torque rows alone leave TOPP-RA without a parameterization, if one does."""
    for j in range(NJ):
        if _run_toppra([_second_order(arm, tau_lim, a_max, None, joints=(j,))], tpath, grid) is None:
            return j
    return None


def plan_limit_aware_segment(
    arm: Arm, path: Path, geo: SegmentGeometry, path_limits: PathLimits, limits: JointLimits, Ts: float,
    smoothing: float, elbow: str = "up", candidate: SegmentProfile | None = None,
) -> tuple[SegmentProfile | LimitAwareProfile, LimitUsage]:
    """Time one segment within the path-parameter limits and ``fraction`` of the joint limits.

    Parameters
    ----------
    arm : Arm
        The controller's model of the arm (its inverse dynamics give the torques).
    path : Path
        The path.
    geo : SegmentGeometry
        The segment of ``path`` to time.
    path_limits : PathLimits
        ``v_max``, ``a_max`` and ``j_max`` of the path parameter; they hold exactly.
    limits : JointLimits
        Joint limits and the share of them the reference may use.
    Ts : float
        Sample period (s); the duration is a whole number of samples.
    smoothing : float
        Width of the second moving average (s), the path law's smoothing.
    elbow : {"up", "down"}
        IK branch.
    candidate : SegmentProfile, optional
        The path law's profile of this segment; used as it is if it keeps every limit.

    Returns
    -------
    profile : SegmentProfile or LimitAwareProfile
        ``candidate`` if it keeps the limits, else the TOPP-RA profile.
    usage : LimitUsage
        Its verified use of the full limits (each share at most ``fraction``).

    Raises
    ------
    PathError
        No timing keeps the limits (``reason`` ``"joint speed"``, ``"torque"`` or
        ``"limits"``); the message names the joint (1-based) and where.
    """
    f = limits.fraction
    if candidate is not None:
        usage = segment_usage(arm, path, geo, candidate, limits, Ts, elbow, stop_above=f * (1.0 + 1e-9))
        if usage.worst() <= f * (1.0 + 1e-9):
            return candidate, usage

    n = int(np.clip(math.ceil(geo.length / GRID_STEP) + 1, 101, 3001))
    grid = np.linspace(0.0, geo.length, n)
    q, q1, _, g, _, _ = _joint_path_terms(arm, geo, path, elbow, grid)
    moving = np.max(np.abs(q1), axis=0) > _TINY_SPEED
    zero = moving & (limits.qd_max == 0.0)
    if np.any(zero):
        j = int(np.argmax(zero))
        k = int(np.argmax(np.abs(q1[:, j])))
        raise PathError(geo.index, f"joint {j + 1} must move (|dq/dsigma| up to {abs(q1[k, j]):.3g} rad/m) "
                                   "but its speed limit qd_max is 0: no speed can follow this segment",
                        s=float(grid[k]), target=g[k].copy(), reason="joint speed", joint=j + 1)
    tau_lim = None if limits.tau_max is None else f * limits.tau_max
    if tau_lim is not None:
        grav = arm.inverse_dynamics_many(q, np.zeros_like(q), np.zeros_like(q))
        over = np.abs(grav) > tau_lim
        if np.any(over):
            k, j = np.argwhere(over)[0]
            raise PathError(
                geo.index,
                f"the gravity torque of joint {j + 1}, {grav[k, j]:.6g} N m at q = {_fmt(q[k])}, exceeds "
                f"{f:g} x tau_max = {tau_lim[j]:.6g} N m (tau_max = {limits.tau_max[j]:.6g} N m, limit fraction "
                f"{f:g}): the arm cannot hold this pose at any speed", s=float(grid[k]), target=g[k].copy(),
                reason="torque", joint=int(j) + 1)
    qd_lim = np.where(moving, f * limits.qd_max, 1.0)
    qdd_lim = None if limits.qdd_max is None else f * limits.qdd_max
    v_cap = path_limits.v_max
    if geo.kind == "arc":
        v_cap = min(v_cap, math.sqrt(path_limits.a_max * geo.radius))
    tpath = _toppra_path(arm, geo, path, elbow)
    import toppra

    T2 = smoothing if smoothing > 0.0 else Ts
    for _ in range(_RETRIES):
        cons = [toppra.constraint.JointVelocityConstraint(np.concatenate([qd_lim, [v_cap]])),
                _second_order(arm, tau_lim, path_limits.a_max, qdd_lim)]
        x = _run_toppra(cons, tpath, grid)
        if x is None:
            j = None if tau_lim is None else _infeasible_joint(arm, tpath, grid, tau_lim, path_limits.a_max)
            who = (f"the torque limit of joint {j + 1} ({f:g} x tau_max = {tau_lim[j]:.6g} N m)" if j is not None
                   else "the joint limits together")
            raise PathError(geo.index, f"{who} cannot be kept at any speed along this segment "
                                       "(TOPP-RA finds no parameterization)", reason="limits",
                            joint=None if j is None else j + 1)
        if x[1:-1].size and np.min(x[1:-1]) <= 0.0:
            k = 1 + int(np.argmin(x[1:-1]))
            raise PathError(geo.index, "the joint limits allow no motion here (path speed 0): "
                                       "raise tau_max or qd_max", s=float(grid[k]), target=g[k].copy(),
                            reason="limits")
        prof = LimitAwareProfile(grid, x, Ts, path_limits.j_max, T2)
        usage = segment_usage(arm, path, geo, prof, limits, Ts, elbow)
        if usage.worst() <= f * (1.0 + 1e-9):
            return prof, usage
        # lower the limits TOPP-RA sees where the filtered profile asked for more
        qd_lim = qd_lim * np.minimum(1.0, f / np.maximum(usage.qd, 1e-300) * 0.995)
        if tau_lim is not None:
            tau_lim = np.maximum(tau_lim * np.minimum(1.0, f / np.maximum(usage.tau, 1e-300) * 0.995),
                                 np.abs(grav).max(axis=0) * 1.0001 + 1e-9)
        if qdd_lim is not None:
            qdd_lim = qdd_lim * np.minimum(1.0, f / np.maximum(usage.qdd, 1e-300) * 0.995)
    key = max(("qd", "tau", "qdd"), key=lambda k: float(getattr(usage, k).max()))
    sig, j = usage.at[key]
    raise PathError(geo.index, f"could not keep joint {j + 1}'s {key} within {f:g} of its limit (uses "
                               f"{float(getattr(usage, key).max()):.4g}) after {_RETRIES} re-plans",
                    s=sig, reason="limits", joint=j + 1)
