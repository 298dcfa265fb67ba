"""Soft limits made exact: the hard version of a step, solved where a slack comes out positive.

A soft group (:mod:`mpcarm.qp.limits`) has one slack per joint (per constraint of a task group),
shared by that joint's rows over the whole horizon, at the cost ``l1 s + l2 s^2 / 2``. The penalty
is exact (the slack stays at zero and the solution is the hard one) when ``l1`` exceeds the sum of
the multipliers of the joint's rows in the hard problem, a sum that grows with the horizon and with
how hard the limits bind; at a fixed ``l1`` the plan then trades the limit against tracking
(docs/constrained.md, "Soft constraints"). In the ``"exact"`` soft mode
(``LimitSettings.soft_mode``) the controller therefore

1. solves the step's QP with the soft groups as usual; if no slack exceeds its tolerance
   (:func:`slack_tolerance`) the plan is used as it is;
2. otherwise solves the **hard version** of the step (:class:`HardVersion`: the same problem with
   every group hard, its own builder and backend, set up at the first such step). If it is
   feasible and accepted, the slacks' ``l1`` are raised to :data:`MARGIN` times the sums of its
   multipliers (:meth:`HardVersion.raise_weights`, a change of q only). The soft QP with the raised
   weights has the hard plan, with zero slacks, as its optimum: the hard solution lifted to it
   (:meth:`HardVersion.lift`, the slacks' multipliers from stationarity) satisfies its KKT
   conditions. The controller solves that QP again from the lifted point and uses its solution
   (the lifted point if that solve fails). The raised weights stay for the following steps (until
   :meth:`HardVersion.reset`), so that a limit that keeps binding is held by the first solve;
3. if the hard version is infeasible (or its solve fails), the soft plan of step 1 is used: the
   limit is bent, as little as the penalty allows.
"""

from __future__ import annotations

import numpy as np

from mpcarm.control import safeguard
from mpcarm.qp import QP, LimitGroup, StageProblem, make_builder
from mpcarm.qp._builder import Builder
from mpcarm.solvers import get_backend
from mpcarm.solvers.base import Backend, Solution, SolverSettings

SLACK_TOL = 1e-7
"""A slack counts as positive above ``SLACK_TOL (1 + |bound|)``, ``|bound|`` the largest finite bound of
its group and joint (the group's units: N m, rad/s, rad, rad/s^2 per step)."""

MARGIN = 2.0
"""The exact mode raises a slack's ``l1`` to this many times the sum of its rows' multipliers in the
hard version (J per unit of violation)."""

HELD = "held"
"""``StepResult.soft_limits`` of a step whose soft solve bent a limit that the hard version kept (its plan used)."""
BENT = "bent"
"""``StepResult.soft_limits`` of a step whose plan bends a soft limit (a slack above its tolerance)."""


def slack_tolerance(builder: Builder) -> np.ndarray:
    """Per slack (``ns``,): the value above which it counts as positive (:data:`SLACK_TOL`)."""
    out = []
    for g in builder.soft_groups:
        for a in range(g.count):
            b = [abs(v) for v in (g.lower[a], g.upper[a]) if np.isfinite(v)]
            out.append(SLACK_TOL * (1.0 + max(b, default=0.0)))
    return np.asarray(out, dtype=float)


def slacks(qp: QP, z: np.ndarray) -> np.ndarray:
    """The slacks of a solution z of a soft QP (``ns``,), in the groups' units."""
    return np.asarray(z[qp.s_slice], dtype=float)


