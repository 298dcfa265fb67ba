"""The controller's settings: the weights of the criterion and the limits of a run.

* :class:`Weights`: the diagonal penalisation matrices of eq. (18) and (22);
* :class:`LimitSettings`: which limit groups are enforced, their values, softness and penalties
  (what the groups mean: :mod:`mpcarm.control.constraints`).
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from mpcarm import _validate
from mpcarm._validate import number
from mpcarm.arm.parameters import NJ, ArmParameters
from mpcarm.exceptions import ParameterError

GROUPS = ("torque", "velocity", "position", "du")
"""Constraint groups, in the order their rows appear in the QP."""

SOFT_MODES = ("exact", "penalty")
"""How soft groups are solved (:mod:`mpcarm.control.constraints`): ``"exact"`` keeps them whenever their hard
version can be kept; ``"penalty"`` is the slack penalty alone."""


@dataclass(frozen=True)
class Weights:
    """Diagonal penalisation matrices of eq. (18) and (22).

    Attributes
    ----------
    qy : numpy.ndarray, shape (5,)
        Diagonal of Q_yW, per joint output weight (1/rad).
    qu : numpy.ndarray, shape (5,)
        Diagonal of Q_u, per joint input weight (s^2/rad). Must be > 0 so that the
        stacked matrix of eq. (27) has full column rank.
    """

    qy: np.ndarray = field(default_factory=lambda: np.ones(NJ))
    qu: np.ndarray = field(default_factory=lambda: np.full(NJ, 0.01))

    def __post_init__(self) -> None:
        object.__setattr__(self, "qy", _validate.joint_vector("weights.qy", self.qy, positive=True, allow_zero=True))
        object.__setattr__(self, "qu", _validate.joint_vector("weights.qu", self.qu, positive=True))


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
        Penalty weights ``rho1`` (linear) and ``rho2`` (quadratic) of the slacks (``rho1``: the
        starting value of the exact mode, which raises it where needed).
    soft_mode : {"exact", "penalty"}
        ``"exact"`` (default): a soft group is kept exactly whenever its hard version is feasible
        (the penalty made exact by the multipliers, :mod:`mpcarm.control.soft`); ``"penalty"``: the
        slack penalty alone, at the fixed ``rho1`` (bends where the multipliers exceed it).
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
    soft_mode: str = "exact"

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
        if not isinstance(self.soft_mode, str) or self.soft_mode not in SOFT_MODES:
            raise ParameterError("limits.soft_mode", f"must be one of {SOFT_MODES}, got {self.soft_mode!r}",
                                 self.soft_mode)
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
