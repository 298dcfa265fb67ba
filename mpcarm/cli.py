"""Command line of mpcarm: ``mpcarm run PROBLEM``, ``mpcarm view RESULT_DIR``.

``mpcarm run PROBLEM [--solver S] [--formulation F] [--horizon N] [--out DIR] [--format png,svg,pdf] [--force]
[--no-view] [--report] [--debug]`` loads a problem file (:func:`mpcarm.problem.load_problem`), runs the
closed loop (:func:`mpcarm.simulation.simulate`), prints a summary table and writes ``result.npz``,
``summary.json``, ``fig6.png`` (and ``fig6.svg``, ``fig6.pdf`` with ``--format``) and ``view.html``
(the motion in 3-D, :mod:`mpcarm.report.view`; not with ``--no-view``) into ``DIR`` (default
``runs/<problem name>``). Without meshcat (the ``view`` extra) the run writes no ``view.html`` and
says so in one warning line. ``--report`` also writes ``report.html``: the summary table, Fig. 6 and
the view on one self-contained page (:mod:`mpcarm.report.run_report`).

``mpcarm view RESULT_DIR [--problem FILE] [--out FILE]`` writes ``view.html`` of an earlier run from
its folder: the arm is rebuilt from the problem file ``summary.json`` names (``--problem`` overrides it).
When the folder has a ``report.html`` and the view goes to the folder's ``view.html``, the report is
rewritten with the new view.

Exit codes
----------
0
    Success (also ``--help`` and ``--version``).
1
    The run failed on an unexpected error: one line ``error: run failed: ...``.
2
    A user error: a bad command line, a missing or invalid problem file, an unknown
    solver, an unreachable path, an output folder that is not empty (without
    ``--force``); any :class:`mpcarm.MpcarmError`. One line ``error: <message>``.
3
    The run diverged and stopped (:mod:`mpcarm.simulation.divergence`): its files are written
    and one line ``warning: the run diverged ...`` says when and why.
130
    Interrupted (Ctrl-C).

Errors never print a traceback unless ``--debug`` is given, which re-raises them. mpcarm's
warnings (:class:`mpcarm.MpcarmWarning`: a poor QP formulation, a reference segment planned with
less than its torque margin) print one line ``warning: <message>`` each; the run goes on.
"""

from __future__ import annotations

import argparse
import io
import json
import re
import sys
import warnings
from collections.abc import Sequence
from pathlib import Path
from typing import Any, NoReturn, TextIO

from mpcarm import __version__
from mpcarm._validate import HORIZON_MAX, horizon
from mpcarm.exceptions import MpcarmError, MpcarmWarning

PROG = "mpcarm"

OUTPUT_FILES = ("result.npz", "summary.json", "fig6.png", "view.html", "report.html")
"""Files ``mpcarm run`` writes into its output folder (``report.html`` with ``--report``)."""


class UsageError(MpcarmError):
    """A user error found by the command line itself (arguments, output folder)."""


class _Parser(argparse.ArgumentParser):
    """An argument parser that raises :class:`UsageError` instead of printing usage."""

    def error(self, message: str) -> NoReturn:
        raise UsageError(f"{message} (see '{self.prog} --help')")


def _horizon(text: str) -> int:
    """``--horizon``: an integer in 1..1000 (:func:`mpcarm._validate.horizon`, as ``mpc.horizon``)."""
    try:
        return horizon("--horizon", int(text))
    except ValueError:  # not an integer, or ParameterError (a ValueError): out of range
        raise argparse.ArgumentTypeError(f"must be an integer in [1, {HORIZON_MAX}], got {text!r}") from None


