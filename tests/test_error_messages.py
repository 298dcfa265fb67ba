"""Error messages a user met (issue #12): each names the file, the key and the joint once, says why
a backend is missing, and a command line prints one line and exits 2.

Also the helpers of :mod:`mpcarm._validate` that every horizon, seconds and per-joint check uses.
"""

from __future__ import annotations

import importlib.metadata
import socket
import subprocess
import sys
import tomllib
from pathlib import Path

import numpy as np
import pytest
from problem_texts import TINY

from mpcarm import ArmParameters, MpcarmError, ParameterError, PathError, ProblemFileError, SolverNotFound
from mpcarm import _validate as v
from mpcarm.cli import main
from mpcarm.problem import load_problem
from mpcarm.simulation import simulate

ROOT = Path(__file__).resolve().parents[1]
ARM = ArmParameters.default()

LINE_TO = "to = [0.45, -0.145, 0.45, -0.3, 0.0]"


def _file(tmp_path: Path, text: str, name: str = "p.toml") -> Path:
    p = tmp_path / name
    p.write_text(text)
    return p


def _one_error_line(err: str) -> str:
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and "Traceback" not in err, err
    return lines[0]


def _cli_error(capsys, path: Path, *extra: str) -> str:
    assert main(["run", str(path), "--out", str(path.parent / "out"), *extra]) == 2
    line = _one_error_line(capsys.readouterr().err)
    assert not (path.parent / "out").exists()
    return line


# -- _validate ----------------------------------------------------------------------------
@pytest.mark.parametrize("value", [0, -3, 1001, 2.5, True, "5", None, np.float64(3.0)])
def test_horizon_refuses(value: object) -> None:
    with pytest.raises(ParameterError) as info:
        v.horizon("mpc.horizon", value)
    assert info.value.field == "mpc.horizon" and str(info.value).count("mpc.horizon") == 1
    assert f"[1, {v.HORIZON_MAX}]" in str(info.value)


@pytest.mark.parametrize("value", [1, np.int64(7), v.HORIZON_MAX])
def test_horizon_accepts(value: object) -> None:
    assert v.horizon("h", value) == int(value) and type(v.horizon("h", value)) is int


@pytest.mark.parametrize(("value", "kw"), [(0.0, {"lo": 0.0, "lo_open": True}), (2.0, {"lo": 1e-5, "hi": 1.0}),
                                           (float("nan"), {}), (float("inf"), {}), ("1 ms", {}), (True, {}),
                                           (-1, {}), ([1.0], {})])
def test_seconds_refuses(value: object, kw: dict) -> None:
    with pytest.raises(ParameterError) as info:
        v.seconds("Ts", value, **kw)
    assert info.value.field == "Ts" and ("seconds" in info.value.message or " s," in info.value.message)


def test_seconds_bounds_are_inclusive_unless_open() -> None:
    assert v.seconds("Ts", 1e-5, lo=1e-5, hi=1.0) == 1e-5 and v.seconds("Ts", 1, lo=1e-5, hi=1.0) == 1.0
    assert v.seconds("t", np.float32(0.5), lo=0.0, lo_open=True) == 0.5


def test_joint_vector_names_the_joint() -> None:
    with pytest.raises(ParameterError) as info:
        v.joint_vector("weights.qu", [1, 1, 0, 1, 1], 5, positive=True)
    e = info.value
    assert e.field == "weights.qu[2]" and "(joint 3)" in e.message and str(e).count("weights.qu") == 1
    with pytest.raises(ParameterError) as info:
        v.joint_vector("limits.tau_max", [1, 1, 1, 1, float("nan")], 5)
    assert info.value.field == "limits.tau_max[4]" and "(joint 5)" in info.value.message
    np.testing.assert_array_equal(v.joint_vector("qy", [1, 1, 0, 1, 1], 5, positive=True, allow_zero=True),
                                  [1, 1, 0, 1, 1])


