"""Paths for any arm: full poses of a frame (position and orientation), or joint-space waypoints.

The paths of :mod:`mpcarm.references.path` are in the paper's 5-D operation coordinates. The paths
here are for any :class:`mpcarm.model.RobotModel`:

* :class:`PosePath` -- the pose (position and rotation, both in the base frame) of one of the
  model's frames. It starts at ``start`` (a pose, or a joint vector whose forward kinematics gives
  the pose) and every segment goes from the end of the previous one:

  - :class:`PoseLine` -- the position moves straight to ``to``;
  - :class:`PoseArc` -- the position moves on the circular arc through ``via`` to ``to`` (the
    same circle as :class:`mpcarm.references.Arc`);

  each with ``rotation=None`` (the orientation is held) or a rotation to reach at the segment's
  end. The orientation is interpolated on SO(3) by spherical linear interpolation (slerp) with the
  path parameter: ``R(sigma) = exp((sigma / L) [omega_L]) R0`` with ``omega_L = log(R1 R0^T)`` the
  rotation vector (base frame) from the start rotation ``R0`` to the end rotation ``R1``, the
  shorter way round (angle in ``[0, pi]``). The frame's angular velocity is then
  ``omega sigma_dot`` with the constant ``omega = omega_L / L`` (rad per unit of ``sigma``).
* :class:`JointPath` -- straight lines in joint space between waypoints, at rest at each one.

**Path parameter.** On a pose segment ``sigma`` is the arc length of the position (m), from 0 to
the segment's length ``L``, as on the paper's paths. A segment that only turns (its position moves
by less than ``MIN_LENGTH``) is a *pure rotation*: its ``sigma`` is the arc length travelled by a
point ``rotation_radius`` (default :data:`ROTATION_RADIUS` = 0.1 m) away from the frame's origin,
``L = rotation_radius * angle``, so the path's speed limit bounds that point's speed (with
``rotation_radius = 1`` m, ``sigma`` is the angle in rad). On a joint segment ``sigma`` is the
Euclidean length of the joint displacement (rad, or m for prismatic joints), and the path limits
are in those units.

Degenerate segments (no motion at all, coincident or collinear arc points) raise
:class:`mpcarm.PathError` naming the segment when the path is built; reachability and the joint
limits are checked when the reference is made (:func:`mpcarm.references.make_pose_reference`).

Conventions: positions in m, rotations as (3, 3) matrices whose columns are the frame's axes in
base coordinates, or unit quaternions ``[x, y, z, w]`` (scalar last, as scipy and Pinocchio).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from mpcarm.exceptions import ParameterError, PathError
from mpcarm.references.path import MIN_LENGTH, Arc, Line, SegmentGeometry, _array, _fmt

ROTATION_RADIUS = 0.1
"""Default radius (m) that turns the angle of a pure rotation into its path length."""

MIN_ANGLE = 1e-9
"""Rotations smaller than this (rad) count as none: the segment holds its orientation."""

ORTHONORMAL_TOL = 1e-6
"""Largest ``|R^T R - I|`` (entrywise) of a rotation matrix given as input."""


def _rotation(value: object, name: str) -> np.ndarray:
    """A rotation matrix (3, 3) from a matrix, a quaternion ``[x, y, z, w]`` or a scipy Rotation."""
    if isinstance(value, Rotation):
        if value.single:
            return value.as_matrix()
        raise ParameterError(name, "must be a single rotation, got a stack of rotations", value)
    try:
        arr = np.array(value, dtype=float)
    except (TypeError, ValueError) as exc:
        raise ParameterError(name, "must be a rotation matrix (3, 3) or a quaternion [x, y, z, w]", value) from exc
    if not np.all(np.isfinite(arr)):
        raise ParameterError(name, "must be finite (no NaN or inf)", value)
    if arr.shape == (4,):
        norm = float(np.linalg.norm(arr))
        if norm < 1e-9:
            raise ParameterError(name, "a quaternion [x, y, z, w] must not be zero", value)
        return Rotation.from_quat(arr / norm).as_matrix()
    if arr.shape == (3, 3):
        dev = float(np.max(np.abs(arr.T @ arr - np.eye(3))))
        if dev > ORTHONORMAL_TOL or np.linalg.det(arr) <= 0.0:
            raise ParameterError(name, f"is not a rotation matrix (|R^T R - I| = {dev:.3g}, det R = "
                                 f"{np.linalg.det(arr):.6g}; need orthonormal columns and det R = +1)", value)
        return Rotation.from_matrix(arr).as_matrix()  # the nearest exact rotation
    raise ParameterError(name, f"must be a rotation matrix (3, 3) or a quaternion [x, y, z, w] (4,), got shape "
                         f"{arr.shape}", value)


def _readonly(a: np.ndarray) -> np.ndarray:
    a = np.array(a, dtype=float)
    a.setflags(write=False)
    return a


@dataclass(frozen=True, eq=False)
class Pose:
    """A pose of a frame in the base frame.

    Parameters
    ----------
    position : array_like, shape (3,)
        Origin of the frame (m).
    rotation : array_like, shape (3, 3) or (4,), or scipy Rotation
        Its axes as columns in base coordinates, or a quaternion ``[x, y, z, w]``; stored as the
        matrix. The identity if omitted.

    Raises
    ------
    ParameterError
        A malformed position or rotation (``field`` ``"position"`` or ``"rotation"``).
    """

    position: np.ndarray
    rotation: np.ndarray = None  # type: ignore[assignment]

    def __post_init__(self) -> None:
        object.__setattr__(self, "position", _array(self.position, (3,), "position"))
        rot = np.eye(3) if self.rotation is None else _rotation(self.rotation, "rotation")
        object.__setattr__(self, "rotation", _readonly(rot))

    @classmethod
    def parse(cls, value: object, name: str = "pose") -> Pose:
        """A pose from a :class:`Pose`, a ``pinocchio.SE3``, a (4, 4) transform or ``(position, rotation)``.

        Raises
        ------
        ParameterError
            ``value`` is none of these (``field`` is ``name``).
        """
        if isinstance(value, Pose):
            return value
        if hasattr(value, "translation") and hasattr(value, "rotation"):  # pinocchio.SE3
            return cls(np.array(value.translation), np.array(value.rotation))
        if isinstance(value, tuple | list) and len(value) == 2:
            try:
                return cls(value[0], value[1])
            except ParameterError as exc:
                raise ParameterError(f"{name}.{exc.field}", exc.message, exc.value) from exc
        try:
            arr = np.array(value, dtype=float)
        except (TypeError, ValueError) as exc:
            raise ParameterError(name, "must be a Pose, a pinocchio.SE3, a (4, 4) transform or (position, "
                                 "rotation)", value) from exc
        if arr.shape == (4, 4):
            if not np.allclose(arr[3], [0.0, 0.0, 0.0, 1.0]):
                raise ParameterError(name, f"a (4, 4) transform must end with the row [0, 0, 0, 1], got {_fmt(arr[3])}",
                                     value)
            try:
                return cls(arr[:3, 3], arr[:3, :3])
            except ParameterError as exc:
                raise ParameterError(f"{name}.{exc.field}", exc.message, exc.value) from exc
        raise ParameterError(name, f"must be a Pose, a pinocchio.SE3, a (4, 4) transform or (position, rotation), "
                             f"got an array of shape {arr.shape}", value)

    @property
    def quaternion(self) -> np.ndarray:
        """The rotation as a unit quaternion ``[x, y, z, w]``, shape (4,)."""
        return Rotation.from_matrix(self.rotation).as_quat()

    @property
    def transform(self) -> np.ndarray:
        """The homogeneous transform, shape (4, 4)."""
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = self.rotation, self.position
        return T

    def __repr__(self) -> str:
        return f"Pose(position={self.position.tolist()}, quaternion={np.round(self.quaternion, 9).tolist()})"


def _optional_rotation(value: object) -> np.ndarray | None:
    return None if value is None else _readonly(_rotation(value, "rotation"))


@dataclass(frozen=True, eq=False)
class PoseLine:
    """The position moves straight to ``to``; the orientation is held or slerped to ``rotation``.

    Parameters
    ----------
    to : array_like, shape (3,)
        End position (m). The current position for a pure rotation.
    rotation : array_like (3, 3) or (4,), scipy Rotation, or None
        Orientation at the segment's end (matrix, or quaternion ``[x, y, z, w]``); ``None`` (default)
        holds the orientation the segment starts with.
    """

    to: np.ndarray
    rotation: np.ndarray | None = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "to", _array(self.to, (3,), "to"))
        object.__setattr__(self, "rotation", _optional_rotation(self.rotation))

    def __repr__(self) -> str:
        rot = "" if self.rotation is None else f", rotation={np.round(self.rotation, 9).tolist()}"
        return f"PoseLine(to={self.to.tolist()}{rot})"


@dataclass(frozen=True, eq=False)
class PoseArc:
    """The position moves on the circular arc through ``via`` to ``to``; orientation as :class:`PoseLine`.

    Parameters
    ----------
    via : array_like, shape (3,)
        A position on the arc, between its start and its end (m).
    to : array_like, shape (3,)
        End position (m).
    rotation : array_like (3, 3) or (4,), scipy Rotation, or None
        Orientation at the segment's end; ``None`` (default) holds the orientation.
    """

    via: np.ndarray
    to: np.ndarray
    rotation: np.ndarray | None = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "via", _array(self.via, (3,), "via"))
        object.__setattr__(self, "to", _array(self.to, (3,), "to"))
        object.__setattr__(self, "rotation", _optional_rotation(self.rotation))

    def __repr__(self) -> str:
        rot = "" if self.rotation is None else f", rotation={np.round(self.rotation, 9).tolist()}"
        return f"PoseArc(via={self.via.tolist()}, to={self.to.tolist()}{rot})"


PoseSegment = PoseLine | PoseArc


class PoseSegmentGeometry:
    """A resolved pose segment: position ``p(sigma)`` and rotation ``R(sigma)`` for ``sigma`` in ``[0, length]``.

    Attributes
    ----------
    index : int
        0-based index of the segment in its path.
    kind : {"line", "arc", "rotation"}
        A line or an arc of the position (the orientation held or slerped), or a pure rotation.
    start, end : Pose
        Poses at ``sigma = 0`` and ``sigma = length``.
    length : float
        Length of the path parameter (m): the position's arc length, or ``rotation_radius * angle``
        for a pure rotation.
    position_length : float
        Arc length of the position (m); 0 for a pure rotation.
    angle : float
        Angle the orientation turns by (rad), in ``[0, pi]``.
    omega : numpy.ndarray, shape (3,)
        Angular velocity of the frame per unit path speed (rad/m, base frame), constant on the segment.
    radius : float
        Radius of an arc (m); ``inf`` otherwise.
    centre, normal : numpy.ndarray or None, shape (3,)
        Centre and unit normal of an arc; ``None`` otherwise.
    """

    def __init__(self, index: int, start: Pose, segment: PoseSegment, rotation_radius: float = ROTATION_RADIUS
                 ) -> None:
        self.index = index
        self.start = start
        p0 = start.position
        p1 = segment.to
        R0 = start.rotation
        R1 = R0 if segment.rotation is None else segment.rotation
        self.end = Pose(p1, R1)
        rotvec = Rotation.from_matrix(R1 @ R0.T).as_rotvec()
        angle = float(np.linalg.norm(rotvec))
        if angle < MIN_ANGLE:
            rotvec, angle = np.zeros(3), 0.0
        self.angle = angle
        self._position: SegmentGeometry | None = None
        if isinstance(segment, PoseLine):
            with np.errstate(over="ignore"):
                dist = float(np.linalg.norm(p1 - p0))
            if dist < MIN_LENGTH:
                if angle == 0.0:
                    raise PathError(index, f"pose line of (near) zero length {dist:.3g} m from {_fmt(p0)} to "
                                    f"{_fmt(p1)} that does not turn either: a segment must move the position by at "
                                    f"least {MIN_LENGTH:g} m or turn by at least {MIN_ANGLE:g} rad",
                                    reason="zero length", target=self.end.transform)
                self.kind = "rotation"
            else:
                self.kind = "line"
                self._position = SegmentGeometry(index, np.r_[p0, 0.0, 0.0], Line(np.r_[p1, 0.0, 0.0]))
        else:
            self.kind = "arc"
            self._position = SegmentGeometry(index, np.r_[p0, 0.0, 0.0], Arc(segment.via, np.r_[p1, 0.0, 0.0]))
        if self._position is None:
            self.position_length = 0.0
            self.length = float(rotation_radius) * angle
            self.radius, self.centre, self.normal = math.inf, None, None
        else:
            geo = self._position
            self.position_length = self.length = geo.length
            self.radius, self.centre, self.normal = geo.radius, geo.centre, geo.normal
        self.omega = _readonly(rotvec / self.length)
        self._R0 = Rotation.from_matrix(R0)

    def evaluate(self, sigma: object) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Position and its derivatives with respect to the path parameter.

        Parameters
        ----------
        sigma : array_like, shape (...)
            Path parameter (m from the segment start).

        Returns
        -------
        p, p1, p2, p3 : numpy.ndarray, shape (..., 3)
            Position (m) and ``dp/dsigma``, ``d2p/dsigma2`` (1/m), ``d3p/dsigma3`` (1/m^2); all
            derivatives are zero on a pure rotation.
        """
        sig = np.asarray(sigma, dtype=float)
        if self._position is None:
            p = np.broadcast_to(self.start.position, sig.shape + (3,)).copy()
            z = np.zeros(sig.shape + (3,))
            return p, z, z.copy(), z.copy()
        return tuple(a[..., :3] for a in self._position.evaluate(sig))  # type: ignore[return-value]

    def rotation(self, sigma: object) -> np.ndarray:
        """Rotation ``R(sigma) = exp(sigma [omega]) R0`` (slerp), shape (..., 3, 3)."""
        sig = np.asarray(sigma, dtype=float)
        flat = sig.reshape(-1)
        R = (Rotation.from_rotvec(flat[:, None] * self.omega) * self._R0).as_matrix()
        return R.reshape(sig.shape + (3, 3))

    def pose(self, sigma: float) -> Pose:
        """The pose at one value of the path parameter."""
        p, *_ = self.evaluate(sigma)
        return Pose(p, self.rotation(sigma))

    def distance(self, points: object) -> np.ndarray:
        """Distance of positions (..., 3) from the segment's position curve (m); from the point of a pure rotation."""
        p = np.asarray(points, dtype=float)
        if self._position is None:
            return np.linalg.norm(p - self.start.position, axis=-1)
        return self._position.distance(p)

    def __repr__(self) -> str:
        return (f"PoseSegmentGeometry({self.index}, {self.kind}, length={self.length:.6g} m, "
                f"angle={self.angle:.6g} rad)")