class HardVersion:
    """The hard version of a soft builder's problem: its own builder and backend, and the maps between the two QPs.

    Parameters
    ----------
    soft : Builder
        The controller's builder (with soft groups).
    solver : str
        The backend's name (a second instance of the controller's backend).
    settings : SolverSettings or None
        Its settings (the controller's).
    want_ls, want_dense : bool
        What the backend reads (as the controller's builder).
    """

    def __init__(self, soft: Builder, solver: str, settings: SolverSettings | None, want_ls: bool = False,
                 want_dense: bool = False) -> None:
        self.soft = soft
        self.hard = make_builder(soft.formulation, soft.layout, time_varying=soft.time_varying, hard=True)
        self.hard.want_ls, self.hard.want_dense = want_ls, want_dense
        self.solver = solver
        self._settings = settings
        self._backend: Backend | None = None  # made at the first hard solve: a run that never bends needs none
        self.base_l1 = soft.slack_l1
        self.tolerance = slack_tolerance(soft)
        self._set_up = False
        self.last: tuple[np.ndarray, np.ndarray | None] | None = None  # the last accepted hard (z, y)
        hard_row = {g.name: row for g, row, _, _ in self.hard.row_blocks if isinstance(g, LimitGroup)}
        n_dyn = next((nr for g, _, nr, _ in self.hard.row_blocks if g == "dynamics"), 0)
        # soft row -> hard row (-1: a slack's own row), and the side a soft copy keeps (+1 upper, -1 lower, 0 both)
        to_hard = np.full(soft.m, -1, dtype=np.int64)
        side = np.zeros(soft.m, dtype=np.int64)
        to_hard[:n_dyn] = np.arange(n_dyn)
        slack_rows = np.zeros((soft.ns, soft.N), dtype=np.int64)  # the hard rows of each slack
        self._slack_row0 = 0
        k = 0
        for g, row, nr, is_soft in soft.row_blocks:
            if not isinstance(g, LimitGroup):
                if g == "slack":
                    self._slack_row0 = row
                continue
            hr = hard_row[g.name] + np.arange(nr)
            to_hard[row:row + nr] = hr
            if is_soft:
                to_hard[row + nr:row + 2 * nr] = hr
                side[row:row + nr], side[row + nr:row + 2 * nr] = 1, -1
                n = g.count  # (one slack per joint, or per task constraint)
                for a in range(n):
                    slack_rows[k + a] = hr[a::n]
                k += n
        self._to_hard, self._side, self._slack_rows = to_hard, side, slack_rows
        self._mapped = np.flatnonzero(to_hard >= 0)

    @property
    def backend(self) -> Backend:
        """The hard version's backend (a second instance of the controller's), made at first use."""
        if self._backend is None:
            self._backend = get_backend(self.solver, self._settings)
        return self._backend

    def reset(self) -> None:
        """A new run: the base weights back in the soft builder, the hard backend's state forgotten."""
        self.soft.set_slack_l1(self.base_l1)
        self.last = None
        self._set_up = False

    def bends(self, qp: QP, z: np.ndarray) -> bool:
        """A slack of the soft solution z is above its tolerance."""
        return bool(np.any(slacks(qp, z) > self.tolerance))

    def warm_from_soft(self, z: np.ndarray, y: np.ndarray | None) -> tuple[np.ndarray, np.ndarray | None]:
        """A start for the hard backend from a soft solution.

        Its states and inputs, each hard row's multipliers summed over its soft copies.
        """
        x = np.array(z[:self.hard.n], dtype=float)
        if y is None:
            return x, None
        yh = np.zeros(self.hard.m)
        np.add.at(yh, self._to_hard[self._mapped], y[self._mapped])
        return x, yh

    def solve(self, pb: StageProblem, warm: tuple[np.ndarray, np.ndarray | None] | None, time_budget: float | None,
              check_kkt: bool) -> tuple[QP, Solution | None, safeguard.Rejection | None]:
        """Build and solve the hard version of ``pb``: ``(qp, solution, None)``, or a rejection (infeasible, failed)."""
        qp = self.hard.update(pb)
        backend = self.backend
        try:
            if not self._set_up:
                backend.setup(qp)
                self._set_up = True
            else:
                backend.update(qp)
            if backend.supports_warm_start and warm is not None:
                backend.warm_start(*warm)
            sol, rej = safeguard.timed_solve(backend, qp, time_budget, check_kkt)
        except Exception as exc:  # noqa: BLE001 - a failed hard version leaves the soft plan
            self._set_up = False
            return qp, None, safeguard.exception_rejection(exc)
        if rej is None:
            self.last = (sol.x, sol.y)
        return qp, sol, rej

    def needed_l1(self, y: np.ndarray, scale: float) -> np.ndarray:
        """Per slack (``ns``,): the sum of the hard rows' multipliers ``|y|`` of its joint and group (J per unit)."""
        return scale * np.abs(y[self._slack_rows]).sum(axis=1)

    def raise_weights(self, y: np.ndarray | None, qp: QP) -> np.ndarray:
        """Raise the soft builder's ``l1`` to :data:`MARGIN` times the multipliers' sums (never lower them).

        ``qp`` (the step's soft QP) gets the new q too. Returns the weights now in force.
        """
        l1 = self.soft.slack_l1
        if y is not None and y.shape == (self.hard.m,) and np.all(np.isfinite(y)):
            l1 = np.maximum(l1, MARGIN * self.needed_l1(y, qp.scale))
            self.soft.set_slack_l1(l1, qp)
        return l1

    def lower_weights(self) -> None:
        """The base weights back for the next steps (a step whose hard version is infeasible)."""
        self.soft.set_slack_l1(self.base_l1)

    def lift(self, qp: QP, z: np.ndarray, y: np.ndarray | None) -> tuple[np.ndarray, np.ndarray | None]:
        """A hard solution (z, y) as a point of the soft QP ``qp``.

        Zero slacks, each soft copy keeping the side of its multiplier, the slacks' own rows'
        multipliers from stationarity (``q_s - sum |y| + y_s = 0``).

        It satisfies the soft QP's KKT conditions when its ``l1`` are at least the multipliers' sums
        (:meth:`raise_weights`): the slacks' multipliers then have their sign.
        """
        zs = np.zeros(qp.n)
        zs[:self.hard.n] = z
        if y is None:
            return zs, None
        ys = np.zeros(qp.m)
        m = self._mapped
        yh = y[self._to_hard[m]]
        side = self._side[m]
        ys[m] = np.where(side > 0, np.maximum(yh, 0.0), np.where(side < 0, np.minimum(yh, 0.0), yh))
        q_s = qp.q[qp.s_slice]
        ys[self._slack_row0:self._slack_row0 + len(q_s)] = np.abs(y[self._slack_rows]).sum(axis=1) - q_s
        return zs, ys
