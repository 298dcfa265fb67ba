"""The optimal-control problem of one step and its QP formulations (below control and solvers).

* :mod:`mpcarm.qp.problem`: :class:`Layout` and :class:`StageProblem`, the stage-wise description
  of one step's problem (dynamics blocks, cost, limit groups) — pure data;
* :mod:`mpcarm.qp.limits`: one class per limit group (torque, velocity, position, rate);
* :mod:`mpcarm.qp.condensed` (eq. 24 substituted) and :mod:`mpcarm.qp.sparse` (the model kept as
  equality rows): the builders that turn a description into a :class:`QP`;
* :mod:`mpcarm.qp.qp`: the :class:`QP` type, its residuals, save and load;
* :mod:`mpcarm.qp.square_root`: the paper's square-root (QR) minimisation, eq. (25)-(28);
* :mod:`mpcarm.qp._kernel`: the compiled condensing, sparse-matrix and KKT kernels.

Nothing here imports :mod:`mpcarm.control`, :mod:`mpcarm.solvers` or :mod:`mpcarm.simulation`, and
nothing here fixes a joint count: every size comes from the layout (``Layout.nj``, ``Layout.nx``, the
length of its weights) or from the arrays' shapes.
"""

from mpcarm.exceptions import ParameterError
from mpcarm.qp._builder import Builder
from mpcarm.qp.condensed import CondensedBuilder
from mpcarm.qp.limits import (
    GROUP_ORDER,
    LimitGroup,
    PositionLimit,
    RateLimit,
    SoftTaskLimit,
    TaskLimit,
    TorqueLimit,
    VelocityLimit,
)
from mpcarm.qp.problem import Layout, StageProblem
from mpcarm.qp.qp import FORMULATIONS, QP
from mpcarm.qp.sparse import SparseBuilder

BUILDERS: dict[str, type[Builder]] = {"condensed": CondensedBuilder, "sparse": SparseBuilder}
"""One builder per formulation."""


def make_builder(formulation: str, layout: Layout, time_varying: bool = False, hard: bool = False) -> Builder:
    """The builder of ``formulation`` (``"condensed"`` or ``"sparse"``) for ``layout`` (``hard``: every group hard)."""
    if formulation not in BUILDERS:
        raise ParameterError("formulation", f"must be one of {FORMULATIONS}, got {formulation!r}", formulation)
    return BUILDERS[formulation](layout, time_varying=time_varying, hard=hard)


__all__ = [
    "BUILDERS",
    "FORMULATIONS",
    "GROUP_ORDER",
    "QP",
    "Builder",
    "CondensedBuilder",
    "Layout",
    "LimitGroup",
    "PositionLimit",
    "RateLimit",
    "SoftTaskLimit",
    "SparseBuilder",
    "StageProblem",
    "TaskLimit",
    "TorqueLimit",
    "VelocityLimit",
    "make_builder",
]