def test_joint_vector_shapes_and_types() -> None:
    np.testing.assert_array_equal(v.joint_vector("du", 2, 5), np.full(5, 2.0))
    np.testing.assert_array_equal(v.joint_vector("du", 2, 3), np.full(3, 2.0))
    np.testing.assert_array_equal(v.joint_vector("du", [1, 2, 3, 4, 5, 6, 7], 7), np.arange(1.0, 8.0))
    for bad, kw in [([1, 2], {}), (2.0, {"scalar_ok": False}), ([True] * 5, {}), ("abc", {}),
                    (np.ones((5, 1)), {}), (np.array(["a"] * 5), {}), ([[1] * 5], {})]:
        with pytest.raises(ParameterError) as info:
            v.joint_vector("x", bad, 5, **kw)
        assert info.value.field == "x"
    with pytest.raises(ParameterError) as info:  # one number: no joint to name
        v.joint_vector("du", 0.0, 5, positive=True)
    assert info.value.field == "du" and "joint" not in info.value.message
    src = np.ones(5)
    out = v.joint_vector("x", src, 5)
    out[0] = 9.0
    assert src[0] == 1.0  # a copy


def test_joint_vector_length_is_the_callers() -> None:
    with pytest.raises(ParameterError) as info:  # a 5-vector for a 7-joint model
        v.joint_vector("weights.qy", np.ones(5), 7)
    assert info.value.field == "weights.qy" and "7 numbers" in info.value.message and "got 5" in info.value.message
    np.testing.assert_array_equal(v.joint_vector("weights.qy", np.ones(3), 3, scalar_ok=False), np.ones(3))
    with pytest.raises(ParameterError) as info:
        v.joint_vector("weights.qy", 1.0, 3, scalar_ok=False)
    assert info.value.field == "weights.qy" and "3 numbers" in info.value.message
    assert "or one number" not in info.value.message
    for bad_n in (0, -1, 2.0, True):
        with pytest.raises(ParameterError) as info:
            v.joint_vector("x", 1.0, bad_n)
        assert info.value.field == "n"


def test_joint_order_names_the_joint_and_the_vector_set() -> None:
    lo, hi = np.zeros(5), np.array([1.0, 1.0, -0.5, 1.0, 1.0])
    with pytest.raises(ParameterError) as info:
        v.joint_order("limits.q_min", lo, "limits.q_max", hi)
    assert info.value.field == "limits.q_min[2]" and "(joint 3)" in info.value.message
    assert "limits.q_max[2] = -0.5" in info.value.message
    with pytest.raises(ParameterError) as info:
        v.joint_order("the arm's q_min", lo, "limits.q_max", hi, blame="hi")
    assert info.value.field == "limits.q_max[2]" and "above the arm's q_min[2] = 0" in info.value.message
    v.joint_order("a", lo, "b", lo + 1)  # in order: nothing raised


def test_all_finite_agrees_with_numpy() -> None:
    rng = np.random.default_rng(3)
    for shape in [(5,), (10,), (20, 5), (1, 5, 5), (4, 3)]:
        for bad in (None, np.nan, np.inf, -np.inf):
            a = rng.normal(size=shape)
            if bad is not None:
                a.flat[rng.integers(a.size)] = bad
            for arr in (a, a.T, a[..., ::2]):  # contiguous, transposed and strided views
                assert v.all_finite(arr) == bool(np.all(np.isfinite(arr)))
                assert v.all_finite(np.ones(3), arr) == bool(np.all(np.isfinite(arr)))
    assert v.all_finite(np.full(3, 1e308))  # large but finite
    assert v.all_finite()


# -- problem files: the key once, the joint, the file once -----------------------------------
def test_q_min_error_names_key_once_and_the_joint(tmp_path: Path) -> None:
    q_min = ARM.q_min.copy()
    q_min[2] = ARM.q_max[2] + 1.0
    p = _file(tmp_path, TINY + f"[limits]\nq_min = {q_min.tolist()}\n")
    with pytest.raises(ProblemFileError) as info:
        load_problem(p)
    e = info.value
    assert e.key == "limits.q_min[2]" and "(joint 3)" in str(e)
    assert str(e).count(str(p)) == 1 and str(e).replace(str(p), "").count("q_min") == 1
    assert f"{ARM.q_max[2]:g}" in str(e)  # the value it must stay below, the arm's


