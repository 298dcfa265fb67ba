"""The limit groups of the optimal-control problem, one class per group.

Each group is ``n N`` rows, n per stage of the horizon (one per joint, ``n = nj``, for the joint-space
groups; one per constraint for the task groups), ``lo <= a z + offset <= hi``.
A group knows which expression of the decision variables its rows bound (the inputs ``u_j``,
their differences, or the predicted states) and what per-step offset its bounds carry; the
formulation (:mod:`mpcarm.qp.condensed`, :mod:`mpcarm.qp.sparse`) says how those expressions
read in its variables. Adding a group touches one class here.

Groups, in the order their rows appear in the QP (:data:`GROUP_ORDER`):

* :class:`TorqueLimit`: ``-tau_max <= M u_j + g <= tau_max`` (eq. 15, M and g of the stage);
* :class:`VelocityLimit`: ``lo <= qd_{k+i} <= hi`` on the predicted joint speeds;
* :class:`PositionLimit`: ``lo <= q_{k+i} <= hi`` on the predicted joint angles;
* :class:`RateLimit`: ``|u_j - u_{j-1}| <= du_max`` (``u_{-1}`` the previous move; free at the
  first move of a run);
* :class:`TaskLimit`, :class:`SoftTaskLimit`: ``m N`` rows ``C_i q_{k+i} >= b_i`` whose coefficients
  (m, nj per stage) and bounds change every step (:attr:`StageProblem.task_rows`,
  :attr:`StageProblem.task_lower`): the linearised task-space constraints of
  :mod:`mpcarm.control.task_space` (the hard ones, and the soft ones).

A **soft** group gets one slack per joint (per constraint: one per row of a stage), ``s >= 0``,
shared by all the rows of that joint over the horizon, relaxing both sides
(``lo - s <= a z <= hi + s``), at the cost ``l1 s + l2 s^2 / 2`` (see :mod:`mpcarm.control.constraints`
for why and how the penalties are chosen, and :mod:`mpcarm.control.soft` for how the controller makes
them exact).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING, ClassVar

import numpy as np

from mpcarm import _validate
from mpcarm.exceptions import ParameterError

if TYPE_CHECKING:  # pragma: no cover
    from mpcarm.qp._builder import Builder


@dataclass(frozen=True, eq=False)
class LimitGroup:
    """A group of ``nj N`` limit rows, per joint ``lower <= expression <= upper``.

    Attributes
    ----------
    lower, upper : numpy.ndarray, shape (nj,)
        Per-joint bounds in the group's units (N m, rad/s, rad, rad/s^2); ``-inf``/``inf`` for
        a free side. The length nj is the group's (one side may be given as one number, taking
        the other's length); a :class:`~mpcarm.qp.problem.Layout` refuses a group of another
        length than its joints.
    soft : bool
        Relax the group by a slack per joint (exact L1 penalty).
    l1, l2 : float
        The slacks' linear and quadratic penalties (units of J per unit of violation).
    """

    name: ClassVar[str] = ""
    per_joint: ClassVar[bool] = True
    """The group has one row per joint and stage (its length is the layout's nj); else :attr:`count` rows."""
    free_without_previous_move: ClassVar[bool] = False
    """The rows of the first move have no bound at the first step of a run (no ``u_prev``)."""
    lower: np.ndarray
    upper: np.ndarray
    soft: bool = False
    l1: float = 10.0
    l2: float = 0.1

    def __post_init__(self) -> None:
        n = self._length()
        lo = _validate.joint_vector(f"{self.name}.lower", self.lower, n, finite=False)
        hi = _validate.joint_vector(f"{self.name}.upper", self.upper, n, finite=False)
        _validate.joint_order(f"{self.name}.lower", lo, f"{self.name}.upper", hi, strict=False)
        object.__setattr__(self, "lower", lo)
        object.__setattr__(self, "upper", hi)
        object.__setattr__(self, "soft", bool(self.soft))
        object.__setattr__(self, "l1", _validate.number(f"{self.name}.l1", self.l1, lower=0.0, strict=True))
        object.__setattr__(self, "l2", _validate.number(f"{self.name}.l2", self.l2, lower=0.0, strict=True))

    def _length(self) -> int:
        """The joints nj: the length of the first side not given as one number."""
        for side in ("lower", "upper"):
            value = getattr(self, side)
            try:
                shape = np.shape(value)
            except ValueError:  # ragged: joint_vector names it
                return max(len(value), 1)  # type: ignore[arg-type]
            if len(shape) >= 1 and shape[0] == 0:
                raise ParameterError(f"{self.name}.{side}", "must have one entry per joint, got none", value)
            if len(shape) >= 1:  # (more than one axis: refused by joint_vector, naming the side)
                return shape[0]
        raise ParameterError(f"{self.name}.lower", "lower and upper are one number each; give per-joint arrays "
                             "(their length is the joint count)", self.lower)

    @property
    def nj(self) -> int:
        """Joints: the length of ``lower`` and ``upper``."""
        return len(self.lower)

    @property
    def count(self) -> int:
        """Rows per stage (and slacks of a soft group): the length of ``lower`` and ``upper``."""
        return len(self.lower)

    def rows(self, f: Builder) -> tuple[np.ndarray, np.ndarray, np.ndarray | int, np.ndarray | float]:
        """The group's pattern: (local row, column, value source, value coefficient) of its entries."""
        raise NotImplementedError

    def offset(self, f: Builder) -> tuple[np.ndarray | int, np.ndarray | float]:
        """Per-row ``(src, coef)`` of the step's offset: bounds are ``lower/upper + coef * vec[src]``."""
        return 0, 0.0



class TorqueLimit(LimitGroup):
    """``lower - g <= M u_j <= upper - g`` for every move j of the horizon (eq. 15)."""

    name = "torque"

    def rows(self, f: Builder) -> tuple:
        return f.input_rows("M")

    def offset(self, f: Builder) -> tuple:
        return f.bound_src("g"), -1.0


class RateLimit(LimitGroup):
    """``lower <= u_j - u_{j-1} <= upper``; ``u_{-1}`` is the previous move of the run."""

    name = "du"
    free_without_previous_move = True

    def rows(self, f: Builder) -> tuple:
        return f.difference_rows()

    def offset(self, f: Builder) -> tuple:
        first = np.arange(f.nj * f.N) < f.nj
        return np.where(first, f.bound_src("u_prev"), 0), np.where(first, 1.0, 0.0)



class VelocityLimit(LimitGroup):
    """``lower <= qd_{k+i} <= upper`` on the predicted joint speeds, i = 1..N."""

    name = "velocity"

    def rows(self, f: Builder) -> tuple:
        return f.state_rows("velocity")

    def offset(self, f: Builder) -> tuple:
        return f.state_offset("velocity")


class PositionLimit(LimitGroup):
    """``lower <= q_{k+i} <= upper`` on the predicted joint angles, i = 1..N."""

    name = "position"

    def rows(self, f: Builder) -> tuple:
        return f.state_rows("position")

    def offset(self, f: Builder) -> tuple:
        return f.state_offset("position")


@dataclass(frozen=True, eq=False)
class TaskLimit(LimitGroup):
    """``C_i q_{k+i} >= b_i + lower`` on the predicted joint angles, i = 1..N: m rows per stage.

    The rows' coefficients ``C_i`` (m, nj) and bounds ``b_i`` (m,) are the step's
    (:attr:`~mpcarm.qp.problem.StageProblem.task_rows`, ``task_lower``, entries ``start`` to
    ``start + m`` of the problem's constraints): the linearised task-space constraints
    (:mod:`mpcarm.control.task_space`). Each row involves one stage's angles only (stage-local).
    :meth:`of` makes one.

    Attributes
    ----------
    lower, upper : numpy.ndarray, shape (m,)
        Constants added to the step's bounds: zeros and ``inf`` (:meth:`of`) for ``C q >= b``.
    start : int
        Index of the group's first constraint in the problem's task arrays.
    """

    name = "task"
    per_joint = False
    start: int = 0

    def __post_init__(self) -> None:
        super().__post_init__()
        st = self.start
        if isinstance(st, (bool, np.bool_)) or not isinstance(st, (int, np.integer)) or st < 0:
            raise ParameterError(f"{self.name}.start", f"must be an integer >= 0, got {st!r}", st)
        object.__setattr__(self, "start", int(st))

    @classmethod
    def of(cls, count: int, start: int = 0, soft: bool = False, l1: float = 10.0, l2: float = 0.1) -> TaskLimit:
        """A group of ``count`` constraints ``C q >= b`` (bounds zeros and inf), from entry ``start``."""
        if isinstance(count, (bool, np.bool_)) or not isinstance(count, (int, np.integer)) or count < 1:
            raise ParameterError(f"{cls.name}.count", f"must be an integer >= 1, got {count!r}", count)
        return cls(np.zeros(count), np.full(count, np.inf), soft=soft, l1=l1, l2=l2, start=start)

    def rows(self, f: Builder) -> tuple:
        return f.task_rows(self)

    def offset(self, f: Builder) -> tuple:
        return f.task_offset(self)


class SoftTaskLimit(TaskLimit):
    """:class:`TaskLimit` of the soft task-space constraints (a second group, so that hard and soft ones mix)."""

    name = "task_soft"


GROUP_ORDER: tuple[type[LimitGroup], ...] = (TorqueLimit, VelocityLimit, PositionLimit, RateLimit, TaskLimit,
                                             SoftTaskLimit)
"""The order of the groups' rows in the QP."""
