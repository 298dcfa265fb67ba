"""Task-space constraints: half-spaces and keep-out spheres and boxes for points of the arm.

A constraint holds one frame of the model (its origin ``p(q)``, :meth:`RobotModel.frame_placement`)
clear of a region of the base frame:

* :class:`Plane`: the half-space ``n . p >= offset`` (``n`` the unit normal, pointing to the side
  the point must stay on; a table, a wall);
* :class:`Sphere`: keep-out, ``|p - c| >= radius``;
* :class:`Box`: keep-out of an oriented box (centre, half extents, rotation).

Each has an exact **clearance** ``d(p)``, the signed distance of the point to the region in metres
(negative: inside, penetration), and the constraint is ``d(p(q)) >= margin``. The margin is
separate from the geometry: the clearance reports the geometry only.

**Linearisation** (the method of acados' and of most MPC codes' "linearised obstacle avoidance":
the tangent plane at the closest point). ``d`` is nonlinear in the joint angles; the controller
linearises it at the angles ``q_bar_i`` it predicts for each stage i of the horizon, the previous
step's plan shifted by one step (the frozen state q_k at the first step and after a fallback):

    d(p(q)) ~= d_i + n_i' J_i (q - q_bar_i),    d_i = d(p(q_bar_i)),  n_i = grad d(p(q_bar_i)),

with ``J_i`` the linear rows of the frame's Jacobian at ``q_bar_i`` (world-aligned,
:meth:`RobotModel.frame_jacobian` rows 0-2). ``n_i`` is the unit gradient of the signed distance:
the plane's own normal; for a sphere the direction from the centre to the point; for a box the
direction from the closest surface point to the point outside it, and the normal of the nearest
face inside it (:meth:`TaskConstraint.linearise`). ``d_i + n_i'(p - p_bar)`` is then the signed
distance of p to the tangent plane of the region at the closest point: the keep-out region is
replaced by that half-space, which is convex, so the QP stays convex, and it contains the region
(the region is convex), so the linearised row is conservative in p. Each stage's row

    n_i' J_i q_{k+i} >= margin - d_i + n_i' J_i q_bar_i                                  (row i)

is linear in the predicted joint angles of that stage only (:func:`linearised_rows`), which is what
the QP's task group (:class:`mpcarm.qp.limits.TaskLimit`) takes: its rows are stage-local.
Its error is second order in ``q - q_bar`` (the curvature of the region and of the arm's
kinematics): tested along random motions in tests/test_task_space.py.

Frames are the model's: the paper arm's operating points ``"E"``, ``"F"``, ``"T"``, ``"P"`` (and
``"U"``, ``"V"``), any frame of a URDF arm (:attr:`RobotModel.frame_names`).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, ClassVar

import numpy as np

from mpcarm import _validate
from mpcarm.exceptions import ParameterError

if TYPE_CHECKING:  # pragma: no cover
    from mpcarm.model.base import RobotModel

__all__ = ["BINDING_TOL", "Box", "Plane", "Sphere", "TaskConstraint", "as_model", "binding", "check_constraints",
           "check_start_and_goal", "clearances", "constraint_names", "linearised_rows", "min_clearance"]


def _vec3(field: str, value: object, *, nonzero: bool = False, positive: bool = False) -> np.ndarray:
    """``value`` as a finite float array of shape (3,) (ParameterError naming ``field``)."""
    if isinstance(value, (str, bytes)):
        raise ParameterError(field, f"must be three numbers (x, y, z), got {value!r}", value)
    try:
        arr = np.array(value, dtype=float)
    except (TypeError, ValueError):
        raise ParameterError(field, f"must be three numbers (x, y, z), got {value!r}", value) from None
    if arr.shape != (3,):
        raise ParameterError(field, f"must be three numbers (x, y, z), got shape {arr.shape}", value)
    if not np.all(np.isfinite(arr)):
        raise ParameterError(field, "must be finite", value)
    if nonzero and not np.linalg.norm(arr) > 0:
        raise ParameterError(field, "must not be zero (a direction)", value)
    if positive and np.any(arr <= 0):
        raise ParameterError(field, f"every entry must be > 0 (m), got {arr.tolist()}", value)
    arr.flags.writeable = False
    return arr


@dataclass(frozen=True, eq=False)
class TaskConstraint:
    """A frame of the arm kept clear of a region: ``clearance(p(q)) >= margin``.

    Attributes
    ----------
    point : str
        The frame whose origin is constrained (one of the model's ``frame_names``).
    margin : float
        Required clearance (m), >= 0 (a clearance radius of the point).
    soft : bool
        Relax the constraint by a slack (one per constraint, shared over the horizon, like the
        joint-space groups' slacks) instead of enforcing it hard.
    name : str
        The constraint's name in reports and errors; empty: its kind and position in its list
        (:func:`constraint_names`).
    """

    kind: ClassVar[str] = ""
    point: str
    margin: float = field(default=0.0, kw_only=True)
    soft: bool = field(default=False, kw_only=True)
    name: str = field(default="", kw_only=True)

    def __post_init__(self) -> None:
        if not isinstance(self.point, str) or not self.point:
            raise ParameterError(f"{self.kind}.point", f"must be a frame name (str), got {self.point!r}", self.point)
        object.__setattr__(self, "margin", _validate.number(f"{self.kind}.margin", self.margin, lower=0.0))
        if not np.isfinite(self.margin):
            raise ParameterError(f"{self.kind}.margin", "must be finite (m)", self.margin)
        if not isinstance(self.soft, (bool, np.bool_)):
            raise ParameterError(f"{self.kind}.soft", f"must be true or false, got {self.soft!r}", self.soft)
        object.__setattr__(self, "soft", bool(self.soft))
        if not isinstance(self.name, str):
            raise ParameterError(f"{self.kind}.name", f"must be a string, got {self.name!r}", self.name)

    def clearance(self, p: np.ndarray) -> float:
        """The signed distance (m) of the point p (3,) to the region: negative inside (penetration)."""
        return self.linearise(p)[1]

    def linearise(self, p: np.ndarray) -> tuple[np.ndarray, float]:
        """``(n, d)``: the unit gradient n (3,) of the signed distance at p and the distance d (m).

        ``d + n' (p' - p)`` is the signed distance of p' to the tangent plane at the closest point.
        """
        n, d = self.linearise_many(np.asarray(p, dtype=float).reshape(1, 3))
        return n[0], float(d[0])

    def linearise_many(self, P: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """:meth:`linearise` at the rows of P (T, 3): the gradients (T, 3) and the distances (T,)."""
        raise NotImplementedError


@dataclass(frozen=True, eq=False)
class Plane(TaskConstraint):
    """The half-space ``n . p >= offset`` the point must stay in (a table top, a wall).

    Attributes
    ----------
    normal : numpy.ndarray, shape (3,)
        The plane's normal, pointing to the allowed side; normalised on creation.
    offset : float
        ``n . p`` on the plane (m), n the unit normal; ignored when ``through`` is given.
    through : numpy.ndarray or None, shape (3,)
        A point on the plane (m); sets ``offset = n . through``.
    """

    kind: ClassVar[str] = "plane"
    normal: np.ndarray
    offset: float = 0.0
    through: np.ndarray | None = None

    def __post_init__(self) -> None:
        super().__post_init__()
        n = _vec3("plane.normal", self.normal, nonzero=True)
        n = n / np.linalg.norm(n)
        n.flags.writeable = False
        object.__setattr__(self, "normal", n)
        if self.through is not None:
            t = _vec3("plane.through", self.through)
            object.__setattr__(self, "through", t)
            object.__setattr__(self, "offset", float(n @ t))
        else:
            off = _validate.number("plane.offset", self.offset)
            if not np.isfinite(off):
                raise ParameterError("plane.offset", "must be finite (m)", self.offset)
            object.__setattr__(self, "offset", off)

    def linearise_many(self, P: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The unit normal at every point, and ``n . p - offset``."""
        return np.broadcast_to(self.normal, P.shape).copy(), P @ self.normal - self.offset


@dataclass(frozen=True, eq=False)
class Sphere(TaskConstraint):
    """Keep-out sphere: ``|p - centre| >= radius`` (+ margin).

    Attributes
    ----------
    centre : numpy.ndarray, shape (3,)
        Centre (m).
    radius : float
        Radius (m), >= 0 (0: a keep-out point, the margin its clearance radius).
    """

    kind: ClassVar[str] = "sphere"
    centre: np.ndarray
    radius: float

    def __post_init__(self) -> None:
        super().__post_init__()
        object.__setattr__(self, "centre", _vec3("sphere.centre", self.centre))
        r = _validate.number("sphere.radius", self.radius, lower=0.0)
        if not np.isfinite(r):
            raise ParameterError("sphere.radius", "must be finite (m)", self.radius)
        object.__setattr__(self, "radius", r)

    def linearise_many(self, P: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The directions from the centre to the points (``+z`` at the centre) and ``|p - c| - radius``."""
        v = P - self.centre
        r = np.sqrt(np.einsum("ij,ij->i", v, v))
        n = np.zeros_like(v)
        n[:, 2] = 1.0  # (at the centre every direction is a gradient)
        np.divide(v, r[:, None], out=n, where=r[:, None] > 0)
        return n, r - self.radius


@dataclass(frozen=True, eq=False)
class Box(TaskConstraint):
    """Keep-out box: centre, half extents along its axes, and the rotation of its axes.

    Its clearance is the exact signed distance of the point to the box: the distance to the box
    outside, minus the distance to the nearest face inside.

    Attributes
    ----------
    centre : numpy.ndarray, shape (3,)
        Centre (m).
    half_extents : numpy.ndarray, shape (3,)
        Half the box's sides along its axes (m), each > 0.
    rotation : numpy.ndarray or None, shape (3, 3)
        Its columns are the box's axes in the base frame (a rotation matrix); None: the base's.
    """

    kind: ClassVar[str] = "box"
    centre: np.ndarray
    half_extents: np.ndarray
    rotation: np.ndarray | None = None

    def __post_init__(self) -> None:
        super().__post_init__()
        object.__setattr__(self, "centre", _vec3("box.centre", self.centre))
        object.__setattr__(self, "half_extents", _vec3("box.half_extents", self.half_extents, positive=True))
        if self.rotation is not None:
            try:
                R = np.array(self.rotation, dtype=float)
            except (TypeError, ValueError):
                raise ParameterError("box.rotation", f"must be a 3 x 3 rotation matrix, got {self.rotation!r}",
                                     self.rotation) from None
            if R.shape != (3, 3) or not np.all(np.isfinite(R)) or not np.allclose(R.T @ R, np.eye(3), atol=1e-6) \
                    or np.linalg.det(R) < 0:
                raise ParameterError("box.rotation", "must be a 3 x 3 rotation matrix (orthonormal, det +1)",
                                     self.rotation)
            R.flags.writeable = False
            object.__setattr__(self, "rotation", R)

    def linearise_many(self, P: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The signed distance's gradients and values.

        Outside, the direction from the closest surface point to p and the distance; inside (or on
        the surface), the nearest face's outward normal and minus the distance to that face.
        """
        v = P - self.centre
        R = self.rotation
        d = v if R is None else v @ R  # the points in the box's axes
        h = self.half_extents
        q = np.abs(d) - h
        out = d - np.clip(d, -h, h)  # from the closest surface point (zero inside)
        dist_out = np.sqrt(np.einsum("ij,ij->i", out, out))
        outside = np.any(q > 0, axis=1)
        k = np.argmax(q, axis=1)  # inside: the nearest face
        rows = np.arange(len(P))
        n = np.zeros_like(d)
        n[rows, k] = np.where(d[rows, k] >= 0, 1.0, -1.0)
        np.divide(out, dist_out[:, None], out=n, where=outside[:, None])
        dist = np.where(outside, dist_out, q[rows, k])
        return (n if R is None else n @ R.T), dist


# -- lists of constraints on a model ---------------------------------------------------------
def constraint_names(constraints: Sequence[TaskConstraint]) -> tuple[str, ...]:
    """The constraints' names: each one's ``name``, or ``"<kind> <i>"`` (1-based position); unique.

    Raises
    ------
    ParameterError
        A constraint that is not a :class:`TaskConstraint`, or two with the same name.
    """
    out: list[str] = []
    for i, c in enumerate(constraints):
        if not isinstance(c, TaskConstraint):
            raise ParameterError("task_constraints", f"must be Plane, Sphere or Box objects, got "
                                 f"{type(c).__name__}", c)
        name = c.name or f"{c.kind} {i + 1}"
        if name in out:
            raise ParameterError("task_constraints", f"two constraints are named {name!r}; names must be unique", name)
        out.append(name)
    return tuple(out)


def check_constraints(model: RobotModel, constraints: Sequence[TaskConstraint]) -> tuple[TaskConstraint, ...]:
    """The constraints as a tuple, after checking their names and that ``model`` has their frames.

    Raises
    ------
    ParameterError
        As :func:`constraint_names`; :class:`~mpcarm.ModelError` (a ParameterError) for a frame the
        model does not have, listing its frames.
    """
    constraints = tuple(constraints)
    constraint_names(constraints)
    model = as_model(model)
    for c in constraints:
        model._frame(c.point)
    return constraints


def as_model(model: object) -> RobotModel:
    """``model`` as a :class:`~mpcarm.model.RobotModel` (a model unchanged).

    The paper's :class:`~mpcarm.Arm` (what ``Problem.controller_model()`` gives for it) becomes its
    :class:`~mpcarm.model.PaperArmModel`.

    Raises
    ------
    ParameterError
        Neither an Arm nor a RobotModel.
    """
    from mpcarm.arm.arm import Arm
    from mpcarm.model.base import RobotModel
    from mpcarm.model.paper import PaperArmModel

    if isinstance(model, Arm):
        return PaperArmModel(model)
    if not isinstance(model, RobotModel):
        raise ParameterError("model", f"must be a RobotModel or the paper's Arm, got {type(model).__name__}", model)
    return model


def _positions_and_jacobians(model: RobotModel, constraints: Sequence[TaskConstraint], Q: np.ndarray,
                             jacobians: bool) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray]]:
    """Per frame of the constraints: its positions (T, 3) along Q (T, nj) and, if asked, its Jacobians (T, 3, nj)."""
    from mpcarm.model.paper import PaperArmModel

    P: dict[str, np.ndarray] = {}
    J: dict[str, np.ndarray] = {}
    if isinstance(model, PaperArmModel):  # the paper's arm: its batched kinematics, every stage at once
        for frame in dict.fromkeys(c.point for c in constraints):
            model._frame(frame)
            P[frame] = model.arm.fk(Q, point=frame, s=model.stroke)[:, :3, 3]
            if jacobians:  # (Arm.jacobian's rows 0-2 are frame_jacobian's linear rows)
                J[frame] = model.arm.jacobian(Q, point=frame, s=model.stroke)[:, :3, :]
        return P, J
    for frame in dict.fromkeys(c.point for c in constraints):
        P[frame] = np.array([model.frame_placement(q, frame)[0] for q in Q]).reshape(len(Q), 3)
        if jacobians:
            J[frame] = np.array([model.frame_jacobian(q, frame)[:3] for q in Q]).reshape(len(Q), 3, model.nv)
    return P, J


