"""The controller's settings: the weights of the criterion and the limits of a run.

* :class:`Weights`: the diagonal penalisation matrices of eq. (18) and (22);
* :class:`LimitSettings`: which limit groups are enforced, their values, softness and penalties
  (what the groups mean: :mod:`mpcarm.control.constraints`).
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import TYPE_CHECKING

import numpy as np

from mpcarm import _validate
from mpcarm._validate import number
from mpcarm.arm.parameters import NJ, ArmParameters
from mpcarm.control.task_space import TaskConstraint, constraint_names
from mpcarm.exceptions import ParameterError

if TYPE_CHECKING:  # pragma: no cover
    from mpcarm.model.base import RobotModel

GROUPS = ("torque", "velocity", "position", "du")
"""Constraint groups, in the order their rows appear in the QP."""

SOFT_MODES = ("exact", "penalty")
"""How soft groups are solved (:mod:`mpcarm.control.constraints`): ``"exact"`` keeps them whenever their hard
version can be kept; ``"penalty"`` is the slack penalty alone."""


def _vector_length(name: str, value: object) -> int | None:
    """The length of a per-joint vector ``value`` (None for one number), or ParameterError naming ``name``."""
    if isinstance(value, (str, bytes)):
        raise ParameterError(name, f"must be a number or one number per joint, got {value!r}", value)
    try:
        shape = np.shape(value)
    except ValueError as exc:  # ragged
        raise ParameterError(name, f"must be a number or one number per joint, got {value!r}", value) from exc
    if shape == ():
        return None
    if len(shape) != 1 or shape[0] == 0:
        raise ParameterError(name, f"must be a number or one number per joint, got shape {shape}", value)
    return shape[0]


def _joint_count(nj: object) -> int:
    if isinstance(nj, (bool, np.bool_)) or not isinstance(nj, (int, np.integer)) or nj < 1:
        raise ParameterError("nj", f"the joint count must be an integer >= 1, got {nj!r}", nj)
    return int(nj)


@dataclass(frozen=True)
class Weights:
    """Diagonal penalisation matrices of eq. (18) and (22), for any joint count.

    Each weight is one number (every joint) or one number per joint. :meth:`for_joints` gives the
    weights of a model of ``nj`` joints (arrays of length nj; a vector of another length is a
    ParameterError naming the field); the controller of a general model calls it with the model's
    joint count. On creation a weight given as one number takes the length of the other weight
    when that is a vector, else the paper arm's (:data:`mpcarm.arm.parameters.NJ`): ``Weights()``
    is the paper arm's default, and ``Weights().for_joints(nj)`` the same weights for nj joints.

    Attributes
    ----------
    qy : numpy.ndarray, shape (nj,)
        Diagonal of Q_yW, per joint output weight (1/rad); ``>= 0``. Default 1.
    qu : numpy.ndarray, shape (nj,)
        Diagonal of Q_u, per joint input weight (s^2/rad). Must be > 0 so that the
        stacked matrix of eq. (27) has full column rank. Default 0.01.
    """

    qy: np.ndarray | float = 1.0
    qu: np.ndarray | float = 0.01
    _one_number: tuple[bool, bool] = field(init=False, repr=False, compare=False, default=(False, False))

    def __post_init__(self) -> None:
        ny, nu = _vector_length("weights.qy", self.qy), _vector_length("weights.qu", self.qu)
        if ny is not None and nu is not None and ny != nu:
            raise ParameterError("weights.qu", f"has {nu} entries, weights.qy {ny}: one per joint each", self.qu)
        n = ny if ny is not None else nu if nu is not None else NJ
        object.__setattr__(self, "_one_number", (ny is None, nu is None))
        object.__setattr__(self, "qy", _validate.joint_vector("weights.qy", self.qy, n, positive=True,
                                                              allow_zero=True))
        object.__setattr__(self, "qu", _validate.joint_vector("weights.qu", self.qu, n, positive=True))

    @property
    def nj(self) -> int:
        """The joints of the weights' arrays (the paper arm's when both were given as one number)."""
        return len(self.qu)

    def for_joints(self, nj: int) -> Weights:
        """These weights for a model of ``nj`` joints: ``qy``, ``qu`` of length nj.

        A weight given as one number is repeated for every joint; a vector must have nj entries.

        Parameters
        ----------
        nj : int
            The model's joint count (``RobotModel.nq``, ``Layout.nj``), >= 1.

        Returns
        -------
        Weights
            ``self`` when its arrays have nj entries, else new weights.

        Raises
        ------
        ParameterError
            ``field`` ``"weights.qy"`` or ``"weights.qu"``: a vector of another length than nj.
        """
        nj = _joint_count(nj)
        if len(self.qu) == nj:
            return self
        out = []
        for name, value, one in (("qy", self.qy, self._one_number[0]), ("qu", self.qu, self._one_number[1])):
            if not one:
                raise ParameterError(f"weights.{name}", f"has {len(value)} entries, one per joint; the model has "
                                     f"{nj} joints", value)
            out.append(float(value[0]))
        return Weights(qy=np.full(nj, out[0]), qu=np.full(nj, out[1]))


def _soft_default() -> dict[str, bool]:
    return {"torque": False, "velocity": True, "position": True, "du": True}


@dataclass(frozen=True)
class LimitSettings:
    """Limits of a run: which groups are enforced, their values, and which are soft.

    Values left ``None`` are filled from the arm by :meth:`resolved`; a problem may set
    tighter ones (a safety envelope, a weaker drive). A value is one number (every joint) or one
    number per joint; :meth:`resolved` repeats the numbers for the model's joints and checks the
    vectors' length against it (the settings themselves fix no joint count).

    Attributes
    ----------
    torque, velocity, position : bool
        Enforce the group (by the constrained solvers; "qr" ignores limits).
    tau_max : numpy.ndarray, shape (nj,) or ()
        Torque limits (N m); ``inf`` for a joint without one.
    qd_max : numpy.ndarray, shape (nj,) or ()
        Speed limits (rad/s); ``inf`` for a joint without one.
    q_min, q_max : numpy.ndarray, shape (nj,) or ()
        Joint ranges (rad); ``-inf``, ``inf`` for a joint without one (a continuous joint).
    du_max : numpy.ndarray or None, shape (nj,) or ()
        Rate limit on u per step (rad/s^2), finite; ``None`` disables the group.
        (Shape () until :meth:`resolved`: one number for every joint.)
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
    task : tuple of TaskConstraint
        Task-space constraints on frames of the arm (:mod:`mpcarm.control.task_space`: planes,
        keep-out spheres and boxes), each hard or soft by its own ``soft``; the QP's task groups
        (:class:`mpcarm.qp.limits.TaskLimit`) hold their rows linearised along the prediction.
        Enforced by the constrained backends ("qr" ignores them, as every limit). Default none.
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
    task: tuple[TaskConstraint, ...] = ()

    def __post_init__(self) -> None:
        if isinstance(self.task, TaskConstraint):
            object.__setattr__(self, "task", (self.task,))
        try:
            task = tuple(self.task)
        except TypeError:
            raise ParameterError("limits.task", f"must be a sequence of Plane, Sphere or Box, got {self.task!r}",
                                 self.task) from None
        constraint_names(task)  # (their types, unique names)
        object.__setattr__(self, "task", task)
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
        length: tuple[str, int] | None = None  # (first vector, its length)
        for name in ("tau_max", "qd_max", "q_min", "q_max", "du_max"):
            v = getattr(self, name)
            if v is None:
                continue
            n = _vector_length(f"limits.{name}", v)
            try:
                arr = np.array(v, dtype=float)
            except (TypeError, ValueError) as exc:
                raise ParameterError(f"limits.{name}", f"must be a number or one number per joint, got {v!r}",
                                     v) from exc
            if n is not None and length is not None and n != length[1]:
                raise ParameterError(f"limits.{name}", f"has {n} entries, limits.{length[0]} {length[1]}: one per "
                                     "joint each", v)
            if n is not None and length is None:
                length = (name, n)
            if np.any(np.isnan(arr)) or (name == "du_max" and not np.all(np.isfinite(arr))):
                raise ParameterError(f"limits.{name}", "must be finite" if name == "du_max" else
                                     "must be numbers (inf for no limit), not NaN", v)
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

    def resolved(self, arm: ArmParameters | RobotModel) -> LimitSettings:
        """The limits for ``arm``: the values left out filled from it, every value of its joint count.

        Parameters
        ----------
        arm : ArmParameters or RobotModel
            Anything with per-joint arrays ``tau_max``, ``qd_max``, ``q_min``, ``q_max`` of one
            length nj (the paper's :class:`~mpcarm.arm.parameters.ArmParameters`, a
            :class:`mpcarm.model.RobotModel`); infinite entries are joints without that limit.

        Returns
        -------
        LimitSettings
            Every value an (nj,) array (``du_max`` too unless None).

        Raises
        ------
        ParameterError
            ``arm`` lacks the arrays or they differ in length (``field`` ``"arm.<name>"``); a value
            of these settings has another length than nj (``field`` ``"limits.<name>"``); the
            range filled in is empty (``"limits.q_min"``).
        """
        own: dict[str, np.ndarray] = {}
        nj = None
        for name in ("tau_max", "qd_max", "q_min", "q_max"):
            if not hasattr(arm, name):
                raise ParameterError("arm", f"must have the per-joint limits tau_max, qd_max, q_min, q_max (a "
                                     f"RobotModel or ArmParameters), got {type(arm).__name__}", arm)
            v = np.asarray(getattr(arm, name), dtype=float)
            if v.ndim != 1 or len(v) == 0 or (nj is not None and len(v) != nj):
                raise ParameterError(f"arm.{name}", f"must be one number per joint ({nj if nj else 'nj'} "
                                     f"entries), got shape {v.shape}", v)
            nj = len(v)
            own[name] = v
        assert nj is not None
        out = {}
        for name in ("tau_max", "qd_max", "q_min", "q_max", "du_max"):
            v = getattr(self, name)
            if v is None:
                out[name] = own[name].copy() if name in own else None
            elif v.ndim == 0:
                out[name] = np.full(nj, float(v))
            elif len(v) != nj:
                raise ParameterError(f"limits.{name}", f"has {len(v)} entries, one per joint; the arm has {nj} "
                                     "joints", v)
            else:
                out[name] = v
        return replace(self, **out)

    @property
    def nj(self) -> int | None:
        """The joints of the values given as vectors (None if every value is one number or left out)."""
        for name in ("tau_max", "qd_max", "q_min", "q_max", "du_max"):
            v = getattr(self, name)
            if v is not None and v.ndim == 1:
                return len(v)
        return None

    def qp_state_bounds(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Speed limit and joint range used inside the QP, backed off by ``margin``.

        A joint range with an infinite end (no range) is not backed off.
        """
        span = self.q_max - self.q_min
        if np.all(np.isfinite(span)):
            lo, hi = self.q_min + self.margin * span, self.q_max - self.margin * span
        else:
            free = ~np.isfinite(span)
            with np.errstate(invalid="ignore"):  # (-inf + inf where free: replaced)
                lo, hi = self.q_min + self.margin * span, self.q_max - self.margin * span
            lo, hi = np.where(free, self.q_min, lo), np.where(free, self.q_max, hi)
        return self.qd_max * (1.0 - self.margin), lo, hi

    def enabled(self) -> tuple[str, ...]:
        """The groups that are switched on, in QP order."""
        on = {"torque": self.torque, "velocity": self.velocity, "position": self.position,
              "du": self.du_max is not None}
        return tuple(g for g in GROUPS if on[g])
