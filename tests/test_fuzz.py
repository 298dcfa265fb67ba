"""Trying to break it: Hypothesis generates problem files and API inputs.

Problem documents are built from the real schema and then mutated (wrong types, missing
keys, extra keys, extreme values, NaN/inf, strings in numbers, negative sizes); raw TOML
text is mutated character by character. Whatever comes in, mpcarm may only answer with a
result or with one of its own exceptions (:class:`mpcarm.MpcarmError`), and a result never
holds NaN. Run with ``--hypothesis-show-statistics`` to see the outcome counts
(``hypothesis.event``) quoted in ``docs/errors.md``.
"""

from __future__ import annotations

import copy
import math
import tomllib
from dataclasses import replace
from typing import Any

import numpy as np
import pytest
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st

from mpcarm import Arm, MpcarmError, ProblemFileError
from mpcarm.control.mpc import MPC, Weights
from mpcarm.problem import load_problem, problem_from_dict
from mpcarm.references import make_reference
from mpcarm.simulation import simulate

ARM = Arm.default()
FAST = settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])

BASE: dict[str, Any] = {
    "name": "fuzz",
    "description": "generated",
    "arm": {"file": "default"},
    "path": {
        "point": "T", "s": 0.0, "start": [0.45, -0.15, 0.45, -0.3, 0.0], "hold_start": 0.02, "hold_end": 0.02,
        "segments": [
            {"type": "line", "to": [0.45, -0.14, 0.45, -0.3, 0.0]},
            {"type": "arc", "via": [0.45, -0.135, 0.445], "to": [0.45, -0.13, 0.45, -0.3, 0.05]},
        ],
        "limits": {"v_max": 0.08, "a_max": 0.3, "j_max": 3.0},
    },
    "mpc": {"Ts": 0.01, "horizon": 3, "solver": "qr", "formulation": "auto", "time_budget": 1.0,
            "weights": {"qy": 1.0, "qu": 0.001}},
    "limits": {"torque": True, "velocity": True, "position": True, "tau_max": [20.0, 20.0, 10.0, 5.0, 2.0],
               "du_max": 50.0, "margin": 0.005, "soft_l1": 10.0, "soft_l2": 0.1,
               "soft": {"torque": False, "velocity": True, "position": True}},
    "simulation": {"payload": 0.0, "controller_payload": 0.0, "mass_scale": 1.0, "noise_q": 0.0,
                   "noise_qd": 0.0, "seed": 0, "substeps": 2},
}

EXTREME = st.sampled_from([0, -1, 1, -0.0, 1e-300, 1e300, -1e300, 1e6, -1e6, 1e-9, 2**63 - 1, -(2**63),
                           math.nan, math.inf, -math.inf, 0.5, 1000, 1001])
JUNK = st.one_of(
    EXTREME,
    st.integers(min_value=-(2**63), max_value=2**63 - 1),
    st.floats(allow_nan=True, allow_infinity=True),
    st.booleans(),
    st.text(max_size=8),
    st.sampled_from(["1.0", "nan", "inf", "", "qr", "T", "line", "arc", "default", "osqp", "clarabel",
                     "sparse", "condensed", "E", "U"]),
    st.lists(st.floats(allow_nan=True, allow_infinity=True), max_size=7),
    st.lists(st.integers(-5, 5), min_size=5, max_size=5),
    st.builds(list),
    st.builds(dict),
    st.dictionaries(st.text(max_size=4), st.integers(), max_size=2),
)


def _locations(node: Any, out: list) -> list:
    """Every (container, key) of a parsed TOML tree."""
    items = node.items() if isinstance(node, dict) else enumerate(node) if isinstance(node, list) else ()
    for k, v in items:
        out.append((node, k))
        _locations(v, out)
    return out


@st.composite
def mutated_documents(draw: st.DrawFn) -> dict[str, Any]:
    """BASE with 1-4 mutations; in "numeric" mode only numbers change (most such documents load)."""
    doc = copy.deepcopy(BASE)
    numeric = draw(st.booleans())
    event("mode: numeric" if numeric else "mode: any")
    for _ in range(draw(st.integers(1, 4))):
        locs = _locations(doc, [])
        if numeric:
            locs = [(c, k) for c, k in locs if isinstance(c[k], (int, float)) and not isinstance(c[k], bool)]
        if not locs:
            break
        container, key = locs[draw(st.integers(0, len(locs) - 1))]
        kinds = ["scale", "negate", "extreme"] if numeric else \
            ["replace", "replace", "replace", "delete", "extra", "scale", "negate"]
        kind = draw(st.sampled_from(kinds))
        if kind == "delete":
            del container[key]
        elif kind == "extra":
            target = container[key] if isinstance(container[key], dict) else container
            if isinstance(target, dict):
                target[draw(st.sampled_from(["bogus", "Horizon", "solver ", "extra"]))] = copy.deepcopy(draw(JUNK))
        elif kind == "extreme":
            container[key] = draw(EXTREME)
        elif kind in ("scale", "negate") and isinstance(container[key], (int, float)) \
                and not isinstance(container[key], bool):
            container[key] = -container[key] if kind == "negate" else container[key] * draw(EXTREME)
        else:
            container[key] = copy.deepcopy(draw(JUNK))
    return doc