def test_q_max_alone_below_the_arm_q_min_names_q_max(tmp_path: Path) -> None:
    q_max = ARM.q_max.copy()
    q_max[1] = ARM.q_min[1] - 0.1
    with pytest.raises(ProblemFileError) as info:
        load_problem(_file(tmp_path, TINY + f"[limits]\nq_max = {q_max.tolist()}\n"))
    assert info.value.key == "limits.q_max[1]" and "(joint 2)" in str(info.value)


@pytest.mark.parametrize(("weights", "key"), [('qu = "x"', "mpc.weights.qu"),
                                              ("qu = [1, 1, 0, 1, 1]", "mpc.weights.qu[2]"),
                                              ("qy = [1, -1, 1, 1, 1]", "mpc.weights.qy[1]"),
                                              ("qy = [1, 2]", "mpc.weights.qy")])
def test_weights_error_names_file_and_key_once(tmp_path: Path, weights: str, key: str) -> None:
    p = _file(tmp_path, TINY + f"[mpc.weights]\n{weights}\n")
    with pytest.raises(ProblemFileError) as info:
        load_problem(p)
    e = info.value
    assert e.key == key and str(e).startswith(f"{p}: {key}: ") and str(e).count(str(p)) == 1
    assert str(e).replace(str(p), "").count("weights") == 1


@pytest.mark.parametrize(("line", "key"), [("horizon = 0", "mpc.horizon"), ("horizon = 2.0", "mpc.horizon"),
                                           ("horizon = 3\nTs = 2.0", "mpc.Ts"),
                                           ("horizon = 3\ntime_budget = 0", "mpc.time_budget"),
                                           ("horizon = 3\ntime_budget = -1e-3", "mpc.time_budget")])
def test_horizon_and_seconds_keys(tmp_path: Path, line: str, key: str) -> None:
    p = _file(tmp_path, TINY.replace("horizon = 3", line))
    with pytest.raises(ProblemFileError) as info:
        load_problem(p)
    assert info.value.key == key and str(info.value).count(key) == 1


def test_limits_vectors_name_the_joint(tmp_path: Path) -> None:
    p = _file(tmp_path, TINY + "[limits]\ntau_max = [216.0, 216.0, 81.5, -1.0, 15.0]\n")
    with pytest.raises(ProblemFileError) as info:
        load_problem(p)
    assert info.value.key == "limits.tau_max[3]" and "(joint 4)" in str(info.value)


# -- path and solver errors of a run name the problem file ------------------------------------
@pytest.mark.parametrize(("target", "reason"), [("[2.0, 0.0, 0.45, -0.3, 0.0]", "outside reach"),
                                                ("[-0.45, -0.15, 0.45, -0.3, 0.0]", "joint range")])
def test_path_errors_name_the_problem_file(tmp_path: Path, capsys, target: str, reason: str) -> None:
    p = _file(tmp_path, TINY.replace(LINE_TO, f"to = {target}"))
    problem = load_problem(p)
    with pytest.raises(PathError) as info:
        simulate(problem)
    e = info.value
    assert e.reason == reason and (e.problem_file, e.problem_key) == (str(p), "path.segments[0]")
    assert str(e).startswith(f"{p}: path.segments[0]: path segment 0")
    line = _cli_error(capsys, p)
    assert line.startswith(f"error: {p}: path.segments[0]: ") and reason in line


def test_path_error_without_a_file_is_unchanged() -> None:
    problem = load_problem(ROOT / "problems" / "paper_demo.toml")
    import dataclasses

    from mpcarm.references import Line
    from mpcarm.references import Path as RefPath

    far = dataclasses.replace(problem, source=None,
                              path=RefPath(start=problem.path.start, segments=[Line(to=[2.0, 0.0, 0.45, -0.3, 0.0])]))
    with pytest.raises(PathError) as info:
        simulate(far)
    assert info.value.problem_file is None and str(info.value).startswith("path segment 0")


def test_unknown_solver_of_the_file_names_the_file(tmp_path: Path, capsys) -> None:
    p = _file(tmp_path, TINY.replace("horizon = 3", 'horizon = 3\nsolver = "nope"'))
    line = _cli_error(capsys, p)
    assert line.startswith(f"error: {p}: mpc.solver: solver 'nope' is not available")


