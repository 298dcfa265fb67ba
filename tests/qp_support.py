"""Test helpers: a step's QP from the pieces the tests compute (limits, weights, model blocks).

``QPBuilder(formulation, N, qy, qu, limits, Ts)`` sets up the real builder of :mod:`mpcarm.qp`
through the controller's own translation of the limits (:func:`mpcarm.control.constraints.limit_groups`);
``update(step_model)`` describes the step as a :class:`mpcarm.qp.StageProblem` and fills the QP.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mpcarm.control.constraints import limit_groups
from mpcarm.control.settings import LimitSettings
from mpcarm.exceptions import ParameterError
from mpcarm.qp import QP, Builder, Layout, StageProblem, make_builder


def model_blocks(arm: object, x: np.ndarray, Ts: float) -> tuple[np.ndarray, ...]:
    """``(E, Phi1, Phi2, M, g)`` of the arm's model (16) at the state x (10,), sampling period Ts (s)."""
    from mpcarm.control import _kernel

    M, N, g = arm.dynamics(x[:5], x[5:])
    E, p1, p2 = _kernel.zoh_blocks(-np.linalg.solve(M, N), Ts)
    return E, p1, p2, M, g


@dataclass
class StepModel:
    """A step's state, references, frozen model blocks, previous move and affine term."""

    x: np.ndarray
    w: np.ndarray
    M: np.ndarray
    g: np.ndarray
    E: np.ndarray
    phi1: np.ndarray
    phi2: np.ndarray
    u_prev: np.ndarray | None = None
    c: np.ndarray | None = None


class QPBuilder:
    """The builder of ``formulation`` for these weights and limits."""

    def __init__(self, formulation: str, horizon: int, qy: np.ndarray, qu: np.ndarray, limits: LimitSettings,
                 Ts: float = 0.01) -> None:
        if not isinstance(limits, LimitSettings):
            raise ParameterError("limits", f"must be LimitSettings, got {type(limits).__name__}", limits)
        self.layout = Layout(horizon, Ts, qy, qu, limit_groups(limits))
        self.builder: Builder = make_builder(formulation, self.layout)

    def __getattr__(self, name: str):  # noqa: ANN204 - forwards want_ls, u_off, ... to the builder
        return getattr(self.__dict__["builder"], name)

    def __setattr__(self, name: str, value: object) -> None:
        if name in ("want_ls", "want_dense"):
            setattr(self.builder, name, value)
        else:
            super().__setattr__(name, value)

    def problem(self, sm: StepModel) -> StageProblem:
        """The stage-wise problem of a step."""
        return StageProblem.frozen(self.layout, np.asarray(sm.x, float), np.asarray(sm.w, float), sm.E, sm.phi1,
                                   sm.phi2, sm.M, sm.g, c=sm.c, u_prev=sm.u_prev)

    def update(self, sm: StepModel) -> QP:
        """The QP of a step."""
        return self.builder.update(self.problem(sm))