def _outcome(exc: BaseException | None) -> str:
    """The event label of an outcome; an mpcarm exception must also be the matching built-in."""
    if exc is None:
        return "ok"
    # (ArithmeticError: SimulationError is a FloatingPointError, docs/errors.md)
    assert isinstance(exc, (ValueError, LookupError, RuntimeError, ArithmeticError)), \
        f"{type(exc).__name__} has no built-in base"
    return type(exc).__name__


def _check_result(res: Any) -> None:
    assert np.all(np.isfinite(res.q)) and np.all(np.isfinite(res.tau_applied))
    assert len(res.status) == len(res.t) - 1


def test_base_document_is_valid() -> None:
    problem = problem_from_dict(copy.deepcopy(BASE))
    ref = make_reference(ARM, problem.path, problem.path_limits, Ts=problem.Ts)
    assert len(ref) < 200
    _check_result(simulate(problem, reference=ref))


@FAST
@given(doc=mutated_documents())
def test_mutated_problem_documents(doc: dict[str, Any]) -> None:
    """problem_from_dict, make_reference and a short simulate: only MpcarmError may escape."""
    try:
        problem = problem_from_dict(doc, source="fuzz.toml")
    except MpcarmError as exc:
        assert isinstance(exc, ProblemFileError) and exc.key  # the key is named
        assert str(exc).startswith(f"fuzz.toml: {exc.key}: ")
        event(f"load: {_outcome(exc)}")
        return
    event("load: ok")
    try:
        arm = Arm(problem.controller_arm())
        ref = make_reference(arm, problem.path, problem.path_limits, Ts=problem.Ts,
                             hold_start=min(problem.hold_start, 0.05), hold_end=min(problem.hold_end, 0.05))
    except MpcarmError as exc:
        event(f"reference: {_outcome(exc)}")
        return
    if len(ref) > 250 or problem.simulation.substeps > 20:
        event("simulate: skipped (long)")
        return
    try:
        res = simulate(replace(problem, horizon=min(problem.horizon, 5)), reference=ref)
    except MpcarmError as exc:
        event(f"simulate: {_outcome(exc)}")
        return
    _check_result(res)
    event("simulate: ok" + (" with fallbacks" if res.fallbacks else ""))


TOML_TEXT = """\
name = "fuzz"
[path]
start = [0.45, -0.15, 0.45, -0.3, 0.0]
hold_start = 0.02
hold_end = 0.02
[[path.segments]]
type = "line"
to = [0.45, -0.14, 0.45, -0.3, 0.0]
[path.limits]
v_max = 0.08
a_max = 0.3
j_max = 3.0
[mpc]
Ts = 0.01
horizon = 3
[simulation]
substeps = 2
"""


@st.composite
def mutated_text(draw: st.DrawFn) -> str:
    text = TOML_TEXT
    for _ in range(draw(st.integers(1, 6))):
        i = draw(st.integers(0, len(text)))
        kind = draw(st.sampled_from(["insert", "delete", "replace"]))
        piece = draw(st.one_of(st.sampled_from(["nan", "inf", "-", "1e309", "\"", "[", "]", "=", "\n", "#",
                                                "0", "-1", "true", ".", "\x00", "é", "[[path.segments]]\n"]),
                               st.text(max_size=3)))
        j = min(len(text), i + draw(st.integers(1, 4)))
        text = (text[:i] + piece + text[i:] if kind == "insert" else
                text[:i] + text[j:] if kind == "delete" else text[:i] + piece + text[j:])
    return text


@FAST
@given(text=st.one_of(mutated_text(), st.text(max_size=200), st.binary(max_size=100)))
def test_raw_problem_text(tmp_path_factory, text: str | bytes) -> None:
    """load_problem on mutated or random files: a Problem or a ProblemFileError, nothing else."""
    path = tmp_path_factory.mktemp("fuzz") / "p.toml"
    if isinstance(text, bytes):
        path.write_bytes(text)
    else:
        path.write_bytes(text.encode("utf-8", "surrogatepass"))
    try:
        problem = load_problem(path)
    except MpcarmError as exc:
        assert isinstance(exc, ProblemFileError)
        event(f"load_problem: {_outcome(exc)}")
        assert "\n" not in str(exc).strip() or "TOML" in str(exc)
        return
    event("load_problem: ok")
    assert problem.horizon >= 1 and problem.Ts > 0