def test_unknown_solver_of_the_command_line_does_not_blame_the_file(tmp_path: Path, capsys) -> None:
    p = _file(tmp_path, TINY)
    line = _cli_error(capsys, p, "--solver", "nope")
    assert str(p) not in line and "solver 'nope' is not available" in line


def test_cli_horizon_goes_through_the_same_check(tmp_path: Path, capsys) -> None:
    p = _file(tmp_path, TINY)
    for bad in ("0", "1001", "2.5", "x"):
        line = _cli_error(capsys, p, "--horizon", bad)
        assert f"--horizon: must be an integer in [1, {v.HORIZON_MAX}]" in line


# -- backends that fail to import ------------------------------------------------------------
@pytest.fixture
def broken_plugin(monkeypatch):
    """A real entry point in the group whose module does not exist: a real failing import."""
    import mpcarm.solvers as solvers

    ep = importlib.metadata.EntryPoint("brokenplug", "nonexistent_mpcarm_plugin_mod:Cls", solvers.ENTRY_POINT_GROUP)
    real = importlib.metadata.entry_points

    def entry_points(**params):  # noqa: ANN003, ANN202
        if params.get("group") == solvers.ENTRY_POINT_GROUP:
            return importlib.metadata.EntryPoints([ep])
        return real(**params)

    monkeypatch.setattr(importlib.metadata, "entry_points", entry_points)
    return "brokenplug"


def test_a_broken_plugin_does_not_break_mpcarm_but_its_error_is_shown(broken_plugin: str) -> None:
    from mpcarm.solvers import available, get_backend

    names = available()  # a broken plug-in never breaks mpcarm
    assert broken_plugin not in names and "qr" in names
    with pytest.raises(SolverNotFound) as info:
        get_backend(broken_plugin)
    e = info.value
    assert "ModuleNotFoundError" in e.import_error and "nonexistent_mpcarm_plugin_mod" in e.import_error
    assert "failed to load" in str(e) and "nonexistent_mpcarm_plugin_mod" in str(e)
    assert "not available" not in str(e)
    with pytest.raises(SolverNotFound) as other:  # another unknown name: no foreign import error
        get_backend("nope")
    assert other.value.import_error == ""


def test_a_broken_plugin_on_the_command_line(tmp_path: Path, capsys, broken_plugin: str) -> None:
    line = _cli_error(capsys, _file(tmp_path, TINY), "--solver", broken_plugin)
    assert "failed to load (ModuleNotFoundError" in line


@pytest.fixture
def fake_builtins(tmp_path: Path, monkeypatch):
    """Two built-in entries whose modules really fail to import: package missing, package broken."""
    import mpcarm.solvers as solvers

    (tmp_path / "mpcarm_fake_missing_be.py").write_text("import mpcarm_fake_absent_pkg\nclass B: ...\n")
    (tmp_path / "mpcarm_fake_broken_be.py").write_text("import mpcarm_fake_broken_pkg\nclass B: ...\n")
    (tmp_path / "mpcarm_fake_broken_pkg").mkdir()
    (tmp_path / "mpcarm_fake_broken_pkg" / "__init__.py").write_text(
        "raise ImportError('libfake.so: cannot open shared object file: No such file or directory')\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.setitem(solvers._BUILTIN, "fakemissing", ("mpcarm_fake_missing_be", "B",
                                                          "pip install mpcarm_fake_absent_pkg"))
    monkeypatch.setitem(solvers._BUILTIN, "fakebroken", ("mpcarm_fake_broken_be", "B",
                                                         "pip install mpcarm_fake_broken_pkg"))
    yield
    for m in ("mpcarm_fake_missing_be", "mpcarm_fake_broken_be", "mpcarm_fake_broken_pkg"):
        sys.modules.pop(m, None)


def test_builtin_whose_package_is_missing_gets_the_install_hint(fake_builtins) -> None:
    from mpcarm.solvers import get_backend

    with pytest.raises(SolverNotFound) as info:
        get_backend("fakemissing")
    assert info.value.import_error == "" and "Install it with: pip install mpcarm_fake_absent_pkg" in str(info.value)


