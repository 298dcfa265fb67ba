"""Analytic inverse kinematics: eq. (4)-(9), in robust form.

The paper's route is kept: find q1, move from the operating point back to the wrist E
(eq. 6 and 9), solve the triangle shoulder-elbow-wrist (eq. 4), then q2..q5 (eq. 5).
Three of the paper's closed forms lose information, and are replaced by equivalents that
do not (see ``docs/kinematics.md``):

* ``q1 = arccos(x / sqrt(x^2 + y^2))`` loses the sign of q1 when y < 0: we use
  ``atan2(y, x)``.
* ``delta = arccos(sqrt(xE^2 + yE^2) / e)`` loses the sign of the elevation of E when E is
  below the shoulder (and breaks when E is behind the base axis): we use
  ``atan2(zE - h0 - l1, rE)`` with the signed radial distance ``rE`` in the arm plane.
* For U and V, eq. (7)-(8) is a quadratic in cos q1 whose root is picked by quadrant. In
  the rotated frame of the arm plane the point has radial coordinate ``rho + m`` and
  tangential coordinate ``n`` (both known from s, b_y, c_x), so the quadratic is
  ``(rho + m)^2 + n^2 = x^2 + y^2``; we take its positive root and
  ``q1 = atan2(y, x) - atan2(n, rho + m)``. For ``c_x = 0`` the "+" root of eq. (8) as
  printed equals ``sin q1`` of this solution, not ``cos q1``: the printed arccos measures
  q1 from the other axis (a test pins this down).

The documented branch is the paper's: the operating point in front of the base axis
(positive radial distance) and the elbow up (``q3 = pi - beta`` in [0, pi]); ``elbow="down"``
gives the other triangle solution.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from mpcarm.arm.kinematics import as_joint_array, check_point, wrap_angle
from mpcarm.exceptions import ParameterError, UnreachableError

if TYPE_CHECKING:
    from mpcarm.arm.parameters import ArmParameters

_REACH_TOL = 1e-9  # m: round-off allowed on the triangle inequality
_AXIS_TOL = 1e-12  # m: below this radial distance q1 is undefined; q1 = 0 is used


def _fail(y: np.ndarray, bad: np.ndarray, reason: str, detail: str, point: str, joint: int | None = None) -> None:
    idx = tuple(int(i) for i in np.argwhere(bad)[0]) if bad.ndim else ()
    raise UnreachableError(y[idx] if idx else y, reason, detail, point=point, joint=joint, index=idx)


def inverse_kinematics(
    params: ArmParameters,
    y: object,
    point: str = "T",
    s: float = 0.0,
    elbow: str = "up",
    check_limits: bool = True,
) -> np.ndarray:
    """Joint angles for operation coordinates, eq. (4)-(9).

    Parameters
    ----------
    params : ArmParameters
        Arm geometry and joint ranges.
    y : array_like, shape (..., 5)
        Targets ``[x, y, z, b_y, c_x]`` (m, m, m, rad, rad).
    point : {"E", "F", "T", "P", "U", "V"}
        Operating point the targets refer to. For E the orientation still sets q4, q5.
    s : float
        Gripper stroke (m), used by U and V.
    elbow : {"up", "down"}
        Triangle branch; "up" is the paper's ``q3 = pi - beta``.
    check_limits : bool
        Raise when a solution leaves the joint ranges.

    Returns
    -------
    numpy.ndarray, shape (..., 5)
        Joint angles (rad).

    Raises
    ------
    UnreachableError
        Target outside the reach, too close to the base axis (U, V), or outside the joint
        ranges. Never returns NaN.
    """
    point, s = check_point(point, s)
    if elbow not in ("up", "down"):
        raise ParameterError("elbow", f"must be 'up' or 'down', got {elbow!r}", elbow)
    y = as_joint_array(y, "y")
    p = params
    x0, y0, z0, b, c = (y[..., i] for i in range(5))
    cb, sb, cc, sc = np.cos(b), np.sin(b), np.cos(c), np.sin(c)
    r_xy = np.hypot(x0, y0)

    reach = {"E": -p.l4, "F": 0.0, "T": p.l5, "P": p.l5 + p.l6, "U": p.l5 + p.l6, "V": p.l5 + p.l6}[point]
    if point in ("U", "V"):
        # The point is P + sigma s a, a = R_tool e_y = Rz(q1) [-sb sc, cc, cb sc].
        sigma = -1.0 if point == "U" else 1.0
        m = -sigma * s * sb * sc  # radial offset in the arm plane
        n = sigma * s * cc  # tangential offset, across the plane
        dz = sigma * s * cb * sc
        with np.errstate(over="ignore", invalid="ignore"):  # huge targets: caught as out of reach below
            disc = r_xy**2 - n**2
        bad = disc < -_REACH_TOL * max(s, _REACH_TOL)  # round-off on the base-axis circle
        if np.any(bad):
            _fail(y, bad, "too close to the base axis",
                  f"|(x, y)| must be at least the gripper offset |s cos c_x| = {np.max(np.abs(n)):.6g} m",
                  point)
        rad = np.sqrt(np.maximum(disc, 0.0))
        q1 = np.arctan2(y0, x0) - np.arctan2(n, rad)
        rho = rad - m  # radial distance of P in the arm plane
        zp = z0 - dz
    else:
        q1 = np.where(r_xy > _AXIS_TOL, np.arctan2(y0, x0), 0.0)
        rho = r_xy
        zp = z0
    q1 = wrap_angle(q1)

    # Back along the tool axis to the wrist E (eq. 6, 9), in the arm plane (signed radial rE).
    r_e = rho - (p.l4 + reach) * cb
    z_e = zp - (p.l4 + reach) * sb - p.h0 - p.l1
    e = np.hypot(r_e, z_e)
    lo, hi = abs(p.l2 - p.l3), p.l2 + p.l3
    bad = ~((e <= hi + _REACH_TOL) & (e >= lo - _REACH_TOL))  # NaN too: a target so far out that it overflows
    if np.any(bad):
        _fail(y, bad, "outside reach",
              f"shoulder-wrist distance e must lie in [{lo:.6g}, {hi:.6g}] m (eq. 4), "
              f"got {np.ravel(e[bad] if e.ndim else e)[0]:.6g} m", point)
    e = np.clip(e, max(lo, 1e-300), hi)

    # Eq. (4) with the robust elevation delta; alpha is the shoulder angle of triangle BCE.
    cos_alpha = np.clip((p.l2**2 + e**2 - p.l3**2) / (2.0 * p.l2 * e), -1.0, 1.0)
    alpha = np.arccos(cos_alpha)
    delta = np.arctan2(z_e, r_e)
    up = delta + alpha if elbow == "up" else delta - alpha  # elevation of the upper arm
    elbow_r = p.l2 * np.cos(up)
    elbow_z = p.l2 * np.sin(up)
    fore = np.arctan2(z_e - elbow_z, r_e - elbow_r)  # elevation of the forearm
    # Table I: elevation of link 2 is -q2, of link 3 is -q2 - q3, tool pitch b_y = q4 - q2 - q3.
    q2 = wrap_angle(-up)
    q3 = wrap_angle(up - fore)
    q4 = wrap_angle(b - fore)
    q5 = wrap_angle(c)
    q = np.stack([q1, q2, q3, q4, q5], axis=-1)

    if check_limits:
        bad_any = ~((q >= p.q_min - 1e-12) & (q <= p.q_max + 1e-12))  # NaN (an overflow) too
        if np.any(bad_any):
            idx = tuple(int(i) for i in np.argwhere(bad_any)[0])
            joint = idx[-1]
            val = q[idx]
            _fail(y, np.any(bad_any, axis=-1), "joint range",
                  f"joint {joint + 1} would be {val:.6g} rad, outside "
                  f"[{p.q_min[joint]:.6g}, {p.q_max[joint]:.6g}] rad", point, joint=joint + 1)
    return q