NUMBERS = st.floats(allow_nan=True, allow_infinity=True, width=64)
VEC = st.one_of(
    st.lists(NUMBERS, min_size=5, max_size=5),
    st.lists(st.floats(-4, 4), min_size=5, max_size=5),
    st.lists(NUMBERS, max_size=7),
    st.sampled_from([None, "q", 3, [[1, 2, 3, 4, 5]], [1, 2, "3", 4, 5]]),
)


def _api(call: Any) -> str:
    try:
        out = call()
    except MpcarmError as exc:
        return _outcome(exc)
    for part in out if isinstance(out, tuple) else (out,):
        assert np.all(np.isfinite(part)), "a result holds NaN or inf"
    return "ok"


@FAST
@given(q=VEC, qd=VEC, tau=VEC, point=st.sampled_from(["E", "F", "T", "P", "U", "V", "X", ""]),
       s=st.one_of(st.floats(0, 0.05), NUMBERS))
def test_arm_api(q: Any, qd: Any, tau: Any, point: str, s: float) -> None:
    """fk, jacobian, ik, dynamics, forward/inverse dynamics on arbitrary inputs."""
    for name, call in {
        "fk": lambda: ARM.fk(q, point=point, s=s),
        "jacobian": lambda: ARM.jacobian(q, point=point, s=s),
        "ik": lambda: ARM.ik(q, point=point, s=s),
        "dynamics": lambda: ARM.dynamics(q, qd),
        "forward_dynamics": lambda: ARM.forward_dynamics(q, qd, tau),
        "inverse_dynamics": lambda: ARM.inverse_dynamics(q, qd, tau),
    }.items():
        event(f"{name}: {_api(call)}")


@FAST
@given(y=st.tuples(st.floats(-1, 1), st.floats(-1, 1), st.floats(-0.6, 1.2), st.floats(-4, 4), st.floats(-4, 4)),
       point=st.sampled_from(["E", "F", "T", "P"]), elbow=st.sampled_from(["up", "down"]))
def test_ik_round_trip_or_unreachable(y: tuple, point: str, elbow: str) -> None:
    """Inside the workspace box: either a solution that maps back to y, or UnreachableError."""
    try:
        q = ARM.ik(list(y), point=point, elbow=elbow)
    except MpcarmError as exc:
        event(f"ik: {getattr(exc, 'reason', type(exc).__name__)}")
        return
    event("ik: ok")
    back = ARM.operation_coordinates(q, point=point)
    np.testing.assert_allclose(back[:3], y[:3], atol=1e-7)


@settings(max_examples=60, deadline=None)
@given(x=st.one_of(st.lists(st.floats(-3, 3), min_size=10, max_size=10),
                   st.lists(NUMBERS, min_size=10, max_size=10), VEC),
       horizon=st.integers(1, 8), qy=st.sampled_from([0.0, 1e-8, 1.0, 1e6]), qu=st.sampled_from([1e-8, 1e-3, 1e6]),
       Ts=st.sampled_from([1e-5, 1e-3, 0.01, 0.5, 1.0]), solver=st.sampled_from(["qr", "clarabel"]))
def test_mpc_step_inputs(x: Any, horizon: int, qy: float, qu: float, Ts: float, solver: str) -> None:
    """MPC.step on arbitrary states and extreme settings: finite or a ParameterError."""
    pytest.importorskip("clarabel")
    ctrl = MPC(ARM, horizon=horizon, Ts=Ts, weights=Weights(qy=qy, qu=qu), solver=solver)
    w = np.tile([0.1, 0.5, 1.0, -0.3, 0.1], (horizon, 1))
    try:
        r = ctrl.step(x, w)
    except MpcarmError as exc:
        event(f"step: {_outcome(exc)}")
        return
    assert np.all(np.isfinite(r.tau)) and np.all(np.isfinite(r.U)) and np.all(np.isfinite(r.Y))
    event(f"step: {r.status}")


@pytest.mark.slow
@settings(max_examples=600, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(doc=mutated_documents())
def test_mutated_problem_documents_many(doc: dict[str, Any]) -> None:
    """The same as test_mutated_problem_documents, with more examples."""
    test_mutated_problem_documents.hypothesis.inner_test(doc)


def test_toml_nan_inf_are_refused(tmp_path) -> None:
    for key in ("Ts", "horizon"):
        for bad in ("nan", "inf", "-inf", "1e400"):
            p = tmp_path / "p.toml"
            p.write_text(TOML_TEXT.replace(f"{key} = ", f"{key} = {bad} #"))
            with pytest.raises(MpcarmError) as info:
                load_problem(p)
            assert f"mpc.{key}" in str(info.value)
    assert tomllib.loads("x = nan")["x"] != 0  # TOML does allow nan: the schema refuses it
