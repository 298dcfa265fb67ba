"""The ``mpcarm`` command line: real runs, in process and as a subprocess."""

from __future__ import annotations

import contextlib
import io
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

import mpcarm
from mpcarm.cli import main
from mpcarm.exceptions import ProblemFileError

ROOT = Path(__file__).resolve().parents[1]
DEMO = ROOT / "problems" / "paper_demo.toml"
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
SUMMARY_KEYS = {
    "solver", "horizon", "Ts", "cartesian_rms_mm", "cartesian_max_mm", "joint_rms_rad",
    "joint_max_rad", "max_abs_tau", "tau_limit_excess", "qd_limit_excess", "q_limit_excess",
    "step_ms", "fallbacks",
}

# A very short run (one 1 cm line, short holds): about 60 steps, well under a second.
TINY = """\
name = "tiny"

[path]
point = "T"
start = [0.45, -0.15, 0.45, -0.3, 0.0]
hold_start = 0.02
hold_end = 0.05

[[path.segments]]
type = "line"
to = [0.45, -0.14, 0.45, -0.3, 0.0]

[path.limits]
v_max = 0.08
a_max = 0.3
j_max = 3.0

[mpc]
Ts = 0.01
horizon = {horizon}
"""


def tiny_problem(folder: Path, horizon: str = "5", extra: str = "") -> Path:
    path = folder / "tiny.toml"
    path.write_text(TINY.replace("{horizon}", horizon) + extra)
    return path


def error_lines(err: str) -> list[str]:
    lines = err.splitlines()
    assert len(lines) == 1, err
    assert lines[0].startswith("error: "), err
    assert "Traceback" not in err
    return lines


@pytest.fixture(scope="module")
def demo_run(tmp_path_factory: pytest.TempPathFactory) -> tuple[int, Path, str]:
    """``mpcarm run problems/paper_demo.toml --horizon 10`` into a fresh folder."""
    out = tmp_path_factory.mktemp("cli") / "demo"
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        code = main(["run", str(DEMO), "--horizon", "10", "--out", str(out)])
    return code, out, buf.getvalue()


def test_run_writes_result_summary_and_figure(demo_run: tuple[int, Path, str]) -> None:
    code, out, stdout = demo_run
    assert code == 0
    assert sorted(p.name for p in out.iterdir()) == ["fig6.png", "result.npz", "summary.json", "view.html"]
    summary = json.loads((out / "summary.json").read_text())
    assert summary["problem_file"] == str(DEMO.resolve())
    assert SUMMARY_KEYS <= set(summary)
    assert summary["horizon"] == 10
    assert summary["solver"] == "qr"
    assert set(summary["step_ms"]) >= {"median", "p99", "max"}
    png = (out / "fig6.png").read_bytes()
    assert png.startswith(PNG_MAGIC)
    assert len(png) > 10_000
    assert (out / "result.npz").read_bytes()[:2] == b"PK"  # a zip archive
    # The printed table has the key numbers and the written files.
    assert "Cartesian error RMS" in stdout
    assert "horizon N" in stdout
    for name in ("result.npz", "summary.json", "fig6.png", "view.html"):
        assert str((out / name).resolve()) in stdout


def test_refuses_non_empty_output_folder(demo_run: tuple[int, Path, str], capsys) -> None:
    _, out, _ = demo_run
    before = {p.name: p.stat().st_mtime_ns for p in out.iterdir()}
    code = main(["run", str(DEMO), "--horizon", "10", "--out", str(out)])
    assert code == 2
    captured = capsys.readouterr()
    (line,) = error_lines(captured.err)
    assert "not empty" in line and "--force" in line
    assert captured.out == ""
    assert {p.name: p.stat().st_mtime_ns for p in out.iterdir()} == before


