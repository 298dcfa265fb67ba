"""Limit-aware references (issue 14): TOPP-RA within the joint limits, jerk-limited, verified."""

from dataclasses import replace
from pathlib import Path as FsPath

import numpy as np
import pytest
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st
from scipy.spatial import cKDTree

from mpcarm import Arm
from mpcarm.exceptions import ParameterError, PathError, ProblemFileError
from mpcarm.problem import load_problem, problem_from_dict
from mpcarm.references import (
    Arc,
    JointLimits,
    Line,
    Path,
    PathLimits,
    make_reference,
    paper_demo_path,
)
from mpcarm.simulation import simulate
from mpcarm.solvers import available

PROBLEMS = FsPath(__file__).resolve().parents[1] / "problems"
ARM = Arm.default()
START = np.array([0.45, -0.15, 0.45, -0.3, 0.0])
CONSTRAINED = [b for b in available() if b not in ("qr", "lqr")]  # the unconstrained ones out


@pytest.fixture(scope="module")
def fast_move():
    return load_problem(PROBLEMS / "limits_fast_move.toml")


@pytest.fixture(scope="module")
def fast_ref(fast_move):
    return fast_move.make_reference()


def _independent_shares(arm: Arm, ref, lim: JointLimits) -> tuple[np.ndarray, np.ndarray]:
    """Speed and torque shares from finite differences of q(t) alone and the arm's inverse dynamics."""
    qd = np.gradient(ref.q, ref.Ts, axis=0, edge_order=2)
    qdd = np.gradient(qd, ref.Ts, axis=0, edge_order=2)
    tau = np.array([arm.inverse_dynamics(q, v, a) for q, v, a in zip(ref.q, qd, qdd, strict=True)])
    return np.max(np.abs(qd), axis=0) / lim.qd_max, np.max(np.abs(tau), axis=0) / lim.tau_max


def _check_reference(arm: Arm, path: Path, pl: PathLimits, lim: JointLimits, ref) -> None:
    f = lim.fraction
    # the reference's own (exact) speeds, accelerations and torques keep the fraction of each limit
    assert np.all(np.abs(ref.qd) <= f * lim.qd_max * (1 + 1e-9) + 1e-12)
    tau = np.array([arm.inverse_dynamics(q, v, a) for q, v, a in zip(ref.q, ref.qd, ref.qdd, strict=True)])
    if lim.tau_max is not None:
        assert np.all(np.abs(tau) <= f * lim.tau_max * (1 + 1e-9))
    if lim.qdd_max is not None:
        assert np.all(np.abs(ref.qdd) <= f * lim.qdd_max * (1 + 1e-9) + 1e-12)
    # independent truth: finite differences of the joint angles, within the full limits
    # (the margin 1 - f covers the differencing error)
    qd_share, tau_share = _independent_shares(arm, ref, lim)
    assert np.all(qd_share <= 1.0) and np.all(tau_share <= 1.0)
    # the path parameter keeps its own limits exactly
    assert np.all(ref.sigmad >= -1e-12) and np.all(ref.sigmad <= pl.v_max * (1 + 1e-9))
    assert np.all(np.abs(ref.sigmadd) <= pl.a_max * (1 + 1e-9))
    assert np.all(np.abs(ref.sigmaddd) <= pl.j_max * (1 + 1e-9))
    # the same geometric path, from its start to its end
    assert np.max(path.distance(ref.y[:, :3])) <= 1e-9
    assert np.allclose(ref.y[-1], path.end, atol=1e-12) and np.allclose(ref.y[0], path.start, atol=1e-12)
    assert ref.sigma[-1] == pytest.approx(path.length, abs=1e-12)


# -- the geometric distance -------------------------------------------------------------
def test_path_distance_matches_dense_sampling():
    path = paper_demo_path()
    rng = np.random.default_rng(1)
    pts = np.array([0.45, -0.03, 0.43]) + rng.normal(size=(500, 3)) * 0.04
    dense = np.concatenate([geo.evaluate(np.linspace(0.0, geo.length, 100001))[0][:, :3] for geo in path.geometry])
    brute = cKDTree(dense).query(pts)[0]
    assert np.allclose(path.distance(pts), brute, atol=2e-6)  # the dense samples are < 2 um apart
    with pytest.raises(ParameterError, match="points"):
        path.distance(np.zeros((3, 2)))