def _trajectory(model: RobotModel, Q: object, name: str = "Q") -> np.ndarray:
    try:
        Q = np.array(Q, dtype=float)
    except (TypeError, ValueError):
        raise ParameterError(name, f"must be joint angles of shape (T, {model.nq}), got {Q!r}", Q) from None
    if Q.ndim == 1:
        Q = Q[None]
    if Q.ndim != 2 or Q.shape[1] != model.nq or not np.all(np.isfinite(Q)):
        raise ParameterError(name, f"must be finite joint angles of shape (T, {model.nq}), got shape {Q.shape}", Q)
    return Q


def clearances(model: RobotModel, constraints: Sequence[TaskConstraint], Q: object) -> np.ndarray:
    """The exact clearance (m) of each constraint along a joint trajectory: shape (T, m).

    Parameters
    ----------
    model : RobotModel or Arm
        The arm (its frames; the paper's Arm is read as its PaperArmModel, :func:`as_model`).
    constraints : sequence of TaskConstraint
        m constraints.
    Q : array_like, shape (T, nj) or (nj,)
        Joint angles (rad).
    """
    model = as_model(model)
    Q = _trajectory(model, Q)
    P, _ = _positions_and_jacobians(model, constraints, Q, False)
    out = np.empty((len(Q), len(constraints)))
    for j, c in enumerate(constraints):
        out[:, j] = c.linearise_many(P[c.point])[1]
    return out


