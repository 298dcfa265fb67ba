"""Time law of the path parameter: one smoothed rest-to-rest Ruckig profile per segment.

Ruckig time-parametrises the path parameter ``sigma`` (the arc length of the position,
m) of each segment with jerk limits, the velocity, acceleration and jerk limits being
given per problem (:class:`PathLimits`). Ruckig's jerk is piecewise constant (it
switches between ``-j_max``, 0 and ``j_max``), so each profile is then smoothed by a
moving average over a window of ``T_f`` seconds, which makes the jerk continuous.

Rules of the time law
---------------------
* **Stop at every junction.** The curvature of the path jumps where a line meets an arc
  (or two arcs meet), so the Cartesian acceleration ``g'' sigma_dot^2 + g' sigma_ddot``
  would jump there unless ``sigma_dot = 0``. Each segment is therefore a rest-to-rest
  profile of its own length (one DOF, from rest to rest), and the path comes to rest at
  every junction.
* **Normal acceleration on arcs.** On an arc of radius R the velocity limit is reduced to
  ``min(v_max, sqrt(a_max R))``, so the normal acceleration ``sigma_dot^2 / R`` stays
  within ``a_max``. (The tangential part ``sigma_ddot`` is bounded by ``a_max`` as well;
  their vector sum is then at most ``sqrt(2) a_max``.)
* **Moving-average smoothing.** With ``r(tau)`` the Ruckig profile (held at 0 before it
  starts and at the segment length ``L`` after it ends), the time law is the box filter

  ``sigma(t) = (1/T_f) * integral_{t - T_f}^{t} r(tau) dtau``,

  whose derivatives are differences of the profile's:
  ``sigma^(n)(t) = (r^(n-1)(t) - r^(n-1)(t - T_f)) / T_f`` for ``n = 1, 2, 3, 4``.
  Each derivative of ``sigma`` is also the average of the same derivative of ``r`` over
  the window, so ``|sigma_dot| <= v_max`` (and the arc cap ``sqrt(a_max R)``),
  ``|sigma_ddot| <= a_max`` and ``|sigma_dddot| <= j_max`` still hold, and
  ``sigma_dot >= 0``. The jerk ``sigma_dddot`` is a difference of two continuous
  (piecewise linear) accelerations of ``r``, hence continuous and piecewise linear; the
  snap ``sigma_ddddot`` is piecewise constant with ``|sigma_ddddot| <= 2 j_max / T_f``.
  A segment lasts ``T_f`` longer than its Ruckig profile and starts and ends at rest
  with zero acceleration **and zero jerk**. ``T_f = 0`` gives the Ruckig profile itself.
* **Sampled junctions.** The profiles use Ruckig's discrete duration discretisation and
  ``T_f`` is a whole number of sample periods ``Ts``, so every segment lasts a whole
  number of samples and the junctions fall on samples; this only lowers the cruise
  speed slightly.

What is continuous (``T_f > 0``): ``sigma`` and its first three derivatives are
continuous and bounded by ``v_max``, ``a_max``, ``j_max``; the snap is bounded by
``2 j_max / T_f``. In Cartesian terms (``y = g(sigma)`` on each segment) the velocity
``g' sigma_dot``, the acceleration ``g'' sigma_dot^2 + g' sigma_ddot`` and the jerk
``g''' sigma_dot^3 + 3 g'' sigma_dot sigma_ddot + g' sigma_dddot`` are continuous and
bounded inside each segment, and across the junctions too because ``sigma_dot``,
``sigma_ddot`` and ``sigma_dddot`` all vanish there. With ``T_f = 0`` the Cartesian jerk
is bounded but jumps where Ruckig's jerk switches.

The profiles are evaluated exactly from Ruckig's phase data (durations, jerks and the
states at the phase boundaries): the derivatives by the differences above, and
``sigma`` itself from the closed-form integral of the piecewise-cubic profile (a quartic
on each phase), never by finite differences.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import ruckig

from mpcarm._validate import number
from mpcarm.exceptions import MpcarmError


@dataclass(frozen=True)
class PathLimits:
    """Limits on the path parameter (the arc length of the position).

    Parameters
    ----------
    v_max : float
        Speed along the path (m/s), > 0.
    a_max : float
        Tangential acceleration, and normal acceleration on arcs (m/s^2), > 0.
    j_max : float
        Jerk of the path parameter (m/s^3), > 0.

    Raises
    ------
    ParameterError
        A limit that is not a finite positive number; ``field`` names it.
    """

    v_max: float
    a_max: float
    j_max: float

    def __post_init__(self) -> None:
        for name in ("v_max", "a_max", "j_max"):
            object.__setattr__(self, name, number(name, getattr(self, name), lower=0.0, strict=True))


def paper_demo_limits() -> PathLimits:
    """Limits of the demonstration: 0.08 m/s, 0.3 m/s^2, 3 m/s^3."""
    return PathLimits(v_max=0.08, a_max=0.3, j_max=3.0)



MAX_DEFAULT_SMOOTHING = 0.1
"""Upper end (s) of the default smoothing window, see :func:`default_smoothing`."""




def whole_samples(duration: float, Ts: float) -> int:
    """Smallest whole number of periods ``Ts`` covering ``duration`` (1e-9 tolerance)."""
    return max(0, math.ceil(duration / Ts - 1e-9))


def default_smoothing(limits: PathLimits, Ts: float) -> float:
    """Default width ``T_f`` (s) of the moving average that smooths the Ruckig profiles.

    ``T_f = max(2 Ts, min(a_max / j_max, 0.1 s))``, rounded up to a whole number of
    samples. ``a_max / j_max`` is the time Ruckig takes to ramp the acceleration to
    ``a_max``: averaging over that window keeps the snap bound ``2 j_max / T_f`` on
    the time scale of the profile itself. It is capped at 0.1 s because every segment
    lasts ``T_f`` longer, and kept at two samples or more so that the jerk changes over
    at least two samples.

    Parameters
    ----------
    limits : PathLimits
        The path limits.
    Ts : float
        Sample period (s), > 0.

    Returns
    -------
    float
        ``n_f * Ts`` with ``n_f >= 2`` an integer (s).
    """
    Ts = number("Ts", Ts, lower=0.0, strict=True)
    T = max(2.0 * Ts, min(limits.a_max / limits.j_max, MAX_DEFAULT_SMOOTHING))
    return whole_samples(T, Ts) * Ts


class SegmentProfile:
    """A rest-to-rest profile ``sigma(tau)`` from 0 to ``length``: Ruckig, then smoothed.

    Built by :func:`plan_segment`. ``sigma`` is the moving average over ``smoothing``
    seconds of the jerk-limited Ruckig profile (see the module documentation); with
    ``smoothing == 0`` it is the Ruckig profile itself.

    Attributes
    ----------
    length : float
        Distance travelled (m).
    v_max, a_max, j_max : float
        The limits it was planned with (m/s, m/s^2, m/s^3); the smoothed profile stays
        within them.
    Ts : float
        Sample period (s).
    smoothing : float
        Width ``T_f`` of the moving average (s), a whole number of periods ``Ts``
        (0: none).
    ruckig_duration : float
        Duration of the Ruckig profile (s), a whole number of periods ``Ts``.
    duration : float
        Duration of the smoothed profile, ``ruckig_duration + smoothing`` (s); a whole
        number ``n_samples`` of periods ``Ts``.
    n_samples : int
        ``round(duration / Ts)``.
    """

    def __init__(self, length: float, v_max: float, a_max: float, j_max: float, Ts: float,
                 trajectory: ruckig.Trajectory, smoothing: float = 0.0) -> None:
        self.length = length
        self.v_max, self.a_max, self.j_max = v_max, a_max, j_max
        self.Ts = Ts
        self.smoothing = float(smoothing)
        self.ruckig_duration = float(trajectory.duration)
        n_r = max(1, round(self.ruckig_duration / Ts))
        n_f = round(self.smoothing / Ts)
        self.duration = self.ruckig_duration + self.smoothing
        self.n_samples = n_r + n_f
        prof = trajectory.profiles[0][0]
        for extra in (prof.brake, prof.accel):
            if extra.duration > 0.0:  # pragma: no cover - impossible from rest
                raise MpcarmError("Ruckig returned a brake/accel pre-phase for a rest start")
        self._t = np.array(prof.t, dtype=float)  # phase durations (7,)
        self._tb = np.concatenate([[0.0], np.cumsum(self._t)])  # phase starts (8,)
        self._j = np.array(prof.j, dtype=float)
        self._a = np.array(prof.a, dtype=float)
        self._v = np.array(prof.v, dtype=float)
        self._p = np.array(prof.p, dtype=float)
        self._end = min(self.ruckig_duration, float(self._tb[-1]))  # end of the polynomial
        # integral of the profile from 0 to each phase start (closed form, quartic per phase)
        t = self._t
        pieces = t * (self._p[:7] + t * (self._v[:7] / 2.0
                                         + t * (self._a[:7] / 6.0 + t * self._j / 24.0)))
        self._ib = np.concatenate([[0.0], np.cumsum(pieces)])
        self._trajectory = trajectory

    # -- the Ruckig profile ---------------------------------------------------------------

    def _phase(self, tau: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        tc = np.clip(tau, 0.0, self._tb[-1])
        k = np.clip(np.searchsorted(self._tb, tc, side="right") - 1, 0, len(self._t) - 1)
        return k, tc - self._tb[k]

    def evaluate_ruckig(
        self, tau: object
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """The unsmoothed Ruckig profile and its derivatives at local times ``tau``.

        Parameters
        ----------
        tau : array_like, shape (...)
            Time from the profile start (s); at rest outside ``[0, ruckig_duration]``
            (0 before, ``length`` after).

        Returns
        -------
        r, r_d, r_dd, r_ddd : numpy.ndarray, shape (...)
            Position (m), velocity (m/s), acceleration (m/s^2), jerk (m/s^3). The jerk at
            a phase boundary is that of the phase that starts there; it is 0 outside
            ``[0, ruckig_duration)``.
        """
        tau = np.asarray(tau, dtype=float)
        k, dt = self._phase(tau)
        p, v, a, j = self._p[k], self._v[k], self._a[k], self._j[k]
        r = p + dt * (v + dt * (a / 2.0 + dt * j / 6.0))
        r_d = v + dt * (a + dt * j / 2.0)
        r_dd = a + dt * j
        r_ddd = np.where((tau >= 0.0) & (tau < self._end), j, 0.0)
        at_end = tau >= self._end
        before = tau <= 0.0
        r = np.where(at_end, self.length, np.where(before, 0.0, np.clip(r, 0.0, self.length)))
        r_d = np.where(at_end | before, 0.0, r_d)
        r_dd = np.where(at_end | before, 0.0, r_dd)
        return r, r_d, r_dd, r_ddd

    def _integral(self, tau: np.ndarray) -> np.ndarray:
        """``integral_0^tau r`` (m s), exact: a quartic per phase, linear after the end."""
        k, dt = self._phase(np.minimum(tau, self._end))
        p, v, a, j = self._p[k], self._v[k], self._a[k], self._j[k]
        inside = self._ib[k] + dt * (p + dt * (v / 2.0 + dt * (a / 6.0 + dt * j / 24.0)))
        after = self.length * np.maximum(tau - self._end, 0.0)
        return np.where(tau <= 0.0, 0.0, inside + after)

    # -- the smoothed profile -------------------------------------------------------------

    def evaluate(self, tau: object) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Path parameter and its derivatives at local times ``tau``.

        With ``T_f = smoothing > 0`` and ``r`` the Ruckig profile
        (:meth:`evaluate_ruckig`):
        ``sigma = (R(tau) - R(tau - T_f)) / T_f`` with ``R`` the exact integral of ``r``,
        and ``sigma^(n) = (r^(n-1)(tau) - r^(n-1)(tau - T_f)) / T_f``. With
        ``smoothing == 0`` this is :meth:`evaluate_ruckig`.

        Parameters
        ----------
        tau : array_like, shape (...)
            Time from the segment start (s); at rest outside ``[0, duration]``.

        Returns
        -------
        sigma, sigma_d, sigma_dd, sigma_ddd : numpy.ndarray, shape (...)
            Position (m), velocity (m/s), acceleration (m/s^2), jerk (m/s^3). Smoothed,
            all four are continuous and 0 (``length`` for ``sigma``) at and beyond both
            ends.
        """
        if self.smoothing == 0.0:
            return self.evaluate_ruckig(tau)
        tau = np.asarray(tau, dtype=float)
        Tf = self.smoothing
        early = tau - Tf
        r0, r1, r2, _ = self.evaluate_ruckig(tau)
        e0, e1, e2, _ = self.evaluate_ruckig(early)
        sigma = (self._integral(tau) - self._integral(early)) / Tf
        sigma = np.where(early >= self._end, self.length, np.clip(sigma, 0.0, self.length))
        sigma = np.where(tau <= 0.0, 0.0, sigma)
        sigma_d = (r0 - e0) / Tf
        sigma_dd = (r1 - e1) / Tf
        sigma_ddd = (r2 - e2) / Tf
        return sigma, sigma_d, sigma_dd, sigma_ddd

    def snap(self, tau: object) -> np.ndarray:
        """Fourth derivative of the smoothed ``sigma`` at local times ``tau`` (m/s^4).

        ``(r_ddd(tau) - r_ddd(tau - T_f)) / T_f``: piecewise constant, within
        ``2 j_max / T_f``; at a switch, the value just after it. Ruckig's own profile
        (``smoothing == 0``) has impulses instead; zeros are returned then.

        Parameters
        ----------
        tau : array_like, shape (...)
            Time from the segment start (s).

        Returns
        -------
        numpy.ndarray, shape (...)
        """
        tau = np.asarray(tau, dtype=float)
        if self.smoothing == 0.0:
            return np.zeros_like(tau)
        return (self.evaluate_ruckig(tau)[3]
                - self.evaluate_ruckig(tau - self.smoothing)[3]) / self.smoothing

    def at_time_ruckig(self, tau: float) -> tuple[float, float, float]:
        """``(r, r_d, r_dd)`` of the unsmoothed profile from Ruckig's ``Trajectory.at_time``."""
        p, v, a = self._trajectory.at_time(float(tau))
        return float(p[0]), float(v[0]), float(a[0])

    @property
    def peak_velocity(self) -> float:
        """Largest speed of the Ruckig profile (m/s); the smoothed one is at most this."""
        return float(np.max(np.abs(self._v)))

    def __repr__(self) -> str:
        return (f"SegmentProfile(length={self.length:.6g} m, v_max={self.v_max:.6g} m/s, "
                f"smoothing={self.smoothing:.6g} s, duration={self.duration:.6g} s)")