# -- the limit-aware reference on the shipped fast move ------------------------------------
def test_fast_move_reference_keeps_every_limit(fast_move, fast_ref):
    assert fast_move.reference.time_law == "limits"  # the default with [limits]
    arm = Arm(fast_move.controller_arm())
    _check_reference(arm, fast_move.path, fast_move.path_limits, fast_move.joint_limits(), fast_ref)
    assert fast_ref.segment_law == ("limits",)
    # the path law alone asks for more than the limits allow; the limit-aware law costs time
    path_ref = fast_move.make_reference(time_law="path")
    lim = fast_move.joint_limits()
    qd_share, tau_share = _independent_shares(arm, path_ref, lim)
    assert max(qd_share.max(), tau_share.max()) > 1.0
    assert fast_ref.path_limits_duration == pytest.approx(path_ref.planned_duration)
    assert fast_ref.planned_duration > path_ref.planned_duration


def test_profile_is_jerk_continuous_and_consistent(fast_ref):
    # sigma's derivatives are those of sigma: finite differences of the sampled values agree
    Ts = fast_ref.Ts
    for lo, hi in ((fast_ref.sigma, fast_ref.sigmad), (fast_ref.sigmad, fast_ref.sigmadd),
                   (fast_ref.sigmadd, fast_ref.sigmaddd)):
        fd = np.gradient(lo, Ts)
        assert np.max(np.abs(fd[1:-1] - hi[1:-1])) <= 0.05 * np.max(np.abs(hi)) + 1e-9
    # continuous jerk: its steps are bounded by the snap bound 2 j_max / T2 over one sample
    snap_bound = 2 * fast_ref.limits.j_max / (fast_ref.smoothing / 2)
    assert np.max(np.abs(np.diff(fast_ref.sigmaddd))) <= snap_bound * Ts * (1 + 1e-9)
    # rest at both ends
    for arr in (fast_ref.sigmad, fast_ref.sigmadd, fast_ref.sigmaddd):
        assert arr[0] == 0.0 and arr[-1] == 0.0


def test_limits_law_keeps_the_path_law_where_it_already_fits():
    path, pl = paper_demo_path(), PathLimits(0.08, 0.3, 3.0)
    lim = JointLimits(qd_max=ARM.params.qd_max, tau_max=ARM.params.tau_max)
    a = make_reference(ARM, path, pl, time_law="path")
    b = make_reference(ARM, path, pl, time_law="limits", joint_limits=lim)
    assert b.segment_law == ("path",) * 3
    assert np.array_equal(a.q, b.q) and b.planned_duration == a.planned_duration


def test_joint_acceleration_limits_are_kept():
    path = Path(START, [Line(to=[0.40, 0.20, 0.30, -0.3, 0.0])])
    pl = PathLimits(0.3, 2.0, 20.0)
    free = make_reference(ARM, path, pl, time_law="limits",
                          joint_limits=JointLimits(qd_max=ARM.params.qd_max, tau_max=ARM.params.tau_max))
    qdd_max = 0.5 * np.max(np.abs(free.qdd), axis=0) + 1e-3
    lim = JointLimits(qd_max=ARM.params.qd_max, tau_max=ARM.params.tau_max, qdd_max=qdd_max)
    ref = make_reference(ARM, path, pl, time_law="limits", joint_limits=lim)
    _check_reference(ARM, path, pl, lim, ref)
    assert ref.planned_duration > free.planned_duration


def test_limit_fraction_is_the_share_used(fast_move):
    arm = Arm(fast_move.controller_arm())
    shares = []
    for f in (0.5, 0.9):
        p = replace(fast_move, reference=replace(fast_move.reference, limit_fraction=f))
        ref = p.make_reference()
        usage = np.max([u.worst() for u in ref.limit_usage])
        assert usage <= f * (1 + 1e-9)
        shares.append(usage)
        _check_reference(arm, p.path, p.path_limits, p.joint_limits(), ref)
    assert shares[0] < shares[1]