def test_builtin_whose_package_fails_to_import_says_why(fake_builtins) -> None:
    from mpcarm.solvers import available, get_backend

    assert "fakebroken" not in available()
    with pytest.raises(SolverNotFound) as info:
        get_backend("fakebroken")
    e = info.value
    assert e.import_error.startswith("ImportError: libfake.so: cannot open shared object file")
    assert "failed to load (ImportError: libfake.so" in str(e)


# -- install hints true per sub-solver -------------------------------------------------------
def _pyproject() -> dict:
    return tomllib.loads((ROOT / "pyproject.toml").read_text())


def _req_names(reqs: list[str]) -> set[str]:
    import re

    return {re.match(r"[A-Za-z0-9_.-]+", r).group(0).lower().replace("_", "-") for r in reqs}


def test_qpsolvers_gurobi_hint_names_gurobipy_and_its_licence() -> None:
    from mpcarm.solvers import _hints, available, get_backend

    if "qpsolvers:gurobi" in available():
        pytest.skip("Gurobi is installed here")
    with pytest.raises(SolverNotFound) as info:
        get_backend("qpsolvers:gurobi")
    msg = str(info.value)
    assert "mpcarm[" not in msg  # no mpcarm extra installs Gurobi
    # the package qpsolvers itself imports for Gurobi (qpsolvers/solvers/gurobi_.py)
    assert _hints.QPSOLVERS_MODULES["gurobi"] == "gurobipy" and "pip install gurobipy" in msg
    assert "licence" in msg


def test_every_hint_names_an_extra_only_if_pyproject_defines_it_with_that_package() -> None:
    """For every qpsolvers sub-solver: an mpcarm extra named in the hint exists in pyproject.toml and
    requires the package qpsolvers' own extra for that solver requires."""
    from mpcarm.solvers import _hints, available

    extras = _pyproject()["project"]["optional-dependencies"]
    seen_extra = seen_pip = 0
    for sub in sorted(_hints.QPSOLVERS_MODULES):
        if f"qpsolvers:{sub}" in available():
            continue
        hint = _hints.qpsolvers_hint(sub)
        wanted = {n.lower().replace("_", "-") for n in _hints.qpsolvers_packages(sub)}
        if "mpcarm[" in hint:
            extra = hint.split("mpcarm[")[1].split("]")[0]
            assert extra in extras, (sub, hint)
            assert wanted <= _req_names(extras[extra]), (sub, hint, extras[extra])
            seen_extra += 1
        elif "pip install" in hint:
            assert wanted and all(n in hint.lower().replace("_", "-") for n in wanted), (sub, hint)
            seen_pip += 1
        else:
            assert "qpsolvers" in hint, (sub, hint)  # a pointer to qpsolvers' docs
    assert seen_pip > 0


def test_pyproject_extras_the_hints_name_exist() -> None:
    from mpcarm.solvers import _hints

    extras = _pyproject()["project"]["optional-dependencies"]
    for sub, extra in _hints.EXTRAS.items():
        assert extra in extras
        assert {n.lower() for n in _hints.qpsolvers_packages(sub)} <= _req_names(extras[extra]), sub


def test_cvxpy_sub_solver_hint_does_not_say_install_cvxpy() -> None:
    from mpcarm.solvers import get_backend

    with pytest.raises(SolverNotFound) as info:
        get_backend("cvxpy:NOTASOLVER")
    assert "pip install cvxpy" not in str(info.value) and "cvxpy.org" in str(info.value)


# -- packaging: the bench extra --------------------------------------------------------------
BENCH_ONLY = ("tqdm", "threadpoolctl", "dask", "distributed")


def test_mpcarm_itself_imports_no_bench_package() -> None:
    import re

    pattern = re.compile(r"^\s*(?:import|from)\s+(" + "|".join(BENCH_ONLY) + r")\b", re.M)
    users = [str(f.relative_to(ROOT)) for f in (ROOT / "mpcarm").rglob("*.py") if pattern.search(f.read_text())]
    assert not users, f"mpcarm imports a package of the bench extra: {users}"
    core = _req_names(_pyproject()["project"]["dependencies"])
    assert not core & {"tqdm", "threadpoolctl", "dask"}