def test_force_overwrites_non_empty_folder(tmp_path: Path, capsys) -> None:
    problem = tiny_problem(tmp_path)
    out = tmp_path / "out"
    out.mkdir()
    (out / "notes.txt").write_text("kept\n")
    assert main(["run", str(problem), "--out", str(out)]) == 2
    error_lines(capsys.readouterr().err)
    assert main(["run", str(problem), "--out", str(out), "--force"]) == 0
    captured = capsys.readouterr()
    assert captured.err == ""
    assert {"result.npz", "summary.json", "fig6.png", "view.html", "notes.txt"} == {p.name for p in out.iterdir()}
    assert (out / "notes.txt").read_text() == "kept\n"  # --force overwrites only the run's files
    # Again: our own files are replaced, no temporary files are left behind.
    assert main(["run", str(problem), "--out", str(out), "--force", "--horizon", "6"]) == 0
    assert json.loads((out / "summary.json").read_text())["horizon"] == 6
    assert {p.name for p in out.iterdir()} == {"result.npz", "summary.json", "fig6.png", "view.html", "notes.txt"}


def test_default_output_folder_is_runs_problem_name(tmp_path: Path, monkeypatch, capsys) -> None:
    problem = tiny_problem(tmp_path)
    monkeypatch.chdir(tmp_path)
    assert main(["run", str(problem)]) == 0
    out = tmp_path / "runs" / "tiny"
    assert {p.name for p in out.iterdir()} == {"result.npz", "summary.json", "fig6.png", "view.html"}
    assert str(out / "fig6.png") in capsys.readouterr().out


def test_missing_problem_file(tmp_path: Path, capsys) -> None:
    missing = tmp_path / "nope.toml"
    assert main(["run", str(missing), "--out", str(tmp_path / "out")]) == 2
    (line,) = error_lines(capsys.readouterr().err)
    assert "nope.toml" in line
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize(
    ("horizon", "extra", "key"),
    [
        ("5", "horizonn = 3\n", "mpc.horizonn"),
        ("-3", "", "mpc.horizon"),
        ("5", "\n[simulation]\npayload = -1.0\n", "simulation.payload"),
    ],
)
def test_invalid_problem_file_names_the_key(tmp_path: Path, capsys, horizon: str, extra: str,
                                            key: str) -> None:
    problem = tiny_problem(tmp_path, horizon=horizon, extra=extra)
    assert main(["run", str(problem), "--out", str(tmp_path / "out")]) == 2
    (line,) = error_lines(capsys.readouterr().err)
    assert key in line
    assert not (tmp_path / "out").exists()


def test_not_toml(tmp_path: Path, capsys) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text("name = [unclosed\n")
    assert main(["run", str(bad)]) == 2
    (line,) = error_lines(capsys.readouterr().err)
    assert "TOML" in line


def test_unknown_solver(tmp_path: Path, capsys) -> None:
    problem = tiny_problem(tmp_path)
    out = tmp_path / "out"
    assert main(["run", str(problem), "--solver", "no-such-solver", "--out", str(out)]) == 2
    (line,) = error_lines(capsys.readouterr().err)
    assert "no-such-solver" in line
    assert not out.exists()


@pytest.mark.parametrize("value", ["0", "-3", "ten", "2000"])
def test_bad_horizon_option(tmp_path: Path, capsys, value: str) -> None:
    problem = tiny_problem(tmp_path)
    assert main(["run", str(problem), "--horizon", value, "--out", str(tmp_path / "out")]) == 2
    (line,) = error_lines(capsys.readouterr().err)
    assert "horizon" in line


def test_output_path_is_a_file(tmp_path: Path, capsys) -> None:
    problem = tiny_problem(tmp_path)
    target = tmp_path / "file.txt"
    target.write_text("x")
    assert main(["run", str(problem), "--out", str(target)]) == 2
    (line,) = error_lines(capsys.readouterr().err)
    assert "not a folder" in line


def test_usage_errors_are_one_line(capsys) -> None:
    for argv in ([], ["run"], ["frobnicate"], ["run", "x.toml", "--bogus"]):
        assert main(argv) == 2
        error_lines(capsys.readouterr().err)


def test_debug_reraises(tmp_path: Path) -> None:
    with pytest.raises(ProblemFileError):
        main(["run", str(tmp_path / "nope.toml"), "--debug"])


def test_version_and_help(capsys) -> None:
    assert main(["--version"]) == 0
    assert mpcarm.__version__ in capsys.readouterr().out
    assert main(["run", "--help"]) == 0
    assert "--force" in capsys.readouterr().out