def _is_pose(value: object) -> bool:
    if isinstance(value, Pose) or (hasattr(value, "translation") and hasattr(value, "rotation")):
        return True
    if isinstance(value, tuple | list) and len(value) == 2 and not all(np.isscalar(v) for v in value):
        return True
    return np.ndim(value) == 2 if not isinstance(value, str) else False


class PosePath:
    """A sequence of pose lines and arcs of one frame of an arm.

    Parameters
    ----------
    start : Pose, pinocchio.SE3, (4, 4) transform, (position, rotation), or joint vector (nq,)
        The start pose; or the arm's joint positions there, whose forward kinematics (by ``model``)
        gives the start pose and which the joint reference then starts from.
    segments : sequence of PoseLine or PoseArc
        At least one segment; each starts where the previous one ends.
    frame : str
        The model's frame whose pose the path prescribes (e.g. ``"tool0"`` of a UR5).
    model : RobotModel, optional
        Needed when ``start`` is a joint vector (its frame must exist in the model).
    rotation_radius : float
        Radius (m, > 0) that turns the angle of a pure-rotation segment into its path length
        (see the module).

    Raises
    ------
    ParameterError
        Malformed inputs (``field`` names them); a joint start without ``model``.
    ModelError
        ``frame`` is not a frame of ``model``.
    PathError
        A degenerate segment (no motion, coincident or collinear arc points); ``segment`` is its index.

    Attributes
    ----------
    start : Pose
    q_start : numpy.ndarray or None, shape (nq,)
        The joint start, when ``start`` was one.
    segments : tuple of PoseLine or PoseArc
    frame : str
    rotation_radius : float
    geometry : tuple of PoseSegmentGeometry
    """

    def __init__(self, start: object, segments: Sequence[PoseSegment], frame: str, *, model: object = None,
                 rotation_radius: float = ROTATION_RADIUS) -> None:
        if not isinstance(frame, str) or not frame:
            raise ParameterError("frame", f"must be the name of a frame of the arm, got {frame!r}", frame)
        radius = _array(rotation_radius, (), "rotation_radius")
        if radius <= 0.0:
            raise ParameterError("rotation_radius", f"must be > 0 m, got {float(radius)}", rotation_radius)
        if isinstance(segments, PoseLine | PoseArc) or not isinstance(segments, Sequence) or isinstance(segments, str):
            raise ParameterError("segments", "must be a sequence of PoseLine and PoseArc", segments)
        if len(segments) == 0:
            raise ParameterError("segments", "a path needs at least one segment", segments)
        for i, seg in enumerate(segments):
            if not isinstance(seg, PoseLine | PoseArc):
                raise ParameterError(f"segments[{i}]", f"must be a PoseLine or a PoseArc, got {type(seg).__name__}",
                                     seg)
        self.frame = frame
        self.rotation_radius = float(radius)
        self.q_start: np.ndarray | None = None
        if model is not None:
            model._frame(frame)  # ModelError listing the frames
        if _is_pose(start):
            self.start = Pose.parse(start, "start")
        else:
            if model is None:
                raise ParameterError("model", "a path whose start is a joint vector needs the model, to compute "
                                     "the start pose by forward kinematics", start)
            q0 = _readonly(model._vector(start, "start"))
            self.q_start = q0
            p, R = model.frame_placement(q0, frame)
            self.start = Pose(p, R)
        self.segments: tuple[PoseSegment, ...] = tuple(segments)
        geometry = []
        here = self.start
        for i, seg in enumerate(self.segments):
            geo = PoseSegmentGeometry(i, here, seg, self.rotation_radius)
            geometry.append(geo)
            here = geo.end
        self.geometry: tuple[PoseSegmentGeometry, ...] = tuple(geometry)

    @property
    def lengths(self) -> np.ndarray:
        """Path-parameter lengths of the segments (m), shape (n_segments,)."""
        return np.array([g.length for g in self.geometry])

    @property
    def length(self) -> float:
        """Total path-parameter length (m)."""
        return float(self.lengths.sum())

    @property
    def end_pose(self) -> Pose:
        """The pose at the end of the last segment."""
        return self.geometry[-1].end

    @property
    def end(self) -> np.ndarray:
        """End position (3,) of the last segment (m)."""
        return self.geometry[-1].end.position

    def distance(self, points: object) -> np.ndarray:
        """Distance of positions (..., 3) from the path's position curve (m): the nearest segment's.

        Raises
        ------
        ParameterError
            ``points`` not of shape (..., 3).
        """
        p = np.asarray(points, dtype=float)
        if p.shape[-1:] != (3,):
            raise ParameterError("points", f"must have shape (..., 3), got {p.shape}", points)
        return np.min([geo.distance(p) for geo in self.geometry], axis=0)

    def __len__(self) -> int:
        return len(self.segments)

    def __repr__(self) -> str:
        segs = ", ".join(repr(s) for s in self.segments)
        return f"PosePath(start={self.start!r}, segments=[{segs}], frame={self.frame!r})"