def test_the_test_extra_includes_the_bench_extra() -> None:
    extras = _pyproject()["project"]["optional-dependencies"]
    bench = set(extras["bench"])
    assert bench and bench <= set(extras["test"])
    assert {"tqdm", "threadpoolctl", "dask"} <= _req_names(extras["bench"])


def test_the_test_extra_includes_the_robots_and_mujoco_extras() -> None:
    extras = _pyproject()["project"]["optional-dependencies"]
    assert set(extras["robots"]) | set(extras["mujoco"]) <= set(extras["test"])
    assert {"example-robot-data", "pin-pink"} <= _req_names(extras["robots"])
    assert {"mujoco"} <= _req_names(extras["mujoco"])


def _without(modules: tuple[str, ...], module: str, *args: str) -> subprocess.CompletedProcess:
    """Run ``python -m module args`` with ``modules`` made unimportable (as if not installed)."""
    code = ("import runpy, sys\n"
            f"for m in {modules!r}: sys.modules[m] = None\n"
            f"sys.argv = [{module!r}, *{list(args)!r}]\n"
            f"runpy.run_module({module!r}, run_name='__main__', alter_sys=True)\n")
    return subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=120)


@pytest.mark.parametrize(("module", "args"), [("solvers_bench", ("report", "/nonexistent")),
                                              ("solvers_bench", ("study", "constrained-vs-unconstrained")),
                                              ("solvers_bench.micro", ()),
                                              ("solvers_bench.robots", ("--problems", "ur5_pick_place"))])
def test_solvers_bench_without_the_bench_extra_says_so(module: str, args: tuple[str, ...]) -> None:
    res = _without(("tqdm", "threadpoolctl"), module, *args)
    assert res.returncode == 2, res.stderr
    line = _one_error_line(res.stderr)
    assert "bench extra" in line and "pip install 'mpcarm[bench]'" in line


def test_study_scheduler_without_dask_says_so(tmp_path: Path) -> None:
    res = _without(("distributed",), "solvers_bench", "study", "constrained-vs-unconstrained", "--quick",
                   "--scheduler", "tcp://127.0.0.1:1", "--out", str(tmp_path / "s"))
    assert res.returncode == 2, res.stderr
    assert "missing: distributed" in _one_error_line(res.stderr)


def test_study_with_an_unreachable_scheduler_is_one_line(tmp_path: Path, capsys) -> None:
    pytest.importorskip("distributed")
    import dask

    from solvers_bench.__main__ import main as bench_main

    with socket.socket() as s:  # a port nothing listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    with dask.config.set({"distributed.comm.timeouts.connect": "1s"}):
        code = bench_main(["study", "constrained-vs-unconstrained", "--quick", "--scheduler", f"tcp://127.0.0.1:{port}",
                           "--out", str(tmp_path / "s")])
    assert code == 2
    line = _one_error_line(capsys.readouterr().err)
    assert f"127.0.0.1:{port}" in line and "Dask scheduler" in line


def test_in_problem_is_a_no_op_without_a_file() -> None:
    e = MpcarmError("x")
    assert e.in_problem(None, "mpc.solver") is e and str(e) == "x"


def test_arm_file_errors_name_the_arm_file_once(tmp_path: Path) -> None:
    arm = _file(tmp_path, "mass = 1\n", "arm.toml")
    p = _file(tmp_path, TINY.replace('name = "tiny"', 'name = "tiny"\n[arm]\nfile = "arm.toml"'))
    with pytest.raises(ProblemFileError) as info:
        load_problem(p)
    assert info.value.key == "arm.file" and str(info.value).startswith(f"{p}: arm.file: {arm}: mass: ")
    p.write_text(TINY.replace('name = "tiny"', 'name = "tiny"\n[arm]\nfile = "none.toml"'))
    with pytest.raises(ProblemFileError) as info:
        load_problem(p)
    assert str(info.value).startswith(f"{p}: arm.file: no such arm file: ")
    assert str(info.value).count(str(tmp_path / "none.toml")) == 1
