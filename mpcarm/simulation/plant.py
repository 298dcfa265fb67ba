"""The simulated arm: the nonlinear dynamics of eq. (11), integrated by RK4 with substeps.

The torque is held constant over each sampling period (zero-order hold), as a real drive
would apply it. Each period is integrated twice, with n and 2n RK4 substeps; the 2n result
is kept and the difference, divided by 15 (RK4 is fourth order: Richardson), is the
estimate of the local integration error that the result reports.

The paper's arm (:class:`mpcarm.Arm`) is integrated by a compiled RK4 of its own dynamics; any
other :class:`mpcarm.model.RobotModel` by the same RK4 in Python over its ``forward_dynamics``
(Pinocchio's ``aba`` for a :class:`~mpcarm.model.PinocchioModel`).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from mpcarm.arm.arm import Arm
from mpcarm.exceptions import ModelError, ParameterError, ProblemFileError
from mpcarm.model.base import RobotModel
from mpcarm.model.paper import PaperArmModel
from mpcarm.simulation import _kernel


class Plant:
    """Nonlinear arm dynamics under a zero-order-hold torque.

    Parameters
    ----------
    arm : Arm or RobotModel
        The plant (may carry a payload the controller does not know about): the paper's arm
        (a :class:`~mpcarm.model.PaperArmModel` is read as its Arm), or any model of nj joints.
    Ts : float
        Sampling period (s).
    substeps : int
        RK4 substeps per period (the error estimate uses twice as many as well).

    Attributes
    ----------
    arm : Arm or None
        The paper's arm when the plant is it, else None.
    model : RobotModel
        The plant's model (a PaperArmModel of :attr:`arm` for the paper's arm).
    nj : int
        Joints; the state ``x = [q, qd]`` has ``2 nj`` entries.
    """

    def __init__(self, arm: Arm | RobotModel, Ts: float, substeps: int = 4) -> None:
        if isinstance(substeps, bool) or not isinstance(substeps, (int, np.integer)) or substeps < 1:
            raise ParameterError("simulation.substeps", f"must be an integer >= 1, got {substeps!r}", substeps)
        if isinstance(arm, PaperArmModel):
            arm = arm.arm
        if isinstance(arm, Arm):
            self.arm: Arm | None = arm
            self.model: RobotModel = PaperArmModel(arm)
            self._data = arm.dynamics_data
        elif isinstance(arm, RobotModel):
            self.arm, self.model, self._data = None, arm, None
        else:
            raise ParameterError("arm", f"must be an Arm or a RobotModel, got {type(arm).__name__}", arm)
        self.nj = self.model.nq
        self.Ts = float(Ts)
        self.substeps = int(substeps)

    def prepare(self, x: np.ndarray) -> None:
        """Compile (or load from numba's disk cache) the paper arm's RK4 kernel by one substep from ``x`` (2 nj,).

        Nothing is kept: :meth:`step` is the same after it. A model of another arm (its RK4 in
        Python) has nothing to compile.
        """
        if self._data is not None:
            self._rk4(np.array(x, dtype=float, order="C"), np.zeros(self.nj), 1)

    def derivative(self, x: np.ndarray, tau: np.ndarray) -> np.ndarray:
        """``dx/dt = [qd, M^-1 (tau - N qd - g)]`` (eq. 12), shape (2 nj,)."""
        nj = self.nj
        q = np.ascontiguousarray(x[:nj], dtype=float)
        qd = np.ascontiguousarray(x[nj:], dtype=float)
        if self.arm is None:
            return np.concatenate([qd, self.model.forward_dynamics(q, qd, np.asarray(tau, dtype=float))])
        M, N, g = self.arm.terms(q, qd)
        return np.concatenate([qd, np.linalg.solve(M, tau - N @ qd - g)])

    def _rk4(self, x: np.ndarray, tau: np.ndarray, n: int) -> np.ndarray:
        """N RK4 substeps of :meth:`derivative` over one period (compiled for the paper's arm: ``_kernel.rk4``)."""
        x = np.asarray(x, dtype=float)
        tau = np.asarray(tau, dtype=float)
        if self._data is not None:
            return _kernel.rk4(self._data, x, tau, self.Ts, n)
        h = self.Ts / n
        f = self.derivative
        for _ in range(n):  # the compiled kernel's arithmetic
            k1 = f(x, tau)
            k2 = f(x + 0.5 * h * k1, tau)
            k3 = f(x + 0.5 * h * k2, tau)
            k4 = f(x + h * k3, tau)
            x = x + (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
        return x

    def step(self, x: np.ndarray, tau: np.ndarray) -> tuple[np.ndarray, float]:
        """Advance one period. Returns the new state and the error estimate (inf-norm)."""
        coarse = self._rk4(x, tau, self.substeps)
        fine = self._rk4(x, tau, 2 * self.substeps)
        return fine, float(np.max(np.abs(fine - coarse)) / 15.0)


def make_plant(problem: Any) -> Any:
    """The simulated arm of a problem: :class:`Plant` (RK4) or :class:`~mpcarm.simulation.MujocoPlant`.

    Parameters
    ----------
    problem : mpcarm.problem.Problem
        The run; its ``[simulation]`` table says which plant (``plant``), and with what payload,
        mass mismatch (RK4 only), MJCF and contacts (MuJoCo only).

    Raises
    ------
    mpcarm.ProblemFileError
        The MuJoCo model cannot be built for the problem's URDF arm (its MJCF's joints are not the
        URDF's, an inertia MuJoCo refuses, ...): the key ``simulation.mjcf`` (or ``simulation.plant``
        without an MJCF) of the problem's file.
    """
    s = problem.simulation
    if s.plant == "rk4":
        return Plant(problem.plant_model(), problem.Ts, s.substeps)
    from mpcarm.simulation.mujoco_plant import MujocoPlant

    robot = problem.robot
    assert robot is not None  # the reader refuses a MuJoCo plant for the paper's arm
    if s.mass_scale != 1.0:
        raise ParameterError("simulation.mass_scale", "scales the RK4 plant's masses; the MuJoCo plant takes "
                             "its masses from its model", s.mass_scale)
    try:
        return MujocoPlant(robot.urdf, problem.Ts, s.substeps, locked_joints=dict(robot.locked_joints),
                           payload=s.payload, payload_frame=robot.frame, mjcf=s.mjcf, contacts=s.contacts,
                           joint_names=robot.base_model.joint_names)
    except ModelError as exc:  # a file's MuJoCo model: name the file and its key
        raise ProblemFileError("simulation.mjcf" if s.mjcf is not None else "simulation.plant", exc.message,
                               problem.source) from exc
