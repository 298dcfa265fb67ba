"""Limits of the arm as constraints of the MPC over the whole horizon.

Groups (each per joint, each switchable):

* ``torque``: ``-tau_max <= M u_j + g <= tau_max`` for every move j of the horizon, with M and
  g at x_k (eq. 15, frozen like A);
* ``velocity``: ``|qd_{k+i}| <= qd_max`` on the predicted joint speeds, i = 1..N;
* ``position``: ``q_min <= q_{k+i} <= q_max`` on the predicted joint angles;
* ``du``: optional rate limit ``|u_j - u_{j-1}| <= du_max`` (u_{-1} is the previous move).

**Soft constraints.** A soft group gets one slack per joint, ``s >= 0``, shared by all the
rows of that joint over the horizon (so it bounds the worst violation), relaxing both sides:
``l - s <= a z <= u + s``. Its cost is the exact L1 penalty ``rho1 s`` plus a small quadratic
``rho2 s^2 / 2`` that keeps the QP strictly convex in s. An L1 penalty is exact: when the hard
problem is feasible and ``rho1`` exceeds the sum of the group's multipliers for that joint,
the soft problem has the same solution with ``s = 0``; when it is not (the state starts
outside a limit, a disturbance pushed it out), the QP stays feasible and the violation is the
smallest the penalty allows.

**Back-off.** The predictions freeze A over the horizon, so the plant's state after a step
differs slightly from the predicted one. The state groups are therefore enforced with a
small margin inside the limits (``margin``: 0.5 % of ``qd_max`` and of the joint range by
default), so that the *plant* stays within the true limits; torques need none, they are
applied as planned. Summaries always report excesses against the true limits.

Defaults: torque hard, the state groups and ``du`` soft,
``rho1 = 10``, ``rho2 = 0.1``, in units of the criterion J per rad, rad/s or rad/s^2 of
violation. For the penalty to be exact, ``rho1`` must exceed the constraints' multipliers,
which scale with the output weights: with ``qy`` about 1 they stay below a few units (a
tracking error of 0.1 rad over a 20-step horizon gives about 4); scale ``rho1`` with ``qy^2``.
A much larger ``rho1`` is not safer: it makes the QP badly conditioned, and first-order
solvers (OSQP) then converge slowly and inaccurately (measured: 1e3 cost OSQP 4x the
iterations and 1e-1 errors in the first move on the fast-move QPs; 10 gives 2e-7).
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from mpcarm._validate import number
from mpcarm.arm.parameters import NJ, ArmParameters
from mpcarm.exceptions import ParameterError

GROUPS = ("torque", "velocity", "position", "du")
"""Constraint groups, in the order their rows appear in the QP."""




def _soft_default() -> dict[str, bool]:
    return {"torque": False, "velocity": True, "position": True, "du": True}


@dataclass(frozen=True)
class LimitSettings:
    """Limits of a run: which groups are enforced, their values, and which are soft.

    Values left ``None`` are filled from the arm by :meth:`resolved`; a problem may set
    tighter ones (a safety envelope, a weaker drive).

    Attributes
    ----------
    torque, velocity, position : bool
        Enforce the group (by the constrained solvers; "qr" ignores limits).
    tau_max : numpy.ndarray, shape (5,)
        Torque limits (N m).
    qd_max : numpy.ndarray, shape (5,)
        Speed limits (rad/s).
    q_min, q_max : numpy.ndarray, shape (5,)
        Joint ranges (rad).
    du_max : numpy.ndarray or None, shape (5,)
        Rate limit on u per step (rad/s^2); ``None`` disables the group.
    soft : dict
        Group name -> soft (True) or hard (False).
    soft_l1, soft_l2 : float
        Penalty weights ``rho1`` (linear) and ``rho2`` (quadratic) of the slacks.
    margin : float
        Back-off of the state limits in the QP, a fraction (0 <= margin < 0.5).
    """

    torque: bool = True
    velocity: bool = True
    position: bool = True
    tau_max: np.ndarray | None = None
    qd_max: np.ndarray | None = None
    q_min: np.ndarray | None = None
    q_max: np.ndarray | None = None
    du_max: np.ndarray | None = None
    soft: dict[str, bool] = field(default_factory=_soft_default)
    soft_l1: float = 10.0
    soft_l2: float = 0.1
    margin: float = 0.005

    def __post_init__(self) -> None:
        for name in ("torque", "velocity", "position"):
            if not isinstance(getattr(self, name), (bool, np.bool_)):
                raise ParameterError(f"limits.{name}", f"must be true or false, got {getattr(self, name)!r}",
                                     getattr(self, name))
        if not isinstance(self.soft, dict):
            raise ParameterError("limits.soft", f"must map group names to true/false, got {self.soft!r}", self.soft)
        bad = [k for k, v in self.soft.items() if not isinstance(v, (bool, np.bool_))]
        if bad:
            raise ParameterError(f"limits.soft.{bad[0]}", "must be true or false", self.soft[bad[0]])
        soft = {**_soft_default(), **dict(self.soft)}
        unknown = sorted(set(soft) - set(GROUPS))
        if unknown:
            raise ParameterError("limits.soft", f"unknown constraint group {unknown[0]!r}; groups: {GROUPS}")
        object.__setattr__(self, "soft", soft)
        for name in ("tau_max", "qd_max", "q_min", "q_max", "du_max"):
            v = getattr(self, name)
            if v is None:
                continue
            try:
                arr = np.broadcast_to(np.asarray(v, dtype=float), (NJ,)).copy()
            except (TypeError, ValueError) as exc:
                raise ParameterError(f"limits.{name}", f"must be a number or 5 numbers, got {v!r}", v) from exc
            if not np.all(np.isfinite(arr)):
                raise ParameterError(f"limits.{name}", "must be finite", v)
            if name in ("tau_max", "qd_max", "du_max") and np.any(arr <= 0):
                raise ParameterError(f"limits.{name}", f"every entry must be > 0, got {arr.tolist()}", v)
            object.__setattr__(self, name, arr)
        if self.q_min is not None and self.q_max is not None and np.any(self.q_min >= self.q_max):
            raise ParameterError("limits.q_min", "every q_min must be below q_max", self.q_min)
        margin = number("limits.margin", self.margin)
        if not 0.0 <= margin < 0.5:
            raise ParameterError("limits.margin", f"must lie in [0, 0.5), got {margin}", margin)
        object.__setattr__(self, "margin", margin)
        for name in ("soft_l1", "soft_l2"):
            v = number(f"limits.{name}", getattr(self, name))
            if not np.isfinite(v) or v <= 0:
                raise ParameterError(f"limits.{name}", f"must be finite and > 0, got {v}", v)
            object.__setattr__(self, name, v)

    def resolved(self, arm: ArmParameters) -> LimitSettings:
        """Fill the values left out from the arm's parameters."""
        return replace(
            self,
            tau_max=arm.tau_max.copy() if self.tau_max is None else self.tau_max,
            qd_max=arm.qd_max.copy() if self.qd_max is None else self.qd_max,
            q_min=arm.q_min.copy() if self.q_min is None else self.q_min,
            q_max=arm.q_max.copy() if self.q_max is None else self.q_max,
        )

    def qp_state_bounds(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Speed limit and joint range used inside the QP, backed off by ``margin``."""
        span = self.q_max - self.q_min
        return (self.qd_max * (1.0 - self.margin), self.q_min + self.margin * span,
                self.q_max - self.margin * span)

    def enabled(self) -> tuple[str, ...]:
        """The groups that are switched on, in QP order."""
        on = {"torque": self.torque, "velocity": self.velocity, "position": self.position,
              "du": self.du_max is not None}
        return tuple(g for g in GROUPS if on[g])
