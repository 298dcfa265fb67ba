"""Reference paths in operation space: lines and arcs at an operating point.

A path is a sequence of line and arc segments in operation space
``y = [x, y, z, b_y, c_x]`` (m, m, m, rad, rad) at a chosen operating point (F, T, P, U
or V; U and V with the gripper stroke ``s``). It starts at ``start`` and every segment
goes from the end of the previous one to its own ``to``:

* :class:`Line` goes straight to ``to``.
* :class:`Arc` is the circular arc, in 3-D, from the current position through ``via`` to
  ``to``; centre and radius follow from the three points.

The *path parameter* ``sigma`` of a segment is the arc length of its position (m), from
0 at the segment start to the segment length ``L``. The orientation ``(b_y, c_x)`` varies
linearly with ``sigma`` along each segment (the raw values are interpolated, no angle
wrapping). A segment therefore has to move its position: a segment of (near) zero length
(a pure re-orientation) is rejected, as are arcs whose three points are coincident or
collinear; both raise :class:`mpcarm.PathError` naming the segment when the
:class:`Path` is built.

Each resolved segment is a :class:`SegmentGeometry` whose :meth:`~SegmentGeometry.evaluate`
returns ``g(sigma)`` and its first three derivatives with respect to ``sigma``; the time
law (:mod:`mpcarm.references.timing`) turns them into ``y(t)`` and its time derivatives
by the chain rule.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from mpcarm.exceptions import ParameterError, PathError

PATH_POINTS = ("F", "T", "P", "U", "V")
"""Operating points a path may refer to."""

MIN_LENGTH = 1e-6
"""Shortest admissible segment, and the smallest distance between the points of an arc (m)."""

MIN_SINE = 1e-6
"""Three arc points whose angle at the start has a sine below this are collinear."""


def _fmt(v: np.ndarray) -> str:
    """A vector in messages: ``[a, b, ...]`` with 6 significant digits."""
    return "[" + ", ".join(f"{x:.6g}" for x in np.ravel(v)) + "]"


def _array(value: object, shape: tuple[int, ...], name: str) -> np.ndarray:
    """Return a read-only finite float array of the given shape, else raise ParameterError."""
    try:
        arr = np.array(value, dtype=float)
    except (TypeError, ValueError) as exc:
        raise ParameterError(name, f"must be numeric with shape {shape}", value) from exc
    if arr.shape != shape:
        raise ParameterError(name, f"must have shape {shape}, got {arr.shape}", value)
    if not np.all(np.isfinite(arr)):
        raise ParameterError(name, "must be finite (no NaN or inf)", value)
    arr.setflags(write=False)
    return arr


@dataclass(frozen=True, eq=False)
class Line:
    """A straight segment to ``to``.

    Parameters
    ----------
    to : array_like, shape (5,)
        End pose ``[x, y, z, b_y, c_x]`` (m, m, m, rad, rad).
    """

    to: np.ndarray

    def __post_init__(self) -> None:
        object.__setattr__(self, "to", _array(self.to, (5,), "to"))

    def __repr__(self) -> str:
        return f"Line(to={self.to.tolist()})"


@dataclass(frozen=True, eq=False)
class Arc:
    """A circular arc from the current position through ``via`` to ``to``.

    Parameters
    ----------
    via : array_like, shape (3,)
        A position on the arc, between its start and its end (m).
    to : array_like, shape (5,)
        End pose ``[x, y, z, b_y, c_x]`` (m, m, m, rad, rad).
    """

    via: np.ndarray
    to: np.ndarray

    def __post_init__(self) -> None:
        object.__setattr__(self, "via", _array(self.via, (3,), "via"))
        object.__setattr__(self, "to", _array(self.to, (5,), "to"))

    def __repr__(self) -> str:
        return f"Arc(via={self.via.tolist()}, to={self.to.tolist()})"


Segment = Line | Arc


class SegmentGeometry:
    """A resolved segment: ``g(sigma)`` for ``sigma`` in ``[0, length]``.

    Attributes
    ----------
    index : int
        0-based index of the segment in its path.
    kind : {"line", "arc"}
        Segment type.
    start, end : numpy.ndarray, shape (5,)
        Poses at ``sigma = 0`` and ``sigma = length`` (m, m, m, rad, rad).
    length : float
        Arc length of the position (m).
    radius : float
        Radius of an arc (m); ``inf`` for a line.
    centre : numpy.ndarray or None, shape (3,)
        Centre of an arc (m); ``None`` for a line.
    normal : numpy.ndarray or None, shape (3,)
        Unit normal of the plane of an arc; the arc turns positively about it.
    angle : float
        Angle swept by an arc (rad), in (0, 2 pi); 0 for a line.
    """

    def __init__(self, index: int, start: np.ndarray, segment: Segment) -> None:
        self.index = index
        self.start = np.array(start, dtype=float)
        self.end = np.array(segment.to, dtype=float)
        p0, p1 = self.start[:3], self.end[:3]
        self.radius = float("inf")
        self.centre: np.ndarray | None = None
        self.normal: np.ndarray | None = None
        self.angle = 0.0
        if isinstance(segment, Line):
            self.kind = "line"
            with np.errstate(over="ignore"):
                length = float(np.linalg.norm(p1 - p0))
            if not np.isfinite(length):
                raise PathError(
                    index,
                    f"line from {p0.tolist()} to {p1.tolist()}: its length overflows floating point",
                    reason="outside reach",
                    target=self.end,
                )
            if length < MIN_LENGTH:
                raise PathError(
                    index,
                    f"line of (near) zero length {length:.3g} m from {p0.tolist()} to "
                    f"{p1.tolist()}: a segment must move the position by at least "
                    f"{MIN_LENGTH:g} m (pure re-orientation is not supported)",
                    reason="zero length",
                    target=self.end,
                )
            self._tangent = (p1 - p0) / length
        else:
            self.kind = "arc"
            length = self._resolve_arc(p0, np.asarray(segment.via, dtype=float), p1)
        self.length = length
        self._orient_rate = (self.end[3:] - self.start[3:]) / length
        for arr in (self.start, self.end):
            arr.setflags(write=False)

    def _resolve_arc(self, p0: np.ndarray, pv: np.ndarray, p1: np.ndarray) -> float:
        with np.errstate(over="ignore", invalid="ignore", divide="ignore"):  # huge or collinear: checked below
            a, b = pv - p0, p1 - p0
            dists = (np.linalg.norm(a), np.linalg.norm(p1 - pv), np.linalg.norm(b))
            axb = np.cross(a, b)
            nrm = float(np.linalg.norm(axb))
            # Circumcentre of the triangle p0, pv, p1.
            centre = p0 + np.cross(a @ a * b - b @ b * a, axb) / (2.0 * nrm**2)
        if min(dists) < MIN_LENGTH:
            raise PathError(
                self.index,
                f"degenerate arc: start {p0.tolist()}, via {pv.tolist()} and end {p1.tolist()} "
                f"are coincident (closest pair {min(dists):.3g} m apart, need {MIN_LENGTH:g} m)",
                reason="degenerate arc",
                target=self.end,
            )
        def overflow() -> PathError:
            return PathError(
                self.index,
                f"arc through start {p0.tolist()}, via {pv.tolist()} and end {p1.tolist()}: its circle "
                "cannot be computed in floating point (coordinates too large)",
                reason="degenerate arc",
                target=self.end,
            )

        if not (np.all(np.isfinite(dists)) and np.isfinite(nrm)):
            raise overflow()
        if nrm < MIN_SINE * dists[0] * dists[2]:
            raise PathError(
                self.index,
                f"degenerate arc: start {p0.tolist()}, via {pv.tolist()} and end {p1.tolist()} "
                "are collinear, so they define no circle",
                reason="degenerate arc",
                target=self.end,
            )
        if not np.all(np.isfinite(centre)):
            raise overflow()
        radius = float(np.linalg.norm(p0 - centre))
        normal = axb / nrm  # p0 -> pv -> p1 turns positively about the triangle normal
        u = (p0 - centre) / radius
        w = np.cross(normal, u)
        r1 = p1 - centre
        angle = float(np.mod(np.arctan2(r1 @ w, r1 @ u), 2.0 * np.pi))
        self.centre, self.radius, self.normal, self.angle = centre, radius, normal, angle
        self._u, self._w = u, w
        for arr in (self.centre, self.normal):
            arr.setflags(write=False)
        return radius * angle

    def evaluate(self, sigma: object) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Pose and its derivatives with respect to the path parameter.

        Parameters
        ----------
        sigma : array_like, shape (...)
            Path parameter (m from the segment start); values outside ``[0, length]``
            extrapolate the line or the circle.

        Returns
        -------
        g : numpy.ndarray, shape (..., 5)
            Pose ``[x, y, z, b_y, c_x]`` (m, m, m, rad, rad).
        g1, g2, g3 : numpy.ndarray, shape (..., 5)
            ``dg/dsigma`` (1, rad/m), ``d2g/dsigma2`` (1/m, rad/m^2) and
            ``d3g/dsigma3`` (1/m^2, rad/m^3). The position part of ``g1`` is the unit
            tangent; on an arc the position part of ``g2`` is the curvature vector
            (towards the centre, of length 1/R).
        """
        sig = np.asarray(sigma, dtype=float)
        shape = sig.shape + (5,)
        g, g1 = np.empty(shape), np.empty(shape)
        g2, g3 = np.zeros(shape), np.zeros(shape)
        s_ = sig[..., None]
        g[..., 3:] = self.start[3:] + self._orient_rate * s_
        g1[..., 3:] = self._orient_rate
        if self.kind == "line":
            g[..., :3] = self.start[:3] + self._tangent * s_
            g1[..., :3] = self._tangent
        else:
            assert self.centre is not None
            r = self.radius
            phi = s_ / r
            cp, sp = np.cos(phi), np.sin(phi)
            radial = cp * self._u + sp * self._w  # unit vector centre -> point
            tangent = -sp * self._u + cp * self._w
            g[..., :3] = self.centre + r * radial
            g1[..., :3] = tangent
            g2[..., :3] = -radial / r
            g3[..., :3] = -tangent / r**2
        return g, g1, g2, g3

    def distance(self, points: object) -> np.ndarray:
        """Distance of positions from this segment's position curve (m), in closed form.

        Parameters
        ----------
        points : array_like, shape (..., 3)
            Positions (m).

        Returns
        -------
        numpy.ndarray, shape (...)
            Distance to the nearest point of the segment (the line piece between its ends,
            or the arc between its ends; never the rest of the line or circle).
        """
        p = np.asarray(points, dtype=float)
        p0 = self.start[:3]
        if self.kind == "line":
            d = p - p0
            along = np.clip(d @ self._tangent, 0.0, self.length)
            return np.linalg.norm(d - along[..., None] * self._tangent, axis=-1)
        assert self.centre is not None and self.normal is not None
        r = p - self.centre
        h = r @ self.normal  # height above the arc's plane
        cu, cw = r @ self._u, r @ self._w
        rho = np.hypot(cu, cw)  # distance from the axis
        phi = np.mod(np.arctan2(cw, cu), 2.0 * np.pi)  # angle from the start, as the arc turns
        on_arc = np.hypot(h, rho - self.radius)
        d_start = np.linalg.norm(p - p0, axis=-1)
        d_end = np.linalg.norm(p - self.end[:3], axis=-1)
        return np.where(phi <= self.angle, on_arc, np.minimum(d_start, d_end))

    def __repr__(self) -> str:
        extra = ""
        if self.kind == "arc":
            extra = f", radius={self.radius:.6g} m, angle={self.angle:.6g} rad"
        return f"SegmentGeometry({self.index}, {self.kind}, length={self.length:.6g} m{extra})"