def min_clearance(model: RobotModel, constraints: Sequence[TaskConstraint], Q: object) -> dict[str, float]:
    """Each constraint's minimum clearance (m; negative: penetration) over a joint trajectory Q (T, nj).

    Keys are :func:`constraint_names`; the margin is not subtracted (the geometry's clearance).
    ``model`` as in :func:`clearances` (e.g. ``problem.controller_model()``, ``result.q``).
    """
    names = constraint_names(constraints)
    C = clearances(model, constraints, Q)
    return {n: float(C[:, j].min()) if len(C) else float("nan") for j, n in enumerate(names)}


BINDING_TOL = 1e-3
"""How close to its margin (m) a clearance counts as binding (:func:`binding`)."""


def binding(model: RobotModel, constraints: Sequence[TaskConstraint], Q: object, tol: float = BINDING_TOL
            ) -> np.ndarray:
    """Where each constraint binds along a joint trajectory Q (T, nj): clearance <= margin + tol, shape (T, m).

    ``tol`` (m, >= 0): how close to its margin a clearance counts as binding (the closed loop keeps
    the linearised rows, so the exact clearance sits within the linearisation's error of the margin).
    """
    tol = _validate.number("tol", tol, lower=0.0)
    margins = np.array([c.margin for c in constraints], dtype=float)
    return clearances(model, constraints, Q) <= margins + tol


