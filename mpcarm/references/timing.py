"""Time law of the path parameter: one rest-to-rest Ruckig profile per segment.

Ruckig time-parametrises the path parameter ``sigma`` (the arc length of the position,
m) of each segment with jerk limits, the velocity, acceleration and jerk limits being
given per problem (:class:`PathLimits`).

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
* **Sampled junctions.** The profiles use Ruckig's discrete duration discretisation, so
  every segment lasts a whole number of sample periods ``Ts`` and the junctions fall on
  samples; this only lowers the cruise speed slightly.

What is continuous: ``sigma``, ``sigma_dot`` and ``sigma_ddot`` are continuous and bounded
by ``v_max``, ``a_max``; ``sigma_dddot`` is piecewise constant in ``[-j_max, j_max]``. In
Cartesian terms the velocity ``y_dot`` and the acceleration ``y_ddot`` are continuous and
bounded; the Cartesian jerk is bounded but **not** continuous (it jumps where the
profile's jerk switches, including at the junctions).

The profiles are evaluated from Ruckig's phase data (durations, jerks and the states at
the phase boundaries), so the jerk is exact rather than a finite difference.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import ruckig

from mpcarm.exceptions import MpcarmError, ParameterError


def _positive(name: str, value: object) -> float:
    if isinstance(value, bool):
        raise ParameterError(name, f"must be a number, got {value!r}", value)
    try:
        v = float(value)  # type: ignore[arg-type]
    except (TypeError, ValueError) as exc:
        raise ParameterError(name, f"must be a number, got {value!r}", value) from exc
    if not math.isfinite(v) or v <= 0.0:
        raise ParameterError(name, f"must be finite and > 0, got {value!r}", value)
    return v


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
            object.__setattr__(self, name, _positive(name, getattr(self, name)))


def paper_demo_limits() -> PathLimits:
    """Limits of the demonstration: 0.08 m/s, 0.3 m/s^2, 3 m/s^3."""
    return PathLimits(v_max=0.08, a_max=0.3, j_max=3.0)


class SegmentProfile:
    """A rest-to-rest jerk-limited profile ``sigma(tau)`` from 0 to ``length``.

    Built by :func:`plan_segment`.

    Attributes
    ----------
    length : float
        Distance travelled (m).
    v_max, a_max, j_max : float
        The limits it was planned with (m/s, m/s^2, m/s^3).
    duration : float
        Duration (s); a whole number ``n_samples`` of periods ``Ts``.
    n_samples : int
        ``round(duration / Ts)``.
    """

    def __init__(self, length: float, v_max: float, a_max: float, j_max: float, Ts: float,
                 trajectory: ruckig.Trajectory) -> None:
        self.length = length
        self.v_max, self.a_max, self.j_max = v_max, a_max, j_max
        self.Ts = Ts
        self.duration = float(trajectory.duration)
        self.n_samples = max(1, round(self.duration / Ts))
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
        self._trajectory = trajectory

    def evaluate(self, tau: object) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Path parameter and its derivatives at local times ``tau``.

        Parameters
        ----------
        tau : array_like, shape (...)
            Time from the segment start (s); clipped to ``[0, duration]`` (at rest
            outside).

        Returns
        -------
        sigma, sigma_d, sigma_dd, sigma_ddd : numpy.ndarray, shape (...)
            Position (m), velocity (m/s), acceleration (m/s^2), jerk (m/s^3). The jerk at
            a phase boundary is that of the phase that starts there; it is 0 outside
            ``[0, duration)``.
        """
        tau = np.asarray(tau, dtype=float)
        tc = np.clip(tau, 0.0, self._tb[-1])
        k = np.clip(np.searchsorted(self._tb, tc, side="right") - 1, 0, len(self._t) - 1)
        dt = tc - self._tb[k]
        p, v, a, j = self._p[k], self._v[k], self._a[k], self._j[k]
        sigma = p + dt * (v + dt * (a / 2.0 + dt * j / 6.0))
        sigma_d = v + dt * (a + dt * j / 2.0)
        sigma_dd = a + dt * j
        end = min(self.duration, float(self._tb[-1]))
        sigma_ddd = np.where((tau >= 0.0) & (tau < end), j, 0.0)
        at_end = tau >= end
        sigma = np.where(at_end, self.length, np.clip(sigma, 0.0, self.length))
        sigma_d = np.where(at_end, 0.0, sigma_d)
        sigma_dd = np.where(at_end, 0.0, sigma_dd)
        return sigma, sigma_d, sigma_dd, sigma_ddd

    def at_time_ruckig(self, tau: float) -> tuple[float, float, float]:
        """``(sigma, sigma_d, sigma_dd)`` from Ruckig's own ``Trajectory.at_time``."""
        p, v, a = self._trajectory.at_time(float(tau))
        return float(p[0]), float(v[0]), float(a[0])

    @property
    def peak_velocity(self) -> float:
        """Largest ``sigma_d`` of the profile (m/s)."""
        return float(np.max(np.abs(self._v)))

    def __repr__(self) -> str:
        return (f"SegmentProfile(length={self.length:.6g} m, v_max={self.v_max:.6g} m/s, "
                f"duration={self.duration:.6g} s)")


def plan_segment(
    length: float, v_max: float, a_max: float, j_max: float, Ts: float
) -> SegmentProfile:
    """Plan a rest-to-rest Ruckig profile over ``length`` metres.

    Parameters
    ----------
    length : float
        Distance (m), > 0.
    v_max, a_max, j_max : float
        Limits on the path parameter (m/s, m/s^2, m/s^3), > 0.
    Ts : float
        Sample period (s); the duration is a whole number of periods.

    Returns
    -------
    SegmentProfile
    """
    for name, value in (("length", length), ("v_max", v_max), ("a_max", a_max),
                        ("j_max", j_max), ("Ts", Ts)):
        _positive(name, value)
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
    except (ruckig.RuckigError, RuntimeError) as exc:
        raise MpcarmError(f"Ruckig failed for a segment of {length} m: {exc}") from exc
    if result not in (ruckig.Result.Working, ruckig.Result.Finished):
        raise MpcarmError(f"Ruckig failed for a segment of {length} m: {result}")
    return SegmentProfile(float(length), float(v_max), float(a_max), float(j_max), float(Ts), traj)