def _formats(text: str) -> tuple[str, ...]:
    """``--format``: comma-separated figure formats out of png, svg, pdf."""
    from mpcarm.report.figure6 import FORMATS

    names = tuple(dict.fromkeys(x.strip().lower() for x in text.split(",") if x.strip()))
    bad = [x for x in names if x not in FORMATS]
    if bad or not names:
        raise argparse.ArgumentTypeError(f"must be one or more of {', '.join(FORMATS)} (comma-separated), got {text!r}")
    return names


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of ``mpcarm``.

    Returns
    -------
    argparse.ArgumentParser
    """
    parser = _Parser(
        prog=PROG,
        description="Model predictive control of robot arms (the paper's 5-DOF arm, or any URDF arm) posed as "
                    "convex optimisation.",
    )
    parser.add_argument("--version", action="version", version=f"{PROG} {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    run = sub.add_parser(
        "run",
        help="run the closed loop of a problem file",
        description="Run the closed loop of a problem file; write result.npz, summary.json "
                    "and fig6.png (or the fig6.* of --format) into the output folder.",
    )
    run.add_argument("problem", metavar="PROBLEM", help="problem file (TOML)")
    run.add_argument("--solver", metavar="S", default=None,
                     help="solver backend (overrides the problem's mpc.solver)")
    run.add_argument("--formulation", choices=("auto", "condensed", "sparse"), default=None,
                     help="QP formulation of a constrained solver (overrides the problem's mpc.formulation)")
    run.add_argument("--horizon", metavar="N", type=_horizon, default=None,
                     help="prediction horizon (overrides the problem's mpc.horizon)")
    run.add_argument("--out", metavar="DIR", default=None,
                     help="output folder (default: runs/<problem name>)")
    run.add_argument("--format", metavar="F[,F]", type=_formats, default=("png",), dest="formats",
                     help="figure formats, comma-separated: png (default), svg, pdf (vector); one fig6.<F> each")
    run.add_argument("--force", action="store_true",
                     help="write into DIR even if it is not empty (overwrites the run's files)")
    run.add_argument("--no-view", action="store_false", dest="view",
                     help="do not write view.html (the motion in 3-D)")
    run.add_argument("--report", action="store_true",
                     help="also write report.html: the summary table, Fig. 6 and the 3-D view on one "
                          "self-contained page")
    run.add_argument("--debug", action="store_true",
                     help="show the traceback of an error instead of a one-line message")
    view = sub.add_parser(
        "view",
        help="write view.html of a run from its result folder",
        description="Write view.html (the run's motion in 3-D, a self-contained page) from a folder that "
                    "'mpcarm run' wrote (result.npz, summary.json); the arm comes from the problem file the "
                    "summary names.",
    )
    view.add_argument("result_dir", metavar="RESULT_DIR", help="a run's output folder")
    view.add_argument("--problem", metavar="FILE", default=None,
                      help="the problem file (default: the one summary.json names)")
    view.add_argument("--out", metavar="FILE", default=None, help="the page to write (default: RESULT_DIR/view.html)")
    view.add_argument("--debug", action="store_true",
                      help="show the traceback of an error instead of a one-line message")
    return parser


# -- output folder ---------------------------------------------------------------------
def _slug(name: str) -> str:
    """A folder name made from a problem name."""
    slug = re.sub(r"[^A-Za-z0-9._-]+", "_", name).strip("._")
    return slug or "run"


def check_output_dir(out: Path, force: bool) -> None:
    """Refuse an output folder that is a file, or not empty without ``force``.

    Parameters
    ----------
    out : pathlib.Path
        The folder (it may not exist yet).
    force : bool
        Allow a non-empty folder (the run's files in it are overwritten).

    Raises
    ------
    UsageError
        ``out`` exists and is not a folder, or is a non-empty folder and ``force`` is
        false.
    """
    if not out.exists():
        return
    if not out.is_dir():
        raise UsageError(f"output path {out} exists and is not a folder")
    if force:
        return
    entries = sorted(p.name for p in out.iterdir())
    if entries:
        shown = ", ".join(entries[:3]) + (", ..." if len(entries) > 3 else "")
        raise UsageError(
            f"output folder {out} is not empty (holds {shown}); "
            "use --force to overwrite it or --out to choose another"
        )


# -- summary ---------------------------------------------------------------------------
def _g(value: Any, digits: int = 3) -> str:
    return f"{float(value):.{digits}g}"


def _limit(excess: Any, unit: str, what: str) -> str:
    excess = float(excess)
    if excess > 0.0:
        return f"EXCEEDED by {_g(excess)} {unit} ({what})"
    return f"within (margin {_g(-excess)} {unit})"


def divergence_text(diverged: dict[str, Any]) -> str:
    """One line for ``summary()["diverged"]``: when the run stopped, and why."""
    return f"at step {diverged['step']} (t = {diverged['t_s']:g} s), stopped there: {diverged['reason']}"


def summary_rows(summary: dict[str, Any]) -> list[tuple[str, str]]:
    """The rows of the run's summary table: (label, value), as ``mpcarm run`` prints them.

    The one source of the summary's text: :func:`format_summary` aligns these rows for the terminal,
    ``report.html`` (:mod:`mpcarm.report.run_report`) shows them as a table.

    Parameters
    ----------
    summary : dict
        :meth:`mpcarm.simulation.SimulationResult.summary` (or ``summary.json`` read back). Missing
        keys are skipped.

    Returns
    -------
    list of (str, str)
    """
    s = summary
    rows: list[tuple[str, str]] = []

    def add(label: str, *keys: str, fmt: Any = None) -> None:
        if all(k in s for k in keys):
            values = [s[k] for k in keys]
            rows.append((label, fmt(*values) if fmt else " ".join(str(v) for v in values)))

    add("robot", "robot", "joints", fmt=lambda r, n: f"{r} ({n} joints)")
    add("plant", "plant", fmt=lambda p: {"rk4": "the model's dynamics, RK4",
                                          "mujoco": "MuJoCo (its own physics and integrator)"}.get(p, p))
    add("solver", "solver")
    add("formulation", "formulation")
    add("horizon N", "horizon")
    add("Ts", "Ts", fmt=lambda v: f"{v:g} s")
    add("controlled point", "point")
    add("payload", "payload_kg", "controller_payload_kg",
        fmt=lambda p, c: f"{p:g} kg (controller model {c:g} kg)")
    add("steps", "steps", "duration_s", fmt=lambda k, d: f"{k} ({d:g} s simulated)")
    if s.get("diverged"):
        rows.append(("diverged", divergence_text(s["diverged"])))
    add("reference timing", "time_law", "planned_duration_s", "path_limits_duration_s", "planning_s",
        fmt=lambda law, d, d0, t: f"{law} law: {_g(d)} s (path limits alone: {_g(d0)} s; planned in {_g(t)} s)")
    for note in s.get("planner_warnings") or ():
        rows.append(("reduced torque margin", f"segment {note['segment']}, joint {note['joint']}: "
                     f"{_g(note['margin_Nm'])} N m (planned within {_g(note['bound_Nm'], 4)} of "
                     f"tau_max {_g(note['tau_max_Nm'], 4)} N m; gravity {_g(note['gravity_Nm'], 4)} N m)"))
    add("Cartesian error RMS", "cartesian_rms_mm", fmt=lambda v: f"{_g(v)} mm")
    add("Cartesian error max", "cartesian_max_mm", fmt=lambda v: f"{_g(v)} mm")
    if s.get("orientation_rms_mrad") is not None:
        add("orientation error", "orientation_rms_mrad", "orientation_max_mrad",
            fmt=lambda r, m: f"RMS {_g(r)} mrad, max {_g(m)} mrad")
    add("path deviation", "path_deviation_max_mm", "path_deviation_rms_mm",
        fmt=lambda m, r: f"max {_g(m)} mm, RMS {_g(r)} mm (from the geometric path)")
    add("end error", "end_error_mm", fmt=lambda v: f"{_g(v)} mm (from the path's end)")
    add("joint error RMS", "joint_rms_rad", fmt=lambda v: f"{_g(v)} rad")
    add("joint error max", "joint_max_rad", fmt=lambda v: f"{_g(v)} rad")
    add("max |tau| per joint", "max_abs_tau",
        fmt=lambda v: ", ".join(_g(x) for x in v) + " N m")
    add("torque limit", "tau_limit_excess", fmt=lambda v: _limit(v, "N m", "planned, saturated"))
    add("speed limit", "qd_limit_excess", fmt=lambda v: _limit(v, "rad/s", "plant"))
    add("position limit", "q_limit_excess", fmt=lambda v: _limit(v, "rad", "plant"))
    if s.get("du_limit_excess") is not None:
        add("rate limit", "du_limit_excess", fmt=lambda v: _limit(v, "rad/s^2 per step", "applied moves"))
    if isinstance(s.get("task_clearance_min_mm"), dict):
        bound = s.get("task_bound_s") or {}
        rows.append(("task clearance (least)", "; ".join(
            f"{name} {_g(mm)} mm" + (f" (bound {_g(bound[name])} s)" if bound.get(name) else "")
            for name, mm in s["task_clearance_min_mm"].items()) + " (negative: inside)"))
    if isinstance(s.get("soft_limit_bends"), list):
        bends = s["soft_limit_bends"]
        text = "; ".join(f"{b['group']} joint {b['joint']} by {_g(b['max_excess'])} {b['unit']} for "
                         f"{_g(b['duration_s'])} s from {_g(b['first_s'])} s" for b in bends) or "none"
        if isinstance(s.get("soft_steps"), dict) and s.get("soft_mode") == "exact":
            st = s["soft_steps"]
            text += f" (steps held by the hard version {st['held']}, bent {st['bent']})"
        rows.append(("soft limits bent", text))
    if isinstance(s.get("step_ms"), dict):
        st = s["step_ms"]
        text = ", ".join(f"{k} {_g(st[k])}" for k in ("median", "p99", "max") if k in st) + " ms"
        if "deadline_misses" in s and "Ts" in s:
            text += f" ({s['deadline_misses']} steps over Ts = {_g(float(s['Ts']) * 1e3)} ms)"
        rows.append(("controller step time", text))
    add("preparation", "prepare_s",
        fmt=lambda v: f"{_g(v)} s before the first step (kernels compiled or loaded; not in the step times)"
        if v else "none (the kernels compiled in the steps that first reached them)")
    add("fallbacks", "fallbacks")
    add("inaccurate solves", "inaccurate",
        fmt=lambda v: f"{v} (solver said solved_inaccurate; used, since within the KKT check of docs/simulation.md)"
        if v else "0")
    if s.get("deadline_stops"):
        add("deadline stops", "deadline_stops",
            fmt=lambda v: f"{v} (of the inaccurate solves: stopped by the time budget, the best feasible iterate used)")
    if isinstance(s.get("statuses"), dict):
        rows.append(("statuses", ", ".join(f"{k} {v}" for k, v in s["statuses"].items())))
    add("wall time", "wall_time_s", fmt=lambda v: f"{v:.2f} s")
    return rows


def format_summary(summary: dict[str, Any], files: dict[str, Path] | None = None) -> str:
    """A readable, aligned table of the key numbers of a run (:func:`summary_rows`).

    Parameters
    ----------
    summary : dict
        :meth:`mpcarm.simulation.SimulationResult.summary`. Missing keys are skipped.
    files : dict of str to pathlib.Path, optional
        Written files by label, listed under the table.

    Returns
    -------
    str
        The table (no trailing newline).
    """
    s = summary
    rows = summary_rows(summary)
    width = max((len(label) for label, _ in rows), default=0)
    head = f"run '{s.get('problem', '?')}'"
    lines = [head, "-" * len(head)]
    lines += [f"  {label:<{width}}  {value}" for label, value in rows]
    if files:
        fw = max(len(k) for k in files)
        lines += ["", "files"]
        lines += [f"  {label:<{fw}}  {path}" for label, path in files.items()]
    return "\n".join(lines)


# -- commands --------------------------------------------------------------------------
def run_command(
    problem_file: str | Path,
    *,
    solver: str | None = None,
    horizon: int | None = None,
    formulation: str | None = None,
    out: str | Path | None = None,
    force: bool = False,
    stdout: TextIO | None = None,
    formats: Sequence[str] = ("png",),
    view: bool = True,
    report: bool = False,
) -> dict[str, Path]:
    """Load, simulate, save and summarise one problem (the body of ``mpcarm run``).

    Parameters
    ----------
    problem_file : str or pathlib.Path
        Problem file (TOML).
    solver : str, optional
        Overrides the problem's solver.
    horizon : int, optional
        Overrides the problem's horizon.
    formulation : str, optional
        Overrides the problem's QP formulation ("auto", "condensed", "sparse").
    out : str or pathlib.Path, optional
        Output folder; default ``runs/<problem name>`` under the working directory.
    force : bool
        Write into a non-empty output folder.
    stdout : file, optional
        Where the summary goes (default ``sys.stdout``).
    formats : sequence of str
        Figure formats (``png``, ``svg``, ``pdf``): one ``fig6.<format>`` each.
    view : bool
        Write ``view.html`` (:func:`mpcarm.report.view.write_view`); if it cannot be written
        (meshcat missing, a mesh file missing), a :class:`~mpcarm.MpcarmWarning` says why and the
        run goes on.
    report : bool
        Also write ``report.html`` (:func:`mpcarm.report.run_report.write_run_report`): the rows of the
        printed summary (:func:`summary_rows`), Fig. 6 as a PNG inside the page (drawn in memory when
        ``formats`` has no ``png``) and the view (or why there is none).

    Returns
    -------
    dict of str to pathlib.Path
        The written files (absolute paths) by name: ``result.npz``, ``summary.json``,
        ``fig6.png`` (or the ``fig6.*`` of ``formats``), ``view.html``, ``report.html``.

    Raises
    ------
    MpcarmError
        A user error (see the module docstring); nothing is written then.
    """
    from mpcarm.problem import load_problem
    from mpcarm.report.figure6 import figure6, figure_format, save_figure6
    from mpcarm.simulation import simulate

    stream = sys.stdout if stdout is None else stdout
    for f in formats:
        figure_format(f"fig6.{f}")  # an unknown format fails before the run
    problem = load_problem(problem_file)
    out_dir = Path(out) if out is not None else Path("runs") / _slug(problem.name)
    check_output_dir(out_dir, force)
    result = simulate(problem, solver=solver, horizon=horizon, formulation=formulation)
    out_dir.mkdir(parents=True, exist_ok=True)
    npz, summ = result.save(out_dir)
    drawn = figure6(result)
    figs = [save_figure6(result, out_dir / f"fig6.{f}", figure=drawn) for f in formats]
    files = {p.name: p.resolve() for p in (npz, summ, *figs)}
    from mpcarm.report.view import VIEW_FILE

    view_note = "The view was skipped (mpcarm run --no-view); 'mpcarm view RESULT_DIR' writes it later."
    if view:
        from mpcarm.report.view import ViewUnavailable, write_view

        try:
            files[VIEW_FILE] = write_view(result, out_dir / VIEW_FILE).resolve()
        except ViewUnavailable as exc:
            warnings.warn(f"{VIEW_FILE} not written: {exc}", MpcarmWarning, stacklevel=2)
            view_note = f"The view was not written: {exc}."
    summary = result.summary()
    if report:
        from mpcarm.report.figure6 import DPI
        from mpcarm.report.run_report import REPORT_FILE, write_run_report

        png = files.get("fig6.png")
        if png is not None:
            figure = png.read_bytes()
        else:  # --format without png: the page's PNG drawn in memory
            buf = io.BytesIO()
            drawn.savefig(buf, format="png", dpi=DPI)
            figure = buf.getvalue()
        files[REPORT_FILE] = write_run_report(
            out_dir / REPORT_FILE, summary, summary_rows(summary), figure=figure, view=files.get(VIEW_FILE),
            view_note=view_note, files=list(files)).resolve()
    print(format_summary(summary, files), file=stream)
    return files


def view_command(result_dir: str | Path, *, problem: str | Path | None = None, out: str | Path | None = None,
                 stdout: TextIO | None = None) -> Path:
    """Write ``view.html`` of a run from its result folder (the body of ``mpcarm view``).

    Parameters
    ----------
    result_dir : str or pathlib.Path
        A folder ``mpcarm run`` wrote.
    problem : str or pathlib.Path, optional
        The problem file; default the one ``summary.json`` names (``problem_file``).
    out : str or pathlib.Path, optional
        The page; default ``result_dir/view.html``.
    stdout : file, optional
        Where the written file's name goes (default ``sys.stdout``).

    Returns
    -------
    pathlib.Path
        The page (absolute).

    The folder's ``report.html``, if it has one, is rewritten with the new view when the view goes to
    the folder's ``view.html`` (:func:`mpcarm.report.run_report.rewrite_run_report`).

    Raises
    ------
    MpcarmError
        Not a result folder, no problem file, meshcat missing (:class:`mpcarm.report.view.ViewUnavailable`).
    """
    from mpcarm.report.run_report import rewrite_run_report
    from mpcarm.report.view import VIEW_FILE, load_run, write_view

    folder = Path(result_dir)
    if not folder.is_dir():
        raise UsageError(f"no such result folder: {folder}")
    target = Path(out) if out is not None else folder / VIEW_FILE
    stream = sys.stdout if stdout is None else stdout
    path = write_view(load_run(folder, problem), target).resolve()
    print(f"wrote {path}", file=stream)
    if path == (folder / VIEW_FILE).resolve():
        page = rewrite_run_report(folder, summary_rows)
        if page is not None:
            print(f"wrote {page.resolve()}", file=stream)
    return path


def _one_line(exc: BaseException) -> str:
    text = " ".join(str(exc).split("\n")).strip()
    return text or type(exc).__name__


def _error(message: str) -> None:
    print(f"error: {message}", file=sys.stderr)


def _one_line_warnings(show: Any) -> Any:
    """``warnings.showwarning`` that prints mpcarm's warnings (MpcarmWarning) as one line (others as before)."""

    def showwarning(message, category, filename, lineno, file=None, line=None) -> None:  # noqa: ANN001
        if issubclass(category, MpcarmWarning):
            print(f"warning: {message}", file=sys.stderr)
        else:
            show(message, category, filename, lineno, file, line)

    return showwarning


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``mpcarm`` console script.

    Parameters
    ----------
    argv : sequence of str, optional
        Arguments without the program name (default ``sys.argv[1:]``).

    Returns
    -------
    int
        Exit code: 0 finished run, 1 failed run, 2 user error, 3 run stopped because it diverged
        (its files are written), 130 interrupted.
    """
    args_list = list(sys.argv[1:] if argv is None else argv)
    debug = "--debug" in args_list
    parser = build_parser()
    try:
        try:
            args = parser.parse_args(args_list)
        except SystemExit as exc:  # --help, --version
            return exc.code if isinstance(exc.code, int) else 0
        if args.command is None:
            raise UsageError(f"missing command, e.g. '{PROG} run PROBLEM' (see '{PROG} --help')")
        if args.command == "view":
            view_command(args.result_dir, problem=args.problem, out=args.out)
            return 0
        with warnings.catch_warnings():
            warnings.simplefilter("always", MpcarmWarning)  # each of this run's, even if an earlier run issued it
            warnings.showwarning = _one_line_warnings(warnings.showwarning)
            files = run_command(args.problem, solver=args.solver, horizon=args.horizon,
                                formulation=args.formulation, out=args.out, force=args.force, formats=args.formats,
                                view=args.view, report=args.report)
        diverged = json.loads(files["summary.json"].read_text()).get("diverged")
        if diverged:
            print(f"warning: the run diverged {divergence_text(diverged)}", file=sys.stderr)
            return 3
        return 0
    except KeyboardInterrupt:
        if debug:
            raise
        _error("interrupted")
        return 130
    except MpcarmError as exc:
        if debug:
            raise
        _error(_one_line(exc))
        return 2
    except OSError as exc:  # a file that cannot be read or written
        if debug:
            raise
        where = f"{exc.filename}: " if exc.filename else ""
        _error(f"{where}{exc.strerror or _one_line(exc)}")
        return 2
    except Exception as exc:
        if debug:
            raise
        _error(f"run failed: {type(exc).__name__}: {_one_line(exc)} (rerun with --debug for the traceback)")
        return 1


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
