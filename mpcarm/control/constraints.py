"""Limits of the arm as constraints of the MPC over the whole horizon.

Groups (each per joint, each switchable):

* ``torque``: ``-tau_max <= M u_j + g <= tau_max`` for every move j of the horizon, with M and
  g at x_k (eq. 15, frozen like A);
* ``velocity``: ``|qd_{k+i}| <= qd_max`` on the predicted joint speeds, i = 1..N;
* ``position``: ``q_min <= q_{k+i} <= q_max`` on the predicted joint angles;
* ``du``: optional rate limit ``|u_j - u_{j-1}| <= du_max`` (u_{-1} is the previous move);
* ``task``, ``task_soft``: the task-space constraints (``LimitSettings.task``,
  :mod:`mpcarm.control.task_space`), the hard ones and the soft ones, one row per constraint and
  stage, linearised along the prediction at every step (:func:`task_order` gives their order in the QP).

**Soft constraints.** A soft group gets one slack per joint, ``s >= 0``, shared by all the
rows of that joint over the horizon (so it bounds the worst violation), relaxing both sides:
``l - s <= a z <= u + s``. Its cost is the L1 penalty ``rho1 s`` plus a small quadratic
``rho2 s^2 / 2`` that keeps the QP strictly convex in s. The penalty alone is exact (the soft
problem has the hard one's solution, ``s = 0``) only when ``rho1`` exceeds the *sum* of the hard
problem's multipliers of that joint's rows over the horizon, which grows with N and with how hard
the limit binds. So by default (``soft_mode = "exact"``, :mod:`mpcarm.control.soft`) a step whose
slacks come out positive solves its hard version; where that is feasible the slacks' ``rho1`` are
raised above its multipliers (q only), which makes the penalty exact for that step and the next,
and the soft QP is solved again from the hard plan. Where the hard version is infeasible (the state
starts outside a limit, a disturbance pushed it there) the soft plan is used: the QP stays feasible
and the violation is the smallest the penalty allows. ``soft_mode = "penalty"`` is the penalty alone.

**Back-off.** The predictions freeze A over the horizon, so the plant's state after a step
differs slightly from the predicted one. The state groups are therefore enforced with a
small margin inside the limits (``margin``: 0.5 % of ``qd_max`` and of the joint range by
default), so that the *plant* stays within the true limits; torques need none, they are
applied as planned. Summaries always report excesses against the true limits.

Defaults: torque hard, the state groups and ``du`` soft, the exact mode,
``rho1 = 10`` (the starting weight), ``rho2 = 0.1``, in units of the criterion J per rad, rad/s
or rad/s^2 of violation. The multipliers scale with the output weights (``qy^2``); the exact mode
raises ``rho1`` where they need it. A much larger fixed ``rho1`` is no substitute: the sum it must
exceed has no bound, and it makes the QP badly conditioned (first-order solvers, OSQP, then
converge slowly and inaccurately on the fast-move QPs). Measured: docs/results/soft_limits.md.
"""

from __future__ import annotations

import numpy as np

from mpcarm.control.settings import GROUPS, LimitSettings
from mpcarm.exceptions import ParameterError
from mpcarm.qp.limits import LimitGroup, PositionLimit, RateLimit, SoftTaskLimit, TaskLimit, TorqueLimit, VelocityLimit

__all__ = ["GROUPS", "LimitSettings", "limit_groups", "task_order"]


def limit_groups(limits: LimitSettings) -> tuple[LimitGroup, ...]:
    """The QP's limit groups (:mod:`mpcarm.qp.limits`) of resolved limits, the state groups backed off.

    Each group has the limits' joint count nj (the model's, fixed by :meth:`LimitSettings.resolved`).

    Raises
    ------
    ParameterError
        The limits are not resolved (:meth:`LimitSettings.resolved`): a value left out, or one
        number not yet repeated for the model's joints.
    """
    if not isinstance(limits, LimitSettings):
        raise ParameterError("limits", f"must be LimitSettings, got {type(limits).__name__}", limits)
    values = [limits.tau_max, limits.qd_max, limits.q_min, limits.q_max]
    if limits.du_max is not None:
        values.append(limits.du_max)
    if any(v is None or v.ndim != 1 for v in values) or len({len(v) for v in values}) != 1:
        raise ParameterError("limits", "limit values must be resolved (LimitSettings.resolved(arm))")
    qd_max, q_min, q_max = limits.qp_state_bounds()
    make = {
        "torque": lambda: TorqueLimit(-limits.tau_max, limits.tau_max),
        "velocity": lambda: VelocityLimit(-qd_max, qd_max),
        "position": lambda: PositionLimit(q_min, q_max),
        "du": lambda: RateLimit(-np.asarray(limits.du_max), np.asarray(limits.du_max)),
    }
    out = []
    for name in limits.enabled():
        g = make[name]()
        out.append(type(g)(g.lower, g.upper, soft=limits.soft[name], l1=limits.soft_l1, l2=limits.soft_l2))
    order = task_order(limits)
    n_hard = sum(not limits.task[i].soft for i in order)
    if n_hard:
        out.append(TaskLimit.of(n_hard, 0))
    if len(order) > n_hard:
        out.append(SoftTaskLimit.of(len(order) - n_hard, n_hard, soft=True, l1=limits.soft_l1, l2=limits.soft_l2))
    return tuple(out)


def task_order(limits: LimitSettings) -> tuple[int, ...]:
    """The task constraints' order in the QP (indices into ``limits.task``): the hard ones, then the soft ones.

    The problem's ``task_rows`` and ``task_lower`` (:class:`~mpcarm.qp.StageProblem`) follow it.
    """
    task = limits.task
    return tuple(i for i, c in enumerate(task) if not c.soft) + tuple(i for i, c in enumerate(task) if c.soft)