def linearised_rows(model: RobotModel, constraints: Sequence[TaskConstraint], Qbar: object
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The linearised rows of every constraint at the angles ``Qbar`` (N, nj) of the stages.

    Row (i, j): ``C[i, j] . q_{k+i} >= lower[i, j]`` with ``C[i, j] = n' J_p(q_bar_i)`` and
    ``lower[i, j] = margin_j - d_ij + C[i, j] . q_bar_i`` (the module docstring, "row i").

    Returns
    -------
    C : numpy.ndarray, shape (N, m, nj)
        The rows' coefficients on the joint angles (m/rad).
    lower : numpy.ndarray, shape (N, m)
        Their lower bounds (m).
    d : numpy.ndarray, shape (N, m)
        The exact clearances at ``Qbar`` (m).
    """
    model = as_model(model)
    Qbar = _trajectory(model, Qbar, "Qbar")
    P, J = _positions_and_jacobians(model, constraints, Qbar, True)
    N, m = len(Qbar), len(constraints)
    C = np.empty((N, m, model.nq))
    lower = np.empty((N, m))
    d = np.empty((N, m))
    for j, c in enumerate(constraints):
        n, dist = c.linearise_many(P[c.point])
        C[:, j] = np.einsum("ia,iab->ib", n, J[c.point])
        d[:, j] = dist
        lower[:, j] = c.margin - dist + np.einsum("ib,ib->i", C[:, j], Qbar)
    return C, lower, d


def check_start_and_goal(model: RobotModel, constraints: Sequence[TaskConstraint], q_start: object,
                         q_goal: object) -> None:
    """Refuse a run that cannot keep its hard constraints: its start or its goal violates one.

    A hard constraint whose clearance at the start angles ``q_start`` is below its margin (inside
    an obstacle, behind a plane, or within the margin, which the first steps cannot restore), or at
    the goal ``q_goal`` (the path ends where the constraint forbids: the controller could only stop
    short of it, or penetrate). Soft constraints are not checked: they may start violated.

    Raises
    ------
    ParameterError
        ``field`` the constraint's name (:func:`constraint_names`); the message says which end,
        the point, the clearance and the margin.
    """
    names = constraint_names(constraints)
    if not constraints:
        return
    C = clearances(model, constraints, np.vstack([np.ravel(q_start), np.ravel(q_goal)]))
    for j, (c, name) in enumerate(zip(constraints, names, strict=True)):
        if c.soft:
            continue
        for k, end in enumerate(("start", "goal")):
            d = C[k, j]
            if d < c.margin:
                where = ("inside it" if c.kind != "plane" else "on its forbidden side") if d < 0 else \
                    f"within its margin ({c.margin:g} m)"
                raise ParameterError(name, f"the {end} puts point {c.point} {where}: clearance {d * 1e3:.1f} mm, "
                                     f"margin {c.margin * 1e3:.1f} mm; the hard {c.kind} cannot be kept (move the "
                                     f"{end}, or the {c.kind}, or make it soft)", d)
