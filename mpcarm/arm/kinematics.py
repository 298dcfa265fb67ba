"""Direct kinematics of the 5-DOF arm: eq. (1)-(3) and Table I of the paper.

Conventions (see ``docs/kinematics.md``):

* Standard DH transform of eq. (3): ``T = Rz(theta) Tz(d) Tx(a) Rx(alpha)``.
* Table I applied literally: ``theta1 = q1, d1 = l1, alpha1 = 90 deg``;
  ``theta2 = -q2, a2 = l2``; ``theta3 = -q3, a3 = l3``; ``theta4 = q4, a4 = l4``;
  link 5 rolls about x by ``alpha5 = q5``. The chain starts at height ``h0`` above the
  local frame x0, y0, z0, so the shoulder (origin of frame 1) is at ``z = h0 + l1``.
* Operating points: E is the origin of frame 3 (the wrist), F the origin of frame 5
  (the flange, eq. 2), T and P lie ``l5`` and ``l5 + l6`` beyond F on the tool axis x5,
  and U, V lie ``s`` across the gripper from P (Fig. 5, eq. 9).
* Operation coordinates ``y = [x, y, z, b_y, c_x]`` (eq. 1): position of the point and
  the tool orientation written, as in eq. (6), ``R_tool = Rz(q1) Ry(-b_y) Rx(c_x)``,
  where ``R_tool = R05 Rx(-90 deg)``. ``b_y`` is the elevation of the tool axis above the
  horizontal and ``c_x`` its roll; for this chain ``b_y = q4 - q2 - q3`` and ``c_x = q5``
  (wrapped to (-pi, pi]). The gripper's "across" direction is ``R_tool @ e_y``;
  ``U = P - s R_tool e_y`` and ``V = P + s R_tool e_y`` (eq. 9).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from mpcarm.arm.parameters import NJ, ArmParameters
from mpcarm.exceptions import ParameterError

POINTS = ("E", "F", "T", "P", "U", "V")
"""Operating points of Fig. 2 and Fig. 5."""


@dataclass(frozen=True)
class DHTable:
    """The DH table of Table I, with the joint variable entering theta or alpha.

    ``theta_i = theta_gain[i] * q_i`` and ``alpha_i = alpha_off[i] + alpha_gain[i] * q_i``.
    """

    theta_gain: np.ndarray
    d: np.ndarray
    a: np.ndarray
    alpha_off: np.ndarray
    alpha_gain: np.ndarray
    h0: float
    base: np.ndarray = field(init=False, repr=False)
    entry_map: np.ndarray = field(init=False, repr=False)
    trig_gain: np.ndarray = field(init=False, repr=False)
    trig_offset: np.ndarray = field(init=False, repr=False)

    def __post_init__(self) -> None:
        base = np.eye(4)
        base[2, 3] = self.h0
        object.__setattr__(self, "base", base)
        # Entries of eq. (3) as a map from f = [1, ca, sa, ct, ct ca, ct sa, st, st ca, st sa].
        emap = np.zeros((NJ, 9, 4, 4))
        emap[:, 3, 0, 0] = 1.0  # ct
        emap[:, 7, 0, 1] = -1.0  # -ca st
        emap[:, 8, 0, 2] = 1.0  # sa st
        emap[:, 3, 0, 3] = self.a  # a ct
        emap[:, 6, 1, 0] = 1.0  # st
        emap[:, 4, 1, 1] = 1.0  # ca ct
        emap[:, 5, 1, 2] = -1.0  # -sa ct
        emap[:, 6, 1, 3] = self.a  # a st
        emap[:, 2, 2, 1] = 1.0  # sa
        emap[:, 1, 2, 2] = 1.0  # ca
        emap[:, 0, 2, 3] = self.d  # d
        emap[:, 0, 3, 3] = 1.0
        object.__setattr__(self, "entry_map", emap.reshape(NJ, 9, 16))
        zero = np.zeros(NJ)
        gain = np.stack([zero, self.theta_gain, self.theta_gain, zero, self.alpha_gain, self.alpha_gain], axis=1)
        offset = np.stack([zero, zero, zero - np.pi / 2, zero, self.alpha_off, self.alpha_off - np.pi / 2], axis=1)
        object.__setattr__(self, "trig_gain", gain)
        object.__setattr__(self, "trig_offset", offset)

    @classmethod
    def from_parameters(cls, p: ArmParameters) -> DHTable:
        """Table I for the lengths in ``p``."""
        return cls(
            theta_gain=np.array([1.0, -1.0, -1.0, 1.0, 0.0]),
            d=np.array([p.l1, 0.0, 0.0, 0.0, 0.0]),
            a=np.array([0.0, p.l2, p.l3, p.l4, 0.0]),
            alpha_off=np.array([np.pi / 2, 0.0, 0.0, 0.0, 0.0]),
            alpha_gain=np.array([0.0, 0.0, 0.0, 0.0, 1.0]),
            h0=p.h0,
        )

    def link_transforms(self, q: np.ndarray) -> np.ndarray:
        """Eq. (3) for every link: ``T_{i-1}^i``, shape (..., 5, 4, 4)."""
        # Every entry of eq. (3) is linear in the 9 products [1, ct, st] x [1, ca, sa],
        # so the 5 transforms are one batched product with a constant (5, 9, 16) map.
        # cos of [0, th, th - pi/2, 0, al, al - pi/2] gives [1, ct, st, 1, ca, sa] at once.
        z = np.cos(q[..., None] * self.trig_gain + self.trig_offset)
        f = (z[..., :3, None] * z[..., None, 3:]).reshape(q.shape + (1, 9))
        return (f @ self.entry_map).reshape(q.shape + (4, 4))

    def frames(self, q: np.ndarray) -> np.ndarray:
        """Frames 0..5 in the local base frame x0, y0, z0, shape (..., 6, 4, 4).

        Frame 0 is the base of joint 1 (``Tz(h0)``); frame i is ``T_0^i`` of eq. (2).
        """
        links = self.link_transforms(q)
        out = np.empty(q.shape[:-1] + (NJ + 1, 4, 4))
        out[..., 0, :, :] = self.base
        for i in range(NJ):  # the chain product of eq. (2): 5 (batched) 4x4 products
            np.matmul(out[..., i, :, :], links[..., i, :, :], out=out[..., i + 1, :, :])
        return out

    def joint_axes(self, frames: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Unit axes (..., 5, 3) and a point on each axis (..., 5, 3), base frame.

        A joint entering theta turns about z of the previous frame (scaled by the sign of
        ``theta_gain``); a joint entering alpha turns about x of its own frame.
        """
        z_prev = frames[..., :NJ, :3, 2]
        o_prev = frames[..., :NJ, :3, 3]
        x_own = frames[..., 1:, :3, 0]
        o_own = frames[..., 1:, :3, 3]
        rolls = (self.alpha_gain != 0.0)[:, None]
        axes = np.where(rolls, x_own * self.alpha_gain[:, None], z_prev * self.theta_gain[:, None])
        origins = np.where(rolls, o_own, o_prev)
        return axes, origins