# -- infeasible requests -------------------------------------------------------------------
def test_torque_below_gravity_names_segment_and_joint():
    path = Path(START, [Line(to=[0.45, -0.07, 0.45, -0.3, 0.0]), Line(to=[0.55, -0.05, 0.40, -0.3, 0.0])])
    q = ARM.ik(path.geometry[1].evaluate(np.linspace(0, path.geometry[1].length, 50))[0])
    q0 = ARM.ik(path.geometry[0].evaluate(np.linspace(0, path.geometry[0].length, 50))[0])
    grav = np.array([ARM.inverse_dynamics(x, np.zeros(5), np.zeros(5)) for x in q])
    grav0 = np.array([ARM.inverse_dynamics(x, np.zeros(5), np.zeros(5)) for x in q0])
    # joint 2 can hold segment 0 everywhere but not all of segment 1
    tau = ARM.params.tau_max.copy()
    tau[1] = (np.abs(grav0[:, 1]).max() + np.abs(grav[:, 1]).max()) / 2 / 0.9
    assert np.abs(grav[:, 1]).max() > 0.9 * tau[1] > np.abs(grav0[:, 1]).max()
    with pytest.raises(PathError, match="joint 2") as exc:
        make_reference(ARM, path, PathLimits(0.1, 0.5, 5.0), time_law="limits",
                       joint_limits=JointLimits(qd_max=ARM.params.qd_max, tau_max=tau))
    assert exc.value.segment == 1 and exc.value.joint == 2 and exc.value.reason == "torque"
    assert "gravity" in str(exc.value)


def test_zero_speed_limit_on_a_moving_joint_names_it():
    path = Path(START, [Line(to=[0.45, 0.05, 0.45, -0.3, 0.0])])  # along y: joint 1 turns
    qd = ARM.params.qd_max.copy()
    qd[0] = 0.0
    with pytest.raises(PathError, match="joint 1") as exc:
        make_reference(ARM, path, PathLimits(0.1, 0.5, 5.0), time_law="limits",
                       joint_limits=JointLimits(qd_max=qd, tau_max=ARM.params.tau_max))
    assert exc.value.segment == 0 and exc.value.joint == 1 and exc.value.reason == "joint speed"


def test_a_joint_that_does_not_move_may_have_a_zero_speed_limit():
    path = Path(START, [Line(to=[0.5175, -0.1725, 0.40, -0.3, 0.0])])  # radial: joint 1 stays
    qd = ARM.params.qd_max.copy()
    qd[[0, 4]] = 0.0
    lim = JointLimits(qd_max=qd, tau_max=ARM.params.tau_max)
    ref = make_reference(ARM, path, PathLimits(0.1, 0.5, 5.0), time_law="limits", joint_limits=lim)
    assert np.max(np.abs(ref.qd[:, [0, 4]])) <= 1e-9


def test_bad_arguments():
    with pytest.raises(ParameterError, match="time_law"):
        make_reference(ARM, paper_demo_path(), PathLimits(0.08, 0.3, 3.0), time_law="fast")
    with pytest.raises(ParameterError, match="joint_limits"):
        make_reference(ARM, paper_demo_path(), PathLimits(0.08, 0.3, 3.0), time_law="limits")
    for kwargs, field in (({"qd_max": -1.0}, "qd_max"), ({"qd_max": 1.0, "tau_max": 0.0}, "tau_max"),
                          ({"qd_max": 1.0, "fraction": 1.5}, "fraction"), ({"qd_max": [1, 2]}, "qd_max")):
        with pytest.raises(ParameterError, match=field):
            JointLimits(**kwargs)


# -- property test: random reachable lines and arcs under random limits ----------------------
def _random_case(draw):
    d1 = np.array([draw(st.floats(-0.08, 0.08)) for _ in range(3)])
    arc = draw(st.booleans())
    end = START.copy()
    end[:3] += d1
    end[4] = draw(st.floats(-0.2, 0.2))
    assume(np.linalg.norm(d1) > 0.01)
    if arc:
        bulge = np.array([draw(st.floats(-0.03, 0.03)) for _ in range(3)])
        via = START[:3] + d1 / 2 + bulge
        seg = Arc(via=via, to=end)
    else:
        seg = Line(to=end)
    pl = PathLimits(draw(st.floats(0.05, 0.5)), draw(st.floats(0.2, 3.0)), draw(st.floats(2.0, 40.0)))
    qd = ARM.params.qd_max * np.array([draw(st.floats(0.15, 1.0)) for _ in range(5)])
    tau = ARM.params.tau_max * np.array([draw(st.floats(0.05, 1.0)) for _ in range(5)])
    frac = draw(st.floats(0.6, 1.0))
    return seg, pl, JointLimits(qd_max=qd, tau_max=tau, fraction=frac)


@st.composite
def cases(draw):
    return _random_case(draw)