class Path:
    """A sequence of line and arc segments in operation space at one operating point.

    Parameters
    ----------
    start : array_like, shape (5,)
        Start pose ``[x, y, z, b_y, c_x]`` (m, m, m, rad, rad).
    segments : sequence of Line or Arc
        At least one segment; each starts where the previous one ends.
    point : {"F", "T", "P", "U", "V"}
        Operating point the poses refer to.
    s : float
        Gripper stroke (m, >= 0), used by U and V.

    Raises
    ------
    ParameterError
        Malformed inputs (shapes, non-finite values, unknown point, no segments).
    PathError
        A degenerate segment (zero length, coincident or collinear arc points); its
        ``segment`` attribute is the 0-based index. Reachability is checked later, by
        :func:`mpcarm.references.check_path` (called by ``make_reference``).

    Attributes
    ----------
    start : numpy.ndarray, shape (5,)
    segments : tuple of Line or Arc
    point : str
    s : float
    geometry : tuple of SegmentGeometry
        The resolved segments, one per entry of ``segments``.
    """

    def __init__(
        self,
        start: object,
        segments: Sequence[Segment],
        point: str = "T",
        s: float = 0.0,
    ) -> None:
        if not isinstance(point, str) or point.upper() not in PATH_POINTS:
            raise ParameterError("point", f"must be one of {PATH_POINTS}, got {point!r}", point)
        try:
            stroke = float(s)
        except (TypeError, ValueError) as exc:
            raise ParameterError("s", f"gripper stroke must be a number (m), got {s!r}", s) from exc
        if not np.isfinite(stroke) or stroke < 0.0:
            raise ParameterError("s", f"gripper stroke must be finite and >= 0 m, got {s!r}", s)
        if isinstance(segments, Line | Arc) or not isinstance(segments, Sequence):
            raise ParameterError("segments", "must be a sequence of Line and Arc", segments)
        if len(segments) == 0:
            raise ParameterError("segments", "a path needs at least one segment", segments)
        for i, seg in enumerate(segments):
            if not isinstance(seg, Line | Arc):
                raise ParameterError(
                    f"segments[{i}]", f"must be a Line or an Arc, got {type(seg).__name__}", seg
                )
        self.start = _array(start, (5,), "start")
        self.segments: tuple[Segment, ...] = tuple(segments)
        self.point = point.upper()
        self.s = stroke
        geometry = []
        here = self.start
        for i, seg in enumerate(self.segments):
            geo = SegmentGeometry(i, here, seg)
            geometry.append(geo)
            here = geo.end
        self.geometry: tuple[SegmentGeometry, ...] = tuple(geometry)

    @property
    def lengths(self) -> np.ndarray:
        """Segment lengths (m), shape (n_segments,)."""
        return np.array([g.length for g in self.geometry])

    @property
    def length(self) -> float:
        """Total length of the path (m)."""
        return float(self.lengths.sum())

    def distance(self, points: object) -> np.ndarray:
        """Distance of positions from the geometric path (m): the nearest segment's, in closed form.

        The path-deviation metric of the closed loop (``path_deviation_max_mm`` and
        ``path_deviation_rms_mm`` of :meth:`mpcarm.simulation.SimulationResult.summary`):
        how far the operating point strays from the lines and arcs, whatever its timing.

        Parameters
        ----------
        points : array_like, shape (..., 3)
            Positions of the operating point (m).

        Returns
        -------
        numpy.ndarray, shape (...)
        """
        p = np.asarray(points, dtype=float)
        if p.shape[-1:] != (3,):
            raise ParameterError("points", f"must have shape (..., 3), got {p.shape}", points)
        return np.min([geo.distance(p) for geo in self.geometry], axis=0)

    @property
    def end(self) -> np.ndarray:
        """End pose (5,) of the last segment."""
        return self.geometry[-1].end

    def __len__(self) -> int:
        return len(self.segments)

    def __repr__(self) -> str:
        segs = ", ".join(repr(s) for s in self.segments)
        return (f"Path(start={self.start.tolist()}, segments=[{segs}], "
                f"point={self.point!r}, s={self.s})")