def point_offset(p: ArmParameters, point: str, s: float) -> np.ndarray:
    """Position of an operating point in DH frame 5 (m), shape (3,). Not for E."""
    reach = {"F": 0.0, "T": p.l5, "P": p.l5 + p.l6, "U": p.l5 + p.l6, "V": p.l5 + p.l6}
    offset = np.array([reach[point], 0.0, 0.0])
    # R_tool e_y = R05 Rx(-90 deg) e_y = -z5, so U = P - s R_tool e_y = P + s z5.
    if point == "U":
        offset[2] = s
    elif point == "V":
        offset[2] = -s
    return offset


def check_point(point: str, s: float) -> tuple[str, float]:
    """Validate an operating point name and gripper stroke."""
    if not isinstance(point, str) or point.upper() not in POINTS:
        raise ParameterError("point", f"unknown operating point {point!r}; choose one of {POINTS}", point)
    try:
        s = float(s)
    except (TypeError, ValueError) as exc:
        raise ParameterError("s", f"gripper stroke must be a number (m), got {s!r}", s) from exc
    if not np.isfinite(s) or s < 0.0:
        raise ParameterError("s", f"gripper stroke must be finite and >= 0 m, got {s}", s)
    return point.upper(), s


def as_joint_array(q: object, name: str = "q") -> np.ndarray:
    """Convert to a float array of shape (..., 5), checking shape and finiteness."""
    try:
        arr = np.asarray(q, dtype=float)
    except (TypeError, ValueError) as exc:
        raise ParameterError(name, "must be numeric with shape (..., 5)", q) from exc
    if arr.ndim == 0 or arr.shape[-1] != NJ:
        raise ParameterError(name, f"must have shape (..., 5), got {arr.shape}", q)
    if not np.all(np.isfinite(arr)):
        raise ParameterError(name, "must be finite (no NaN or inf)", q)
    return arr


def wrap_angle(a: np.ndarray) -> np.ndarray:
    """Wrap angles to (-pi, pi] (rad)."""
    return np.pi - np.mod(np.pi - a, 2.0 * np.pi)


def tool_angles(frames: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(b_y, c_x) of eq. (1) from the frames: ``R_tool = Rz(q1) Ry(-b_y) Rx(c_x)``."""
    r05 = frames[..., NJ, :3, :3]
    x1 = frames[..., 1, :3, 0]  # radial direction Rz(q1) e_x
    tangent = np.stack([-x1[..., 1], x1[..., 0], np.zeros_like(x1[..., 0])], axis=-1)
    d = r05[..., :, 0]  # tool axis
    across = -r05[..., :, 2]  # R_tool e_y
    up = r05[..., :, 1]  # R_tool e_z = R05 Rx(-90 deg) e_z = y5
    b = np.arctan2(d[..., 2], np.sum(d * x1, axis=-1))
    c = np.arctan2(-np.sum(up * tangent, axis=-1), np.sum(across * tangent, axis=-1))
    return b, c