def test_demo_entry_points_at_the_shipped_problem() -> None:
    from mpcarm import demo

    assert demo.DEMO_PROBLEM == DEMO
    assert demo.DEMO_PROBLEM.is_file()
    assert demo.DEMO_OUT == Path("runs") / "paper_demo"
    assert demo.ROBOT_PROBLEM == ROOT / "problems" / "ur5_pick_place.toml" and demo.ROBOT_PROBLEM.is_file()
    assert demo.ROBOT_OUT == Path("runs") / "ur5_pick_place"


def test_module_entry_point_subprocess(tmp_path: Path) -> None:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(p for p in (str(ROOT), env.get("PYTHONPATH", "")) if p)
    proc = subprocess.run(
        [sys.executable, "-m", "mpcarm", "run", "nonexistent.toml"],
        cwd=tmp_path, env=env, capture_output=True, text=True, timeout=120,
    )
    assert proc.returncode == 2
    assert proc.stdout == ""
    (line,) = error_lines(proc.stderr)
    assert "nonexistent.toml" in line
    assert not (tmp_path / "runs").exists()


def test_run_with_a_constrained_solver_and_formulation(tmp_path, capsys):
    from mpcarm.cli import main as cli_main

    problem = Path(__file__).resolve().parents[1] / "problems" / "limits_fast_move.toml"
    code = cli_main(["run", str(problem), "--solver", "qpsolvers:daqp", "--formulation", "condensed",
                     "--horizon", "8", "--out", str(tmp_path / "fm")])
    out = capsys.readouterr().out
    assert code == 0
    summary = json.loads((tmp_path / "fm" / "summary.json").read_text())
    assert summary["solver"] == "qpsolvers:daqp" and summary["formulation"] == "condensed"
    assert summary["tau_limit_excess"] <= 1e-6
    assert "formulation" in out


def test_a_known_poor_formulation_is_one_warning_line(tmp_path, capsys):
    from mpcarm.cli import main as cli_main

    problem = tmp_path / "tiny.toml"
    problem.write_text(TINY.format(horizon=3))
    code = cli_main(["run", str(problem), "--solver", "qpsolvers:highs", "--formulation", "sparse",
                     "--out", str(tmp_path / "hs")])
    err = capsys.readouterr().err
    assert code == 0  # a warning, not an error: the run goes on (and records its fallbacks)
    lines = [line for line in err.splitlines() if line.strip()]
    warning_lines = [line for line in lines if line.startswith("warning: ")]
    assert len(warning_lines) == 1 and "qpsolvers:highs on the sparse formulation" in warning_lines[0]
    assert not any("FormulationWarning" in line or "warnings.warn" in line for line in lines)


def test_format_writes_vector_figures(tmp_path: Path) -> None:
    """``--format svg,pdf`` writes fig6.svg and fig6.pdf (and no PNG); a bad format is a one-line error."""
    out = tmp_path / "vec"
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        code = main(["run", str(tiny_problem(tmp_path)), "--out", str(out), "--format", "svg,pdf", "--no-view"])
    assert code == 0
    assert sorted(p.name for p in out.iterdir()) == ["fig6.pdf", "fig6.svg", "result.npz", "summary.json"]
    assert (out / "fig6.pdf").read_bytes().startswith(b"%PDF-") and b"<svg" in (out / "fig6.svg").read_bytes()
    assert str(out / "fig6.svg") in buf.getvalue()


def test_bad_format_is_a_user_error(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["run", str(tiny_problem(tmp_path)), "--out", str(tmp_path / "x"), "--format", "png,jpg"]) == 2
    assert "--format" in error_lines(capsys.readouterr().err)[0]
    assert not (tmp_path / "x").exists()


def _weak_joint2_problem(folder: Path, share: float) -> Path:
    """TINY with [limits] tau_max of joint 2 set so that its gravity peak on the line is ``share`` of it.

    The peak comes from the controller's model along the path (dense samples through the IK).
    """
    import numpy as np

    from mpcarm import Arm
    from mpcarm.problem import load_problem

    plain = tiny_problem(folder)
    problem = load_problem(plain)
    arm, geo = Arm(problem.controller_arm()), problem.path.geometry[0]
    q = arm.ik(geo.evaluate(np.linspace(0.0, geo.length, 501))[0], point=problem.path.point, s=problem.path.s)
    peak = np.abs(arm.inverse_dynamics_many(q, np.zeros_like(q), np.zeros_like(q))[:, 1]).max()
    tau = problem.arm.tau_max.copy()
    tau[1] = peak / share
    return tiny_problem(folder, extra="\n[limits]\ntau_max = [" + ", ".join(repr(float(x)) for x in tau) + "]\n")