def plan_segment(
    length: float, v_max: float, a_max: float, j_max: float, Ts: float,
    smoothing: float = 0.0,
) -> SegmentProfile:
    """Plan a rest-to-rest Ruckig profile over ``length`` metres, optionally smoothed.

    Parameters
    ----------
    length : float
        Distance (m), > 0.
    v_max, a_max, j_max : float
        Limits on the path parameter (m/s, m/s^2, m/s^3), > 0.
    Ts : float
        Sample period (s); the duration is a whole number of periods.
    smoothing : float
        Width ``T_f`` of the moving average (s), >= 0, rounded up to a whole number of
        periods ``Ts``. 0 (the default) keeps Ruckig's profile, whose jerk is piecewise
        constant; ``T_f > 0`` makes the jerk continuous and lengthens the profile by
        ``T_f``.

    Returns
    -------
    SegmentProfile
    """
    for name, value in (("length", length), ("v_max", v_max), ("a_max", a_max),
                        ("j_max", j_max), ("Ts", Ts)):
        number(name, value, lower=0.0, strict=True)
    Tf = whole_samples(number("smoothing", smoothing, lower=0.0), float(Ts)) * float(Ts)
    otg = ruckig.Ruckig(1, Ts)
    inp = ruckig.InputParameter(1)
    inp.current_position = [0.0]
    inp.current_velocity = [0.0]
    inp.current_acceleration = [0.0]
    inp.target_position = [float(length)]
    inp.target_velocity = [0.0]
    inp.target_acceleration = [0.0]
    inp.max_velocity = [float(v_max)]
    inp.max_acceleration = [float(a_max)]
    inp.max_jerk = [float(j_max)]
    inp.duration_discretization = ruckig.DurationDiscretization.Discrete
    traj = ruckig.Trajectory(1)
    try:
        result = otg.calculate(inp, traj)
    except (ruckig.RuckigError, RuntimeError, ValueError) as exc:  # ValueError: an unknown result code
        raise MpcarmError(f"Ruckig failed for a segment of {length} m: {exc}") from exc
    if result not in (ruckig.Result.Working, ruckig.Result.Finished):
        raise MpcarmError(f"Ruckig failed for a segment of {length} m: {result}")
    return SegmentProfile(float(length), float(v_max), float(a_max), float(j_max), float(Ts),
                          traj, smoothing=Tf)