class JointSegmentGeometry:
    """A straight joint-space segment ``q(sigma) = q_a + sigma u`` for ``sigma`` in ``[0, length]``.

    Attributes
    ----------
    index : int
        0-based index of the segment.
    start, end : numpy.ndarray, shape (nq,)
        The waypoints it joins.
    length : float
        ``|end - start|`` (rad, or m for prismatic joints).
    direction : numpy.ndarray, shape (nq,)
        ``u = (end - start) / length``.
    """

    kind = "joint"

    def __init__(self, index: int, start: np.ndarray, end: np.ndarray) -> None:
        self.index = index
        self.start, self.end = _readonly(start), _readonly(end)
        with np.errstate(over="ignore"):
            length = float(np.linalg.norm(self.end - self.start))
        if not math.isfinite(length):
            raise PathError(index, f"from waypoint {_fmt(self.start)} to {_fmt(self.end)}: its length overflows "
                            "floating point", reason="outside reach")
        if length < MIN_LENGTH:
            raise PathError(index, f"waypoints {index} and {index + 1} coincide ({_fmt(self.start)}, "
                            f"{length:.3g} apart): a segment must move the joints by at least {MIN_LENGTH:g}",
                            reason="zero length")
        self.length = length
        self.direction = _readonly((self.end - self.start) / length)

    def evaluate(self, sigma: object) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``q(sigma)``, ``dq/dsigma`` and ``d2q/dsigma2`` (zero), shape (..., nq)."""
        sig = np.asarray(sigma, dtype=float)[..., None]
        q = self.start + sig * self.direction
        q1 = np.broadcast_to(self.direction, q.shape).copy()
        return q, q1, np.zeros_like(q)

    def __repr__(self) -> str:
        return f"JointSegmentGeometry({self.index}, length={self.length:.6g})"


class JointPath:
    """Straight lines in joint space between waypoints, at rest at every waypoint.

    Parameters
    ----------
    waypoints : array_like, shape (m, nq)
        ``m >= 2`` joint vectors (rad, or m for prismatic joints); the first is the start.
    frame : str, optional
        The frame whose pose the reference reports (``y``, ``rotation``); by default the model's
        last frame (the tip of a serial chain, e.g. ``"tool0"`` of a UR5).

    Raises
    ------
    ParameterError
        Malformed waypoints or frame.
    PathError
        Two consecutive waypoints that coincide (``segment`` is the index of the segment between them).

    Attributes
    ----------
    waypoints : numpy.ndarray, shape (m, nq)
    frame : str or None
    geometry : tuple of JointSegmentGeometry
    """

    def __init__(self, waypoints: object, frame: str | None = None) -> None:
        try:
            wp = np.array(waypoints, dtype=float)
        except (TypeError, ValueError) as exc:
            raise ParameterError("waypoints", "must be numeric with shape (m, nq)", waypoints) from exc
        if wp.ndim != 2 or wp.shape[0] < 2 or wp.shape[1] < 1:
            raise ParameterError("waypoints", f"must have shape (m, nq) with m >= 2 waypoints, got {wp.shape}",
                                 waypoints)
        if not np.all(np.isfinite(wp)):
            raise ParameterError("waypoints", "must be finite (no NaN or inf)", waypoints)
        if frame is not None and (not isinstance(frame, str) or not frame):
            raise ParameterError("frame", f"must be the name of a frame of the arm or None, got {frame!r}", frame)
        wp.setflags(write=False)
        self.waypoints = wp
        self.frame = frame
        self.geometry: tuple[JointSegmentGeometry, ...] = tuple(
            JointSegmentGeometry(i, wp[i], wp[i + 1]) for i in range(len(wp) - 1))

    @property
    def nq(self) -> int:
        """Number of joints of the waypoints."""
        return int(self.waypoints.shape[1])

    @property
    def q_start(self) -> np.ndarray:
        """The first waypoint."""
        return self.waypoints[0]

    @property
    def lengths(self) -> np.ndarray:
        """Joint-space lengths of the segments, shape (m - 1,)."""
        return np.array([g.length for g in self.geometry])

    @property
    def length(self) -> float:
        """Total joint-space length."""
        return float(self.lengths.sum())

    def __len__(self) -> int:
        return len(self.geometry)

    def __repr__(self) -> str:
        return f"JointPath(waypoints={self.waypoints.tolist()}, frame={self.frame!r})"
