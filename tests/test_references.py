"""Tests of mpcarm.references: paths, Ruckig time law, joint references."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st
from scipy.integrate import quad

from mpcarm import Arm, ParameterError, PathError, UnreachableError
from mpcarm.references import (
    Arc,
    JointReference,
    Line,
    Path,
    PathLimits,
    check_path,
    default_smoothing,
    make_reference,
    paper_demo_limits,
    paper_demo_path,
    plan_segment,
)

TS = 0.01
LIMITS = PathLimits(v_max=0.08, a_max=0.3, j_max=3.0)
T_F = 0.1  # default smoothing for LIMITS at TS: min(a_max / j_max, 0.1 s)


@pytest.fixture(scope="module")
def arm() -> Arm:
    return Arm.default()


@pytest.fixture(scope="module")
def demo() -> Path:
    return paper_demo_path()


@pytest.fixture(scope="module")
def ref(arm: Arm, demo: Path) -> JointReference:
    return make_reference(arm, demo, LIMITS, Ts=TS, hold_start=0.2, hold_end=0.5)


@pytest.fixture(scope="module")
def ref_raw(arm: Arm, demo: Path) -> JointReference:
    """The demo reference without smoothing (Ruckig's profiles as they are)."""
    return make_reference(arm, demo, LIMITS, Ts=TS, hold_start=0.2, hold_end=0.5, smoothing=0)


def junction_samples(ref: JointReference) -> np.ndarray:
    """Sample indices of every segment start and end."""
    return np.unique(np.round(ref.segment_times.ravel() / ref.Ts).astype(int))


def jerk_rate_bound(path: Path, limits: PathLimits, T_f: float) -> float:
    """Chain-rule bound on each component of the Cartesian snap ``d/dt y_dddot``.

    ``y'''' = g'''' sd^4 + 6 g''' sd^2 sdd + 3 g'' sdd^2 + 4 g'' sd sddd + g' sdddd`` with
    ``|g^(n)| <= 1 / R^(n-1)`` for the position on an arc, the orientation rate for the
    angles, and ``|sdddd| <= 2 j_max / T_f``.
    """
    v, a, j = limits.v_max, limits.a_max, limits.j_max
    snap = 2.0 * j / T_f
    bound = snap
    for g in path.geometry:
        rate = float(np.max(np.abs(g.end[3:] - g.start[3:]) / g.length))
        bound = max(bound, rate * snap)
        if g.kind == "arc":
            R = g.radius
            bound = max(bound, v**4 / R**3 + 6 * v**2 * a / R**2 + 3 * a**2 / R
                        + 4 * v * j / R + snap)
    return bound


def seg_samples(ref: JointReference, i: int) -> np.ndarray:
    return np.flatnonzero(ref.segment == i)


def local_sigma(ref: JointReference, i: int) -> np.ndarray:
    offset = float(np.sum(ref.path.lengths[:i]))
    return ref.sigma[seg_samples(ref, i)] - offset


# --- limits and inputs --------------------------------------------------------------------


@pytest.mark.parametrize("field", ["v_max", "a_max", "j_max"])
@pytest.mark.parametrize("bad", [0.0, -1.0, math.nan, math.inf, "x", True])
def test_path_limits_reject_bad_values(field: str, bad: object) -> None:
    kw = {"v_max": 0.1, "a_max": 0.4, "j_max": 4.0, field: bad}
    with pytest.raises(ParameterError) as exc:
        PathLimits(**kw)
    assert exc.value.field == field


def test_path_inputs_validated() -> None:
    start = [0.45, -0.15, 0.45, -0.3, 0.0]
    with pytest.raises(ParameterError) as exc:
        Path(start=start, segments=[Line(to=[0.45, 0.0, 0.45, -0.3, 0.0])], point="E")
    assert exc.value.field == "point"
    with pytest.raises(ParameterError) as exc:
        Path(start=start[:4], segments=[Line(to=[0.45, 0.0, 0.45, -0.3, 0.0])])
    assert exc.value.field == "start"
    with pytest.raises(ParameterError) as exc:
        Path(start=start, segments=[])
    assert exc.value.field == "segments"
    with pytest.raises(ParameterError) as exc:
        Line(to=[0.45, 0.0, math.nan, -0.3, 0.0])
    assert exc.value.field == "to"
    with pytest.raises(ParameterError) as exc:
        Arc(via=[0.45, 0.0, 0.45, 0.0, 0.0], to=start)
    assert exc.value.field == "via"
    with pytest.raises(ParameterError) as exc:
        Path(start=start, segments=[Line(to=start), "line"])  # type: ignore[list-item]
    assert exc.value.field == "segments[1]"


def test_make_reference_inputs_validated(arm: Arm, demo: Path) -> None:
    for kw, field in [({"Ts": 0.0}, "Ts"), ({"Ts": math.nan}, "Ts"),
                      ({"hold_start": -0.1}, "hold_start"), ({"hold_end": math.inf}, "hold_end"),
                      ({"smoothing": -0.01}, "smoothing"), ({"smoothing": math.nan}, "smoothing"),
                      ({"smoothing": "x"}, "smoothing"), ({"smoothing": True}, "smoothing")]:
        with pytest.raises(ParameterError) as exc:
            make_reference(arm, demo, LIMITS, **kw)
        assert exc.value.field == field
    with pytest.raises(ParameterError):
        make_reference(arm, demo, (0.1, 0.4, 4.0))  # type: ignore[arg-type]


# --- geometry ----------------------------------------------------------------------------


def test_arc_geometry_in_3d() -> None:
    # A circle of radius 0.07 in a tilted plane; start, via and end at angles 0, 2.0, 4.0 rad
    # (the long way round: swept angle > pi).
    c = np.array([0.4, 0.05, 0.5])
    n = np.array([0.3, -0.4, 1.0]) / np.linalg.norm([0.3, -0.4, 1.0])
    u = np.cross(n, [1.0, 0.0, 0.0])
    u /= np.linalg.norm(u)
    w = np.cross(n, u)
    R = 0.07
    pts = [c + R * (math.cos(a) * u + math.sin(a) * w) for a in (0.0, 2.0, 4.0)]
    path = Path(start=[*pts[0], -0.2, 0.1], segments=[Arc(via=pts[1], to=[*pts[2], -0.4, 0.3])])
    geo = path.geometry[0]
    assert geo.kind == "arc"
    np.testing.assert_allclose(geo.centre, c, atol=1e-12)
    assert geo.radius == pytest.approx(R, abs=1e-12)
    assert geo.angle == pytest.approx(4.0, abs=1e-12)
    assert geo.length == pytest.approx(4.0 * R, abs=1e-12)
    np.testing.assert_allclose(geo.normal, n, atol=1e-12)
    sig = np.linspace(0.0, geo.length, 401)
    g, g1, g2, g3 = geo.evaluate(sig)
    np.testing.assert_allclose(np.linalg.norm(g[:, :3] - c, axis=1), R, atol=1e-12)
    np.testing.assert_allclose(g[:, :3] @ n, c @ n, atol=1e-12)  # stays in the plane
    np.testing.assert_allclose(g[-1], path.end, atol=1e-12)
    np.testing.assert_allclose(g[0], path.start, atol=1e-12)
    np.testing.assert_allclose(g[200, :3], pts[1], atol=1e-12)  # via at angle 2 = half way
    # orientation linear in the path parameter
    np.testing.assert_allclose(g[:, 3:], path.start[3:] + np.outer(sig / geo.length, [-0.2, 0.2]),
                               atol=1e-12)
    # derivatives against central differences of the evaluation
    h = 1e-5
    gp = geo.evaluate(sig + h)
    gm = geo.evaluate(sig - h)
    for order in range(3):
        fd = (gp[order] - gm[order]) / (2 * h)
        np.testing.assert_allclose(fd, (g1, g2, g3)[order], atol=1e-6 / R**order)
    np.testing.assert_allclose(np.linalg.norm(g1[:, :3], axis=1), 1.0, atol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(g2[:, :3], axis=1), 1.0 / R, atol=1e-9)


def test_line_geometry() -> None:
    path = Path(start=[0.4, 0.0, 0.4, 0.0, 0.0], segments=[Line(to=[0.43, 0.04, 0.4, 0.1, -0.1])])
    geo = path.geometry[0]
    assert geo.kind == "line" and geo.radius == math.inf and geo.centre is None
    assert geo.length == pytest.approx(0.05, abs=1e-15)
    g, g1, g2, g3 = geo.evaluate([0.0, 0.025, 0.05])
    np.testing.assert_allclose(g[1], [0.415, 0.02, 0.4, 0.05, -0.05], atol=1e-15)
    np.testing.assert_allclose(g1[0], [0.6, 0.8, 0.0, 2.0, -2.0], atol=1e-12)
    assert np.all(g2 == 0.0) and np.all(g3 == 0.0)


@pytest.mark.parametrize(
    ("segments", "index"),
    [
        # collinear arc as segment 1
        ([Line(to=[0.45, -0.05, 0.45, -0.3, 0.0]),
          Arc(via=[0.45, 0.0, 0.45], to=[0.45, 0.05, 0.45, -0.3, 0.0])], 1),
        # via coincides with the start
        ([Arc(via=[0.45, -0.15, 0.45], to=[0.45, 0.05, 0.45, -0.3, 0.0])], 0),
        # end coincides with the start (a full circle is not an arc)
        ([Arc(via=[0.45, -0.1, 0.40], to=[0.45, -0.15, 0.45, -0.3, 0.0])], 0),
        # zero-length line (pure re-orientation) as segment 2
        ([Line(to=[0.45, -0.05, 0.45, -0.3, 0.0]), Line(to=[0.45, 0.0, 0.45, -0.3, 0.0]),
          Line(to=[0.45, 0.0, 0.45, -0.1, 0.0])], 2),
    ],
)
def test_degenerate_segments_raise(segments: list, index: int) -> None:
    with pytest.raises(PathError) as exc:
        Path(start=[0.45, -0.15, 0.45, -0.3, 0.0], segments=segments)
    assert exc.value.segment == index
    assert f"segment {index}" in str(exc.value)


# --- Ruckig profile ----------------------------------------------------------------------


def test_plan_segment_within_limits_and_matches_ruckig() -> None:
    prof = plan_segment(0.1234, 0.08, 0.3, 3.0, TS)
    assert prof.smoothing == 0.0 and prof.duration == prof.ruckig_duration
    assert prof.n_samples * TS == pytest.approx(prof.duration, abs=1e-9)
    tau = np.linspace(0.0, prof.duration, 2001)
    s0, s1, s2, s3 = prof.evaluate(tau)
    assert s0[0] == 0.0 and s0[-1] == 0.1234 and s1[-1] == 0.0 and s2[-1] == 0.0
    assert np.all(np.diff(s0) >= -1e-15)
    assert np.max(np.abs(s1)) <= 0.08 * (1 + 1e-6)
    assert np.max(np.abs(s2)) <= 0.3 * (1 + 1e-9)
    assert np.max(np.abs(s3)) <= 3.0 * (1 + 1e-9)
    for t in tau[::50]:
        np.testing.assert_allclose(prof.evaluate(t)[:3], prof.at_time_ruckig(t), atol=1e-12)
    # jerk is the derivative of the acceleration inside the constant-jerk phases
    h = 1e-6
    mid = tau[1:-1]
    fd = (prof.evaluate(mid + h)[2] - prof.evaluate(mid - h)[2]) / (2 * h)
    inside = np.abs(prof.evaluate(mid + h)[3] - prof.evaluate(mid - h)[3]) == 0.0
    np.testing.assert_allclose(fd[inside], s3[1:-1][inside], atol=1e-6)
    for a, b in zip(prof.evaluate(tau), prof.evaluate_ruckig(tau), strict=True):
        np.testing.assert_array_equal(a, b)  # no smoothing: the Ruckig profile itself
    np.testing.assert_array_equal(prof.snap(tau), 0.0)


@pytest.mark.parametrize(
    ("length", "Ts", "smoothing"),
    [(0.1234, 0.01, 0.1), (0.08, 0.01, 0.1), (0.002, 0.01, 0.1), (0.05, 0.004, 0.033),
     (0.3, 0.01, 0.02), (0.01, 0.002, 0.25)],
)
def test_smoothed_profile_exact_and_within_limits(length: float, Ts: float, smoothing: float
                                                  ) -> None:
    v, a, j = 0.08, 0.3, 3.0
    prof = plan_segment(length, v, a, j, Ts, smoothing=smoothing)
    raw = plan_segment(length, v, a, j, Ts)
    T_f = math.ceil(smoothing / Ts - 1e-9) * Ts  # rounded up to whole samples
    assert prof.smoothing == pytest.approx(T_f, abs=1e-15)
    assert prof.ruckig_duration == raw.duration
    assert prof.duration == pytest.approx(raw.duration + T_f, abs=1e-12)
    assert prof.n_samples == raw.n_samples + round(T_f / Ts)
    assert prof.n_samples * Ts == pytest.approx(prof.duration, abs=1e-9)

    tau = np.linspace(-0.05, prof.duration + 0.05, 4001)
    s0, s1, s2, s3 = prof.evaluate(tau)
    r = raw.evaluate(tau)
    e = raw.evaluate(tau - T_f)
    # derivatives are differences of the Ruckig profile ...
    for n in range(3):
        np.testing.assert_allclose((n, s1, s2, s3)[n + 1], (r[n] - e[n]) / T_f, atol=1e-15)
    # ... and sigma is its exact moving average (adaptive quadrature between phase ends)
    breaks = list(raw._tb)
    for t in tau[::97]:
        avg = quad(lambda x: float(raw.evaluate(x)[0]), t - T_f, t, points=breaks, limit=200,
                   epsabs=1e-15, epsrel=1e-13)[0] / T_f
        assert float(prof.evaluate(t)[0]) == pytest.approx(avg, abs=1e-14)
    # each derivative is the time derivative of the previous one (central differences;
    # away from the kinks of the jerk the error is O(h^2))
    h = 1e-6
    sp, sm = prof.evaluate(tau + h), prof.evaluate(tau - h)
    for n in range(3):
        fd = (sp[n] - sm[n]) / (2 * h)
        np.testing.assert_allclose(fd, (s1, s2, s3)[n], atol=2 * j / T_f * h + 1e-8)
    snap = prof.snap(tau)
    fd = (sp[3] - sm[3]) / (2 * h)
    smooth = (prof.snap(tau + h) == snap) & (prof.snap(tau - h) == snap)
    np.testing.assert_allclose(fd[smooth], snap[smooth], atol=1e-6)
    # the same limits as Ruckig's profile, and the snap within 2 j_max / T_f
    assert np.max(np.abs(s1)) <= min(v, raw.peak_velocity) * (1 + 1e-12)
    assert np.max(np.abs(s2)) <= a * (1 + 1e-12)
    assert np.max(np.abs(s3)) <= j * (1 + 1e-12)
    assert np.max(np.abs(snap)) <= 2 * j / T_f * (1 + 1e-12)
    assert np.all(s1 >= 0.0) and np.all(np.diff(s0) >= -1e-15)
    assert np.max(np.abs(np.diff(s3))) <= 2 * j / T_f * (tau[1] - tau[0]) * (1 + 1e-9)
    # at rest, with zero acceleration and zero jerk, at both ends and outside
    out = (tau <= 0.0) | (tau >= prof.duration)
    np.testing.assert_array_equal(s0[tau <= 0.0], 0.0)
    np.testing.assert_array_equal(s0[tau >= prof.duration], length)
    for x in (s1, s2, s3, snap):
        assert np.max(np.abs(x[out])) < 1e-15
    ends = prof.evaluate([0.0, prof.duration])
    assert list(ends[0]) == [0.0, length]
    for x in ends[1:]:
        assert np.max(np.abs(x)) < 1e-15


def test_default_smoothing_rule() -> None:
    assert default_smoothing(LIMITS, TS) == pytest.approx(T_F, abs=1e-15)  # a/j = 0.1 s
    # capped at 0.1 s
    assert default_smoothing(PathLimits(0.1, 1.0, 2.0), TS) == pytest.approx(0.1, abs=1e-15)
    # a/j = 0.013 s rounded up to 2 samples
    assert default_smoothing(PathLimits(0.1, 0.13, 10.0), TS) == pytest.approx(0.02, abs=1e-15)
    # at least 2 samples
    assert default_smoothing(PathLimits(0.1, 0.1, 100.0), TS) == pytest.approx(0.02, abs=1e-15)
    # 0.1 s is 33.3 samples of 3 ms: 34 samples
    assert default_smoothing(LIMITS, 0.003) == pytest.approx(0.102, abs=1e-15)
    with pytest.raises(ParameterError):
        default_smoothing(LIMITS, 0.0)


# --- demo reference: timing --------------------------------------------------------------


def test_reference_shapes_and_holds(ref: JointReference, demo: Path) -> None:
    K = len(ref)
    assert ref.Ts == TS and ref.point == "T" and ref.s == 0.0
    for name in ("y", "yd", "ydd", "yddd", "q", "qd", "qdd"):
        assert getattr(ref, name).shape == (K, 5)
        assert not getattr(ref, name).flags.writeable
    assert ref.t.shape == (K,) and ref.segment.shape == (K,)
    np.testing.assert_allclose(ref.t, np.arange(K) * TS, atol=1e-12)
    n0 = round(0.2 / TS)
    n1 = round(0.5 / TS)
    assert np.all(ref.segment[:n0] == -1) and ref.segment[n0] == 0
    assert np.all(ref.segment[-n1:] == -1) and ref.segment[-n1 - 1] == len(demo) - 1
    np.testing.assert_array_equal(ref.y[: n0 + 1], np.tile(demo.start, (n0 + 1, 1)))
    np.testing.assert_allclose(ref.y[-n1 - 1:], np.tile(demo.end, (n1 + 1, 1)), atol=1e-15)
    for name in ("yd", "ydd", "qd", "qdd"):
        assert np.all(getattr(ref, name)[: n0 + 1] == 0.0)
        assert np.max(np.abs(getattr(ref, name)[-n1 - 1:])) < 1e-12
    assert ref.segment_times[0, 0] == pytest.approx(0.2)
    assert ref.duration == pytest.approx(ref.segment_times[-1, 1] + 0.5)
    np.testing.assert_array_equal(ref.x0, np.concatenate([ref.q[0], ref.qd[0]]))
    assert ref.x0.shape == (10,)


def test_reference_profile_within_limits(ref: JointReference, demo: Path) -> None:
    assert np.max(np.abs(ref.sigmad)) <= LIMITS.v_max * (1 + 1e-6)
    assert np.max(np.abs(ref.sigmadd)) <= LIMITS.a_max * (1 + 1e-9)
    assert np.max(np.abs(ref.sigmaddd)) <= LIMITS.j_max * (1 + 1e-9)
    assert np.all(np.diff(ref.sigma) >= -1e-15)
    # Cartesian speed of the point equals the path speed
    np.testing.assert_allclose(np.linalg.norm(ref.yd[:, :3], axis=1), ref.sigmad, atol=1e-12)
    for i, geo in enumerate(demo.geometry):
        k = seg_samples(ref, i)
        if geo.kind == "arc":
            assert np.max(ref.sigmad[k] ** 2 / geo.radius) <= LIMITS.a_max * (1 + 1e-9)
            assert ref.segment_v_max[i] <= math.sqrt(LIMITS.a_max * geo.radius) + 1e-15
            # tangential + normal components of the position acceleration
            an = np.linalg.norm(ref.ydd[k, :3], axis=1)
            np.testing.assert_allclose(
                an, np.hypot(ref.sigmadd[k], ref.sigmad[k] ** 2 / geo.radius), atol=1e-12)
        # rest at every junction
        k0, k1 = (np.round(ref.segment_times[i] / TS)).astype(int)
        for kk in (k0, k1):
            assert abs(ref.sigmad[kk]) < 1e-12 and abs(ref.sigmadd[kk]) < 1e-12
            assert np.max(np.abs(ref.yd[kk])) < 1e-12 and np.max(np.abs(ref.ydd[kk])) < 1e-12


def test_reference_traces_the_path(ref: JointReference, demo: Path) -> None:
    for i, geo in enumerate(demo.geometry):
        k = seg_samples(ref, i)
        p = ref.y[k, :3]
        sig = local_sigma(ref, i)
        assert sig.min() >= 0.0 and sig.max() <= geo.length
        if geo.kind == "line":
            d = geo.end[:3] - geo.start[:3]
            d /= np.linalg.norm(d)
            rel = p - geo.start[:3]
            off = rel - np.outer(rel @ d, d)
            assert np.max(np.linalg.norm(off, axis=1)) < 1e-12
        else:
            np.testing.assert_allclose(np.linalg.norm(p - geo.centre, axis=1), geo.radius,
                                       atol=1e-9)
            np.testing.assert_allclose((p - geo.centre) @ geo.normal, 0.0, atol=1e-12)
        # orientation linear in the path parameter
        frac = sig / geo.length
        np.testing.assert_allclose(
            ref.y[k, 3:], geo.start[3:] + np.outer(frac, geo.end[3:] - geo.start[3:]), atol=1e-12)
        # segment ends are hit exactly at the junction samples
        k0, k1 = (np.round(ref.segment_times[i] / TS)).astype(int)
        np.testing.assert_allclose(ref.y[k0], geo.start, atol=1e-12)
        np.testing.assert_allclose(ref.y[k1], geo.end, atol=1e-12)


def test_cartesian_velocity_and_acceleration_continuous(ref: JointReference, demo: Path) -> None:
    R = min(g.radius for g in demo.geometry)
    v, a, j = LIMITS.v_max, LIMITS.a_max, LIMITS.j_max
    rate = max(float(np.max(np.abs(g.end[3:] - g.start[3:]) / g.length)) for g in demo.geometry)
    # bounds on |y_ddot| and |y_dddot| per component from the chain rule
    a_bound = max(a + v**2 / R, rate * a)
    j_bound = max(j + 3 * v * a / R + v**3 / R**2, rate * j)
    assert np.max(np.abs(ref.ydd)) <= a_bound * (1 + 1e-9)
    assert np.max(np.abs(ref.yddd)) <= j_bound * (1 + 1e-9)
    assert np.max(np.abs(np.diff(ref.yd, axis=0))) <= a_bound * TS * (1 + 1e-9)
    assert np.max(np.abs(np.diff(ref.ydd, axis=0))) <= j_bound * TS * (1 + 1e-9)
    # ... and the sampled acceleration is far from jumping by a_max anywhere
    assert np.max(np.abs(np.diff(ref.ydd[:, :3], axis=0))) < 0.25 * LIMITS.a_max


def test_derivatives_consistent_with_finite_differences(ref: JointReference) -> None:
    def cdiff(x: np.ndarray) -> np.ndarray:
        return (x[2:] - x[:-2]) / (2 * TS)

    j_bound = float(np.max(np.abs(ref.yddd)))
    # O(Ts^2) for smooth y_dot; the profile is C^2 so the error is <= j Ts^2 / 6
    err_v = np.max(np.abs(cdiff(ref.y) - ref.yd[1:-1]))
    assert err_v <= j_bound * TS**2 / 6 * 1.01 + 1e-12
    assert err_v <= 0.05 * LIMITS.a_max * TS
    # y_ddot is C^1 (the smoothed jerk is continuous): O(Ts^2), at most snap * Ts^2 / 6
    snap = jerk_rate_bound(ref.path, LIMITS, ref.smoothing)
    err_a = np.max(np.abs(cdiff(ref.yd) - ref.ydd[1:-1]))
    assert err_a <= snap * TS**2 / 6
    assert err_a <= 0.05 * j_bound * TS  # without smoothing it is 0.4 j Ts
    # y_dddot is continuous with a bounded derivative: the error is O(Ts), <= snap * Ts / 2
    err_j = np.max(np.abs(cdiff(ref.ydd) - ref.yddd[1:-1]))
    assert err_j <= snap * TS / 2
    assert err_j <= 0.1 * j_bound


def test_jerk_continuous_and_snap_bounded(ref: JointReference) -> None:
    T_f, j = ref.smoothing, LIMITS.j_max
    assert T_f == pytest.approx(T_F, abs=1e-15)
    assert np.max(np.abs(ref.sigmaddd)) <= j * (1 + 1e-9)
    # the jerk of sigma is Lipschitz with constant 2 j_max / T_f (the snap bound) ...
    jump_sigma = np.abs(np.diff(ref.sigmaddd))
    assert np.max(jump_sigma) <= 2 * j / T_f * TS * (1 + 1e-9)
    # ... and so is the Cartesian jerk, with the chain-rule terms
    jump_y = np.abs(np.diff(ref.yddd, axis=0))
    bound = jerk_rate_bound(ref.path, LIMITS, T_f)
    assert np.max(jump_y) <= bound * TS * (1 + 1e-9)
    # the largest jump between samples is a small fraction of the jerk itself
    assert np.max(jump_y) <= 0.15 * np.max(np.abs(ref.yddd))
    # every segment starts and ends with zero velocity, acceleration and jerk, so the
    # Cartesian jerk is continuous across the junctions: it is 0 there and ramps up
    kj = junction_samples(ref)
    for x in (ref.sigmad, ref.sigmadd, ref.sigmaddd):
        assert np.max(np.abs(x[kj])) < 1e-12
    assert np.max(np.abs(ref.yddd[kj])) < 1e-12
    near = np.unique(np.clip(np.concatenate([kj - 1, kj + 1]), 0, len(ref) - 1))
    assert np.max(np.abs(ref.yddd[near])) <= bound * TS * (1 + 1e-9)
    assert np.max(np.abs(ref.sigmaddd[near])) <= 2 * j / T_f * TS * (1 + 1e-9)


def test_jerk_jumps_vanish_as_the_sample_period_shrinks(arm: Arm, demo: Path) -> None:
    # continuity in the limit: the largest jump of the sampled jerk falls like Ts with
    # smoothing, while Ruckig's own profile keeps jumps of j_max at the junctions
    jumps = {}
    for smoothing in (None, 0.0):
        for Ts in (0.01, 0.002):
            r = make_reference(arm, demo, LIMITS, Ts=Ts, smoothing=smoothing)
            kj = junction_samples(r)
            near = np.concatenate([kj[:-1] + 1, kj[1:] - 1])  # next to the junctions
            jumps[smoothing, Ts] = (np.max(np.abs(np.diff(r.yddd, axis=0))),
                                    np.max(np.abs(r.sigmaddd[near])))
    assert jumps[None, 0.002][0] <= jumps[None, 0.01][0] / 4
    assert jumps[None, 0.002][1] <= jumps[None, 0.01][1] / 4
    assert jumps[None, 0.002][1] <= 2 * LIMITS.j_max / T_F * 0.002 * (1 + 1e-9)
    assert jumps[0.0, 0.002][0] >= jumps[0.0, 0.01][0] * 0.99  # no better at a finer Ts
    assert jumps[0.0, 0.002][1] == pytest.approx(LIMITS.j_max)


def test_no_smoothing_keeps_the_ruckig_profiles(ref: JointReference, ref_raw: JointReference
                                                ) -> None:
    assert ref_raw.smoothing == 0.0
    # Ruckig's durations, and its bang-bang jerk
    np.testing.assert_allclose(np.diff(ref_raw.segment_times, axis=1)[:, 0], [1.37, 1.94, 1.37],
                               atol=1e-9)
    j = LIMITS.j_max
    jk = ref_raw.sigmaddd
    assert np.all(np.isclose(jk, 0.0) | np.isclose(jk, j) | np.isclose(jk, -j))
    assert np.max(np.abs(np.diff(jk))) == pytest.approx(j)  # jumps at the junctions
    # the sampled profile is Ruckig's own
    for i in range(len(ref_raw.path)):
        k = seg_samples(ref_raw, i)
        prof = plan_segment(ref_raw.path.geometry[i].length, ref_raw.segment_v_max[i],
                            LIMITS.a_max, j, TS)
        tau = (k - k[0]) * TS
        for t, sig, sd, sdd in zip(tau[::25], local_sigma(ref_raw, i)[::25],
                                   ref_raw.sigmad[k][::25], ref_raw.sigmadd[k][::25],
                                   strict=True):
            np.testing.assert_allclose([sig, sd, sdd], prof.at_time_ruckig(t), atol=1e-12)
    # smoothing lengthens each segment by T_f and keeps the same path
    np.testing.assert_allclose(np.diff(ref.segment_times, axis=1)[:, 0],
                               np.diff(ref_raw.segment_times, axis=1)[:, 0] + T_F, atol=1e-9)
    assert len(ref) == len(ref_raw) + 3 * round(T_F / TS)
    np.testing.assert_array_equal(ref.y[-1], ref_raw.y[-1])
    np.testing.assert_array_equal(ref.segment_v_max, ref_raw.segment_v_max)


def test_smoothing_rounded_up_to_whole_samples(arm: Arm, demo: Path) -> None:
    r = make_reference(arm, demo, LIMITS, Ts=TS, smoothing=0.043)
    assert r.smoothing == pytest.approx(0.05, abs=1e-15)
    n = np.diff(np.round(r.segment_times / TS), axis=1)[:, 0]
    np.testing.assert_allclose(np.diff(r.segment_times, axis=1)[:, 0], n * TS, atol=1e-9)
    np.testing.assert_allclose(np.diff(r.segment_times, axis=1)[:, 0],
                               [1.37 + 0.05, 1.94 + 0.05, 1.37 + 0.05], atol=1e-9)
    assert np.max(np.abs(np.diff(r.sigmaddd))) <= 2 * LIMITS.j_max / 0.05 * TS * (1 + 1e-9)
    kj = junction_samples(r)
    assert np.max(np.abs(r.yddd[kj])) < 1e-12


# --- demo reference: joints --------------------------------------------------------------


def test_joint_references_consistent(arm: Arm, ref: JointReference) -> None:
    np.testing.assert_allclose(arm.operation_coordinates(ref.q, "T"), ref.y, atol=1e-9)
    J = arm.jacobian(ref.q, "T")
    np.testing.assert_allclose(np.linalg.solve(J, ref.yd[..., None])[..., 0], ref.qd, atol=1e-12)
    np.testing.assert_allclose((J @ ref.qd[..., None])[..., 0], ref.yd, atol=1e-12)
    # qdd: J qdd + Jdot qd = ydd, Jdot from an independent finite difference in time
    h = 1e-6
    Jd = (arm.jacobian(ref.q + h * ref.qd, "T") - arm.jacobian(ref.q - h * ref.qd, "T")) / (2 * h)
    lhs = (J @ ref.qdd[..., None])[..., 0] + (Jd @ ref.qd[..., None])[..., 0]
    np.testing.assert_allclose(lhs, ref.ydd, atol=1e-8)
    # joint speeds within the arm's limits
    assert np.all(np.abs(ref.qd) <= arm.params.qd_max)
    assert np.all(ref.q >= arm.params.q_min) and np.all(ref.q <= arm.params.q_max)


def test_joint_derivatives_vs_finite_differences(arm: Arm, demo: Path) -> None:
    errs = {}
    for Ts in (0.01, 0.002):
        r = make_reference(arm, demo, LIMITS, Ts=Ts)
        fd_qd = (r.q[2:] - r.q[:-2]) / (2 * Ts)
        fd_qdd = (r.qd[2:] - r.qd[:-2]) / (2 * Ts)
        qddd = np.max(np.abs(np.diff(r.qdd, axis=0))) / Ts  # sampled bound on the joint jerk
        err_qd = np.max(np.abs(fd_qd - r.qd[1:-1]))
        err_qdd = np.max(np.abs(fd_qdd - r.qdd[1:-1]))
        assert err_qd <= qddd * Ts**2  # O(Ts^2)
        assert err_qdd <= qddd * Ts
        errs[Ts] = (err_qd, err_qdd)
    assert errs[0.002][0] < errs[0.01][0] / 10  # second order
    assert errs[0.002][1] < errs[0.01][1] / 10  # second order too: qdd is C^1 (smoothed)


def test_window(ref: JointReference) -> None:
    K = len(ref)
    assert ref.window(0, 10).shape == (10, 5)
    np.testing.assert_array_equal(ref.window(0, 10), ref.q[1:11])
    np.testing.assert_array_equal(ref.window(37, 25), ref.q[38:63])
    w = ref.window(K - 5, 10)
    np.testing.assert_array_equal(w[:4], ref.q[K - 4:])
    np.testing.assert_array_equal(w[4:], np.tile(ref.q[-1], (6, 1)))
    np.testing.assert_array_equal(ref.window(K + 3, 2), np.tile(ref.q[-1], (2, 1)))
    np.testing.assert_array_equal(ref.window(3, 4, which="qd"), ref.qd[4:8])
    w[:] = 0.0  # a copy
    assert np.any(ref.q != 0.0)
    for k, N in ((-1, 5), (0, 0), (1.5, 3)):
        with pytest.raises(ParameterError):
            ref.window(k, N)  # type: ignore[arg-type]


def test_paper_demo_path_numbers(arm: Arm, demo: Path, ref: JointReference) -> None:
    assert paper_demo_limits() == LIMITS
    assert [g.kind for g in demo.geometry] == ["line", "arc", "line"]
    # the numbers of paper_demo_path's docstring: Ruckig 1.37 s, 1.94 s, 1.37 s, each
    # lengthened by the default 0.1 s smoothing
    assert ref.smoothing == pytest.approx(T_F, abs=1e-15)
    np.testing.assert_allclose(np.diff(ref.segment_times, axis=1)[:, 0], [1.47, 2.04, 1.47],
                               atol=1e-9)
    motion = ref.segment_times[-1, 1] - ref.segment_times[0, 0]
    assert motion == pytest.approx(4.98, abs=1e-9)
    assert ref.duration == pytest.approx(0.2 + 4.98 + 0.5, abs=1e-9)
    np.testing.assert_allclose(arm.ik(demo.start, "T"), ref.q[0], atol=1e-12)
    assert np.max(np.abs(ref.qd) / arm.params.qd_max) < 0.6  # 0.593 (joint 4)
    assert np.all(ref.segment_v_max == LIMITS.v_max)  # no cap was needed


# --- reachability and joint speeds -------------------------------------------------------


def test_path_leaving_the_workspace_reported(arm: Arm) -> None:
    start = [0.45, -0.15, 0.45, -0.3, 0.0]
    path = Path(start=start, segments=[Line(to=[0.45, -0.05, 0.45, -0.3, 0.0]),
                                       Line(to=[2.45, -0.05, 0.45, -0.3, 0.0])])
    with pytest.raises(PathError) as exc:
        make_reference(arm, path, LIMITS)
    err = exc.value
    assert err.segment == 1 and err.reason == "outside reach"
    assert 0.0 < err.s < 2.0
    # the reported target is the sample at s on segment 1, just outside the reach
    np.testing.assert_allclose(err.target, path.geometry[1].evaluate(err.s)[0], atol=1e-12)
    with pytest.raises(UnreachableError):
        arm.ik(err.target, "T")
    arm.ik(path.geometry[1].evaluate(err.s - 0.002)[0], "T")  # the sample before is fine
    assert "segment 1" in str(err) and "workspace" in str(err)


def test_path_leaving_a_joint_range_reported(arm: Arm) -> None:
    # pitching the tool up from b = -0.3 to b = 2.0 rad drives q4 past its 2.16 rad limit
    start = [0.45, -0.15, 0.45, -0.3, 0.0]
    path = Path(start=start, segments=[Line(to=[0.45, -0.10, 0.45, -0.3, 0.0]),
                                       Line(to=[0.45, -0.05, 0.45, -0.3, 0.0]),
                                       Line(to=[0.40, -0.05, 0.45, 2.0, 0.0])])
    with pytest.raises(PathError) as exc:
        check_path(arm, path)
    err = exc.value
    assert err.segment == 2 and err.reason == "joint range"
    assert 0.0 < err.s < path.geometry[2].length
    assert "joint ranges" in str(err) and "joint 4" in str(err)


def test_joint_speed_limits(arm: Arm, demo: Path) -> None:
    fast = PathLimits(v_max=0.4, a_max=1.5, j_max=15.0)
    with pytest.raises(PathError) as exc:
        make_reference(arm, demo, fast, respect_joint_speed=False)
    err = exc.value
    assert err.reason == "joint speed" and err.segment in (0, 1, 2)
    assert "joint" in str(err) and "t = " in str(err)
    r = make_reference(arm, demo, fast, respect_joint_speed=True)
    assert np.all(np.abs(r.qd) <= arm.params.qd_max)
    assert np.max(np.abs(r.qd) / arm.params.qd_max) > 0.8  # the cap is not overly cautious
    assert np.all(r.segment_v_max < fast.v_max)
    assert np.max(np.abs(r.sigmad)) <= fast.v_max
    # the smoothed path speed is an average of Ruckig's, so it stays within each segment's
    # capped velocity limit and qd = (dq/dsigma) sigma_dot within the a-priori joint cap
    assert r.smoothing > 0.0
    dense = check_path(arm, demo)
    for i in range(len(demo)):
        k = seg_samples(r, i)
        assert np.max(r.sigmad[k]) <= r.segment_v_max[i] * (1 + 1e-9)
        cap = np.max(np.abs(dense[i].dq_dsigma), axis=0) * r.segment_v_max[i]
        assert np.all(np.max(np.abs(r.qd[k]), axis=0) <= cap * (1 + 1e-9))
    raw = make_reference(arm, demo, fast, respect_joint_speed=True, smoothing=0)
    np.testing.assert_array_equal(r.segment_v_max, raw.segment_v_max)  # same caps
    assert np.max(np.abs(r.qd) / arm.params.qd_max) <= np.max(np.abs(raw.qd) / arm.params.qd_max)


def test_arc_normal_acceleration_cap(arm: Arm, demo: Path) -> None:
    lim = PathLimits(v_max=0.15, a_max=0.3, j_max=3.0)  # sqrt(a R) = 0.11 m/s on the arc
    r = make_reference(arm, demo, lim, respect_joint_speed=False)
    R = demo.geometry[1].radius
    assert r.segment_v_max[1] == pytest.approx(math.sqrt(lim.a_max * R))
    assert r.segment_v_max[0] == lim.v_max
    k = seg_samples(r, 1)
    assert np.max(r.sigmad[k] ** 2 / R) <= lim.a_max * (1 + 1e-9)
    assert np.max(r.sigmad[seg_samples(r, 0)]) > 0.12  # lines are not capped


def test_gripper_point_path(arm: Arm) -> None:
    path = Path(start=[0.5, -0.05, 0.35, -0.4, 0.1],
                segments=[Arc(via=[0.52, 0.0, 0.37], to=[0.5, 0.05, 0.35, -0.4, -0.1])],
                point="U", s=0.02)
    r = make_reference(arm, path, LIMITS, Ts=TS, hold_end=0.1)
    np.testing.assert_allclose(arm.operation_coordinates(r.q, "U", 0.02), r.y, atol=1e-9)
    J = arm.jacobian(r.q, "U", 0.02)
    np.testing.assert_allclose((J @ r.qd[..., None])[..., 0], r.yd, atol=1e-12)
    assert r.point == "U" and r.s == 0.02


@settings(max_examples=30, deadline=None)
@given(
    via=st.tuples(*[st.floats(-0.05, 0.05) for _ in range(3)]),
    end=st.tuples(*[st.floats(-0.08, 0.08) for _ in range(3)]),
    turn=st.tuples(st.floats(-0.3, 0.3), st.floats(-0.5, 0.5)),
)
def test_random_arcs_traced_within_limits(via: tuple, end: tuple, turn: tuple) -> None:
    arm = Arm.default()
    p0 = np.array([0.45, -0.02, 0.42])
    pv, p1 = p0 + np.array(via), p0 + np.array(end)
    a, b = pv - p0, p1 - p0
    assume(min(np.linalg.norm(a), np.linalg.norm(b), np.linalg.norm(p1 - pv)) > 0.01)
    assume(np.linalg.norm(np.cross(a, b)) > 0.05 * np.linalg.norm(a) * np.linalg.norm(b))
    path = Path(start=[*p0, -0.3, 0.0], segments=[Arc(via=pv, to=[*p1, -0.3 + turn[0], turn[1]])])
    try:
        r = make_reference(arm, path, LIMITS, Ts=TS)
    except PathError as err:
        assert err.segment == 0 and err.s is not None and err.reason
        return
    geo = path.geometry[0]
    np.testing.assert_allclose(np.linalg.norm(r.y[:, :3] - geo.centre, axis=1), geo.radius,
                               atol=1e-9)
    np.testing.assert_allclose(r.y[-1], geo.end, atol=1e-12)
    assert np.max(np.abs(r.sigmad)) <= LIMITS.v_max * (1 + 1e-6)
    assert np.max(np.abs(r.sigmadd)) <= LIMITS.a_max * (1 + 1e-9)
    assert np.max(r.sigmad**2) / geo.radius <= LIMITS.a_max * (1 + 1e-9)
    assert np.max(np.abs(r.sigmaddd)) <= LIMITS.j_max * (1 + 1e-9)
    assert np.max(np.abs(np.diff(r.sigmaddd))) <= 2 * LIMITS.j_max / r.smoothing * TS * (1 + 1e-9)
    bound = jerk_rate_bound(path, LIMITS, r.smoothing)
    assert np.max(np.abs(np.diff(r.yddd, axis=0))) <= bound * TS * (1 + 1e-9)
    assert np.max(np.abs(r.yddd[[0, -1]])) < 1e-12
    assert np.all(np.abs(r.qd) <= arm.params.qd_max)
    np.testing.assert_allclose(arm.operation_coordinates(r.q, "T"), r.y, atol=1e-9)
    J = arm.jacobian(r.q, "T")
    np.testing.assert_allclose((J @ r.qd[..., None])[..., 0], r.yd, atol=1e-12)
