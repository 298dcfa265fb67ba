"""``python -m solvers_bench.robots``: the shipped URDF robot problems with every solver, against their targets.

Runs the closed loop of each robot problem (``problems/*.toml`` whose ``[arm]`` names a ``robot`` or a
``urdf``) with each solver exactly as ``mpcarm run PROBLEM --solver S`` does, and reports from the
run's summary: the plant, the tool's position error (RMS and max, mm) and orientation error (RMS and
max, mrad), the end error after the hold, the largest limit excesses, the verdict against the
paper-grade targets (RMS <= 0.5 mm and max <= 2 mm where no limit binds; every hard limit kept), and
the controller's step time (median and p99, ms) with one BLAS thread.

Each (problem, solver) is run twice in the same process and the second run is reported: the first
one loads or compiles the solver's kernels for the robot's joint count (the riccati backend's are
compiled once per joint count and machine, about a minute, then read from numba's disk cache), which
would otherwise show as a few very long steps. The tracking figures of both runs are the same (the
runs are deterministic); only the times differ.

``python -m solvers_bench.robots [--problems a b] [--solvers s t] [--results DIR]``; in ``make results``.
"""

from __future__ import annotations

import argparse
import time
import tomllib
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from solvers_bench.results_md import add_results_options, command_line, write_result

ROOT = Path(__file__).resolve().parents[1]
SOLVERS = ("qr", "lqr", "daqp", "riccati", "clarabel", "osqp")
"""The solvers of issue #24's table: the paper's QR, the unconstrained LQR, and four QP backends."""
RMS_MM, MAX_MM = 0.5, 2.0
"""Paper-grade tracking targets where no limit binds (mm)."""
HARD_TOL = 1e-6
"""How far past a hard limit a run may go and still keep it (rad, rad/s, N m): solver tolerances."""
TASK_CLEARANCE_MM = -1.0
"""The least clearance (mm) a run must keep of its hard task-space constraints."""
_EXCESS = ("tau_limit_excess", "qd_limit_excess", "q_limit_excess")


def robot_problems(root: Path = ROOT) -> list[str]:
    """Names of the shipped problems whose arm is a URDF robot (``[arm] robot`` or ``urdf``)."""
    return sorted(p.stem for p in (root / "problems").glob("*.toml")
                  if {"robot", "urdf"} & set(tomllib.loads(p.read_text()).get("arm", {})))


def run_one(name: str, solver: str) -> dict[str, Any]:
    """The summary of ``problems/NAME.toml`` run with ``solver`` (the second of two runs, see the module)."""
    from threadpoolctl import threadpool_limits

    from mpcarm.problem import load_problem
    from mpcarm.simulation import simulate

    problem = load_problem(ROOT / "problems" / f"{name}.toml")
    with threadpool_limits(limits=1):
        reference = problem.make_reference(problem.controller_model())
        simulate(problem, solver=solver, reference=reference)  # loads or compiles the kernels
        summary = dict(simulate(problem, solver=solver, reference=reference).summary())
    summary["estimator"] = "off" if problem.estimator is None else problem.estimator.disturbance
    return summary


def _least_clearance(summary: Mapping[str, Any]) -> float | None:
    """The least clearance (mm) of the run's task-space constraints, None without any."""
    c = summary.get("task_clearance_min_mm")
    return min(c.values()) if c else None


def verdict(summary: Mapping[str, Any]) -> str:
    """``met`` or ``missed``: hard limits and task-space constraints kept, and the tracking targets where none binds.

    A task-space constraint is kept at a clearance of at least :data:`TASK_CLEARANCE_MM`; where one
    bound (``task_bound_s`` > 0) the controller traded tracking for clearance, so the tracking targets
    do not apply (the end error still shows that the goal was reached).
    """
    clearance = _least_clearance(summary)
    kept = all(summary[k] <= HARD_TOL for k in _EXCESS) and (clearance is None or clearance >= TASK_CLEARANCE_MM)
    binds = any(summary[k] > -1e-3 for k in _EXCESS) or any((summary.get("task_bound_s") or {}).values())
    tracks = binds or (summary["cartesian_rms_mm"] <= RMS_MM and summary["cartesian_max_mm"] <= MAX_MM)
    return "**met**" if kept and tracks and not summary["diverged"] else "**missed**"


def markdown(rows: Sequence[tuple[str, Mapping[str, Any]]]) -> str:
    """The results table of ``(problem name, summary)`` rows, with a note on what it shows."""
    lines = ["Each robot problem file run as `mpcarm run problems/NAME.toml --solver S` (the second of two runs "
             "in one process: see `solvers_bench/robots.py`); the figures are the run's `summary.json` "
             "(docs/simulation.md). Position error in mm, orientation error (the angle of the rotation from "
             "the reference's tool orientation to the arm's) in mrad. Limit excess is the largest "
             "`|x| - limit` over the run: negative, the limit was never reached. Targets: RMS <= "
             f"{RMS_MM:g} mm and max <= {MAX_MM:g} mm where no limit binds, every hard limit kept "
             f"(excess <= {HARD_TOL:g}), every hard task-space constraint kept (least clearance >= "
             f"{TASK_CLEARANCE_MM:g} mm; where one binds the tracking targets do not apply). Step time: the "
             "controller's whole step, one BLAS thread.", "",
             "| problem | robot, joints | plant | solver, N | estimator | position RMS / max (mm) "
             "| orientation RMS / max (mrad) | end error (mm) | torque / speed / position excess "
             "| least task clearance (mm) | verdict | step median / p99 (ms) |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for name, s in rows:
        lines.append(
            f"| {name} | {s['robot']}, {s['joints']} | {s['plant']} | {s['solver']}, {s['horizon']} | "
            f"{s['estimator']} | {s['cartesian_rms_mm']:.4g} / {s['cartesian_max_mm']:.4g} | "
            f"{s['orientation_rms_mrad']:.3g} / {s['orientation_max_mrad']:.3g} | {s['end_error_mm']:.2g} | "
            f"{s['tau_limit_excess']:.3g} N m / {s['qd_limit_excess']:.3g} rad/s / {s['q_limit_excess']:.3g} rad | "
            f"{'-' if _least_clearance(s) is None else format(_least_clearance(s), '.3g')} | "
            f"{verdict(s)} | {s['step_ms']['median']:.3g} / {s['step_ms']['p99']:.3g} |")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    """Run the problems, print the table (and write it with ``--results``); returns the exit status."""
    from solvers_bench import require_bench

    parser = argparse.ArgumentParser(prog="python -m solvers_bench.robots", description=__doc__.splitlines()[0])
    parser.add_argument("--problems", nargs="+", default=None, metavar="NAME",
                        help="robot problem names in problems/ (default: every one)")
    parser.add_argument("--solvers", nargs="+", default=list(SOLVERS), metavar="S",
                        help=f"solvers (default {' '.join(SOLVERS)})")
    add_results_options(parser, "robots")
    args = parser.parse_args(argv)
    require_bench(("threadpoolctl",))
    known = robot_problems()
    names = known if args.problems is None else args.problems
    unknown = [n for n in names if n not in known]
    if unknown:
        parser.error(f"not a shipped robot problem: {', '.join(unknown)} (the robot problems: {', '.join(known)})")
    date = time.strftime("%Y-%m-%d %H:%M:%S %Z")
    md = markdown([(name, run_one(name, solver)) for name in names for solver in args.solvers])
    print(md)
    if args.results:
        path = write_result(args.results_name, "The shipped robot problems with every solver",
                            command_line("solvers_bench.robots", argv), md, out_dir=args.results, date=date)
        print(f"written {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