def test_gravity_within_tau_max_but_above_the_margin_is_one_warning_line(tmp_path, capsys):
    problem = _weak_joint2_problem(tmp_path, 0.95)  # above limit_fraction 0.9 of tau_max, below tau_max
    code = main(["run", str(problem), "--out", str(tmp_path / "w")])
    captured = capsys.readouterr()
    assert code == 0  # a warning, not an error: the run goes on
    lines = [line for line in captured.err.splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith("warning: path segment 0, joint 2: "), captured.err
    assert "torque margin" in lines[0] and "Traceback" not in captured.err and "PlannerWarning" not in captured.err
    (entry,) = json.loads((tmp_path / "w" / "summary.json").read_text())["planner_warnings"]
    assert (entry["segment"], entry["joint"]) == (0, 2) and lines[0] == f"warning: {entry['message']}"
    assert "reduced torque margin" in captured.out  # the summary table shows it too


def test_gravity_above_tau_max_is_one_error_line(tmp_path, capsys):
    problem = _weak_joint2_problem(tmp_path, 1.05)  # gravity 5 % above tau_max: no speed can follow
    code = main(["run", str(problem), "--out", str(tmp_path / "e")])
    (line,) = error_lines(capsys.readouterr().err)
    assert code == 2 and not (tmp_path / "e").exists()
    assert line.startswith(f"error: {problem}: path.segments[0]: path segment 0") and "joint 2" in line
    assert "cannot hold this pose" in line and "[limits] tau_max" in line and 'time_law = "path"' in line


# -- view.html ----------------------------------------------------------------------------------
def test_view_subcommand_rebuilds_the_page_from_a_result_folder(demo_run: tuple[int, Path, str], tmp_path: Path,
                                                                capsys: pytest.CaptureFixture[str]) -> None:
    """``mpcarm view RESULT_DIR`` makes the same page as the run did, from result.npz and the problem file."""
    _, out, _ = demo_run
    page = tmp_path / "again.html"
    assert main(["view", str(out), "--out", str(page)]) == 0
    assert str(page.resolve()) in capsys.readouterr().out
    assert page.read_text() == (out / "view.html").read_text()
    # A moved result folder whose summary names a gone problem file: one line saying to give --problem.
    moved = tmp_path / "moved"
    moved.mkdir()
    (moved / "result.npz").write_bytes((out / "result.npz").read_bytes())
    summary = json.loads((out / "summary.json").read_text())
    (moved / "summary.json").write_text(json.dumps({**summary, "problem_file": str(tmp_path / "gone.toml")}))
    assert main(["view", str(moved)]) == 2
    (line,) = error_lines(capsys.readouterr().err)
    assert "gone.toml" in line and "--problem" in line
    assert main(["view", str(moved), "--problem", str(DEMO)]) == 0
    assert (moved / "view.html").read_text() == (out / "view.html").read_text()
    assert main(["view", str(tmp_path / "nothing")]) == 2
    assert "no such result folder" in error_lines(capsys.readouterr().err)[0]


def test_run_without_meshcat_writes_the_rest_and_warns(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                                       capsys: pytest.CaptureFixture[str]) -> None:
    from mpcarm.report import view

    monkeypatch.setattr(view, "available", lambda: False)
    out = tmp_path / "out"
    assert main(["run", str(tiny_problem(tmp_path)), "--out", str(out)]) == 0
    assert {p.name for p in out.iterdir()} == {"result.npz", "summary.json", "fig6.png"}
    err = capsys.readouterr().err.splitlines()
    assert len(err) == 1 and err[0].startswith("warning: view.html not written") and "mpcarm[view]" in err[0]


# -- report.html ---------------------------------------------------------------------------------
def _srcdoc(page: str) -> str | None:
    """The view a report embeds: its iframe's srcdoc, unescaped (None: no iframe)."""
    import html
    import re

    m = re.search(r'<iframe [^>]*srcdoc="([^"]*)"', page)
    return None if m is None else html.unescape(m.group(1))


def _embedded_png(page: str) -> bytes:
    import base64
    import re

    (data,) = re.findall(r'<img [^>]*src="data:image/png;base64,([A-Za-z0-9+/=]+)"', page)
    return base64.b64decode(data)


@pytest.fixture(scope="module")
def report_run(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, str]:
    """``mpcarm run tiny.toml --report`` (the shortest run: about 60 steps): its folder and what it printed."""
    folder = tmp_path_factory.mktemp("report")
    out = folder / "out"
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        assert main(["run", str(tiny_problem(folder)), "--report", "--out", str(out)]) == 0
    return out, buf.getvalue()


def test_run_report_holds_the_summary_figure_and_view(report_run: tuple[Path, str]) -> None:
    """report.html: every row of the printed summary, fig6.png inside it, view.html inside it; nothing external."""
    import html

    from browser_support import external_urls

    from mpcarm.cli import summary_rows

    out, printed = report_run
    assert sorted(p.name for p in out.iterdir()) == ["fig6.png", "report.html", "result.npz", "summary.json",
                                                      "view.html"]
    page = (out / "report.html").read_text()
    summary = json.loads((out / "summary.json").read_text())
    rows = summary_rows(summary)
    assert len(rows) > 15
    printed_rows = [line.strip() for line in printed.splitlines()]
    for label, value in rows:  # the facts the command line printed, in a table row each
        assert any(line.startswith(label) and line.endswith(value) for line in printed_rows), (label, value)
        assert f"<td>{html.escape(label)}</td><td>{html.escape(value)}</td>" in page
    assert str((out / "report.html").resolve()) in printed
    assert _embedded_png(page) == (out / "fig6.png").read_bytes()
    assert _srcdoc(page) == (out / "view.html").read_text()
    assert not external_urls(page)
    assert 'href="view.html"' in page and 'href="result.npz"' in page  # the run's files, relative


def test_run_report_without_view_says_so_and_draws_the_png(tmp_path: Path) -> None:
    """``--no-view --format svg --report``: no view.html, the page says the view was skipped; Fig. 6 still a PNG."""
    out = tmp_path / "out"
    with contextlib.redirect_stdout(io.StringIO()):
        assert main(["run", str(tiny_problem(tmp_path)), "--no-view", "--format", "svg", "--report",
                     "--out", str(out)]) == 0
    assert sorted(p.name for p in out.iterdir()) == ["fig6.svg", "report.html", "result.npz", "summary.json"]
    page = (out / "report.html").read_text()
    assert _srcdoc(page) is None and 'id="view-skipped"' in page and "--no-view" in page
    assert _embedded_png(page).startswith(PNG_MAGIC)
    # `mpcarm view` writes the view later, and the report then embeds it.
    with contextlib.redirect_stdout(io.StringIO()) as buf:
        assert main(["view", str(out)]) == 0
    assert str((out / "report.html").resolve()) in buf.getvalue()
    page = (out / "report.html").read_text()
    assert _srcdoc(page) == (out / "view.html").read_text() and 'id="view-skipped"' not in page


@pytest.mark.slow
def test_run_report_loads_in_chromium_within_1200_px(report_run: tuple[Path, str]) -> None:
    """In headless Chromium at 1200 px: the embedded view plays (it reports its scene drawn), the figure is
    decoded, and nothing passes the page's width."""
    from browser_support import assert_fits, chromium

    from mpcarm.report import browser

    page = report_run[0] / "report.html"
    with browser.HeadlessChromium(chromium(), width=1200, height=900) as b:
        b.open_page(page, "document.querySelector('iframe.view').contentWindow.mpcarmView.ready")
        assert_fits(b, page)
        img = b.evaluate("(function () { var i = document.querySelector('img'); "
                         "return [i.complete, i.naturalWidth, i.getBoundingClientRect().right]; })()")
        assert img[0] and img[1] > 500 and img[2] <= 1200
        frame = b.evaluate("document.querySelector('iframe.view').getBoundingClientRect().width")
        assert 600 < frame <= 1200