@settings(max_examples=12, deadline=None, suppress_health_check=[HealthCheck.too_slow, HealthCheck.filter_too_much])
@given(cases())
def test_random_paths_under_random_limits_keep_them(case):
    seg, pl, lim = case
    try:
        path = Path(START, [seg])
    except PathError:
        assume(False)
    try:
        ref = make_reference(ARM, path, pl, time_law="limits", joint_limits=lim)
    except PathError as exc:
        if exc.reason not in ("torque", "limits", "joint speed"):
            assume(False)  # unreachable or singular: not this test's concern
        # a limit-infeasible path: it must really be one (the gravity torque exceeds the usable torque)
        assert exc.reason == "torque" and exc.joint is not None
        geo = path.geometry[exc.segment]
        q = ARM.ik(geo.evaluate(exc.s)[0])
        g = ARM.inverse_dynamics(q, np.zeros(5), np.zeros(5))
        assert abs(g[exc.joint - 1]) > lim.fraction * lim.tau_max[exc.joint - 1]
        return
    _check_reference(ARM, path, pl, lim, ref)


# -- problem files ---------------------------------------------------------------------------
def _problem_dict(**reference):
    data = {
        "name": "t",
        "path": {"start": START.tolist(), "segments": [{"type": "line", "to": [0.45, -0.07, 0.45, -0.3, 0.0]}],
                 "limits": {"v_max": 0.08, "a_max": 0.3, "j_max": 3.0}},
        "mpc": {"horizon": 5},
        "limits": {},
    }
    if reference:
        data["reference"] = reference
    return data


def test_problem_file_time_law_keys():
    assert problem_from_dict(_problem_dict()).reference.time_law == "limits"
    no_limits = _problem_dict()
    del no_limits["limits"]
    assert problem_from_dict(no_limits).reference.time_law == "path"
    p = problem_from_dict(_problem_dict(time_law="path", limit_fraction=0.8, qdd_max=5.0))
    assert p.reference.time_law == "path" and p.reference.limit_fraction == 0.8
    assert np.array_equal(p.joint_limits().qdd_max, np.full(5, 5.0))
    for bad, key in (({"time_law": "fast"}, "reference.time_law"),
                     ({"limit_fraction": 0.0}, "reference.limit_fraction"),
                     ({"limit_fraction": 1.2}, "reference.limit_fraction"), ({"qdd_max": -1.0}, "reference.qdd_max"),
                     ({"speed": 1.0}, "reference.speed")):
        with pytest.raises(ProblemFileError, match=key.replace(".", r"\.")):
            problem_from_dict(_problem_dict(**bad))


# -- closed loop -----------------------------------------------------------------------------
def _closed_loop_targets(s: dict, limits) -> None:
    assert s["path_deviation_max_mm"] <= 1.0
    assert s["tau_limit_excess"] <= 0.01 and s["qd_limit_excess"] <= 1e-3
    assert s["end_error_mm"] <= 0.1


def test_summary_reports_durations_and_path_deviation(fast_move, fast_ref):
    r = simulate(fast_move, solver="qr", reference=fast_ref)
    s = r.summary()
    assert s["time_law"] == "limits"
    assert s["planned_duration_s"] == pytest.approx(fast_ref.segment_times[-1, 1] - fast_ref.segment_times[0, 0])
    assert s["path_limits_duration_s"] == pytest.approx(fast_move.make_reference(time_law="path").planned_duration)
    # independent truth: the distance to densely sampled points of the path
    geo = fast_move.path.geometry[0]
    dense = geo.evaluate(np.linspace(0.0, geo.length, 200001))[0][:, :3]
    d = cKDTree(dense).query(r.y[:, :3])[0]
    assert s["path_deviation_max_mm"] == pytest.approx(d.max() * 1e3, abs=1e-3)
    assert s["path_deviation_rms_mm"] == pytest.approx(np.sqrt(np.mean(d**2)) * 1e3, abs=1e-3)
    assert s["end_error_mm"] == pytest.approx(np.linalg.norm(r.y[-1, :3] - fast_move.path.end[:3]) * 1e3)
    _closed_loop_targets(s, r.limits)  # the qr baseline keeps the limits on the re-timed reference


def test_fast_move_closed_loop_daqp(fast_move, fast_ref):
    _closed_loop_targets(simulate(fast_move, solver="daqp", reference=fast_ref).summary(), None)


@pytest.mark.slow
@pytest.mark.parametrize("backend", CONSTRAINED)
def test_fast_move_closed_loop_every_constrained_backend(fast_move, fast_ref, backend):
    _closed_loop_targets(simulate(fast_move, solver=backend, reference=fast_ref).summary(), None)