def paper_demo_path() -> Path:
    """Return the demonstration path at point T: a line, a half circle, a line.

    Meant for :meth:`mpcarm.Arm.default` (elbow up) with the limits of
    :func:`mpcarm.references.paper_demo_limits` (``v_max = 0.08 m/s``,
    ``a_max = 0.3 m/s^2``, ``j_max = 3 m/s^3``). Every sample is reachable inside the
    joint ranges, and the joint speeds stay below about 60 % of ``qd_max``.

    Numbers (m, m, m, rad, rad):

    * start ``[0.45, -0.15, 0.45, -0.3, 0.0]``;
    * segment 0, line 0.08 m along +y to ``[0.45, -0.07, 0.45, -0.3, 0.0]``;
    * segment 1, half circle of radius 0.04 m in the vertical plane x = 0.45 m, centre
      ``[0.45, -0.03, 0.45]``, through ``[0.45, -0.03, 0.41]`` (its lowest point) to
      ``[0.45, 0.01, 0.45, -0.3, 0.2]`` while the tool rolls 0.2 rad;
    * segment 2, line 0.08 m along +y to ``[0.45, 0.09, 0.45, -0.3, 0.0]``, rolling back.

    With those limits, ``Ts = 0.01 s`` and the default smoothing of
    :func:`mpcarm.references.make_reference` (``T_f = 0.1 s``) the motion lasts 4.98 s
    (1.47 s, 2.04 s, 1.47 s per segment: Ruckig's 1.37 s, 1.94 s, 1.37 s, each plus
    ``T_f``), plus the holds; the largest joint speed is 59 % of ``qd_max`` (joint 4).
    Without smoothing (``smoothing=0``) it lasts 4.68 s.

    Returns
    -------
    Path
    """
    return Path(
        start=[0.45, -0.15, 0.45, -0.3, 0.0],
        segments=[
            Line(to=[0.45, -0.07, 0.45, -0.3, 0.0]),
            Arc(via=[0.45, -0.03, 0.41], to=[0.45, 0.01, 0.45, -0.3, 0.2]),
            Line(to=[0.45, 0.09, 0.45, -0.3, 0.0]),
        ],
        point="T",
        s=0.0,
    )
