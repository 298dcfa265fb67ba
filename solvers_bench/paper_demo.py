"""``python -m solvers_bench.paper_demo``: the paper's Section V demo as shipped, against its targets.

Runs the closed loop of each paper problem exactly as ``mpcarm run PROBLEM`` does
(:func:`mpcarm.simulation.simulate` of the file: its solver, horizon, estimator and time law) and
reports, from the run's summary, the tracking error of the operating point against the targets
that ``tests/test_simulation.py`` checks, the joint error, the limit excesses, the planned motion
and the largest integration error estimate of the plant. The runs are deterministic and no time
is measured here (the controller's step time: ``python -m solvers_bench.micro``).

``python -m solvers_bench.paper_demo [--problems a b] [--results DIR]``; in ``make results``.
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from solvers_bench.results_md import add_results_options, command_line, write_result

ROOT = Path(__file__).resolve().parents[1]
#: The shipped problems of the paper's Section V demo.
PROBLEMS = ("paper_demo", "paper_demo_payload")
#: Tracking targets per problem, (summary key, largest value in mm), as tests/test_simulation.py checks them.
TARGETS: dict[str, tuple[tuple[str, float], ...]] = {
    "paper_demo": (("cartesian_rms_mm", 0.5), ("cartesian_max_mm", 2.0)),
    "paper_demo_payload": (("cartesian_max_mm", 5.0),),
}
_TARGET_NAMES = {"cartesian_rms_mm": "RMS", "cartesian_max_mm": "max"}


def run_one(name: str) -> dict[str, Any]:
    """The summary of ``problems/NAME.toml`` run as shipped, with the problem's estimator setting."""
    from mpcarm.problem import load_problem
    from mpcarm.simulation import simulate

    problem = load_problem(ROOT / "problems" / f"{name}.toml")
    summary = dict(simulate(problem).summary())
    summary["estimator"] = "off" if problem.estimator is None else problem.estimator.disturbance
    return summary


def target_verdict(name: str, summary: Mapping[str, Any]) -> tuple[str, str]:
    """The problem's targets as text and whether the run met them (``"met"``, ``"missed"`` or ``"-"``)."""
    targets = TARGETS.get(name, ())
    if not targets:
        return "-", "-"
    text = ", ".join(f"{_TARGET_NAMES[key]} <= {limit:g} mm" for key, limit in targets)
    met = all(summary[key] <= limit for key, limit in targets)
    return text, "**met**" if met else "**missed**"


def markdown(rows: Sequence[tuple[str, Mapping[str, Any]]]) -> str:
    """The results table of ``(problem name, summary)`` rows, with a note on what it shows."""
    lines = ["Each problem file run as shipped (`mpcarm run problems/NAME.toml`); the figures are the run's "
             "`summary.json` (docs/simulation.md). The runs are deterministic. Limit excess is the largest "
             "`|x| - limit` over the run: negative, the limit was never reached.", "",
             "| problem | solver, N | estimator | time law | motion (s) | Cartesian RMS / max (mm) | joint max (rad) "
             "| target | verdict | torque / speed / position excess | max integration error |",
             "|---|---|---|---|---|---|---|---|---|---|---|"]
    for name, s in rows:
        target, verdict = target_verdict(name, s)
        lines.append(
            f"| {name} | {s['solver']}, {s['horizon']} | {s['estimator']} | {s['time_law']} | "
            f"{s['planned_duration_s']:.2f} | {s['cartesian_rms_mm']:.4g} / {s['cartesian_max_mm']:.4g} | "
            f"{s['joint_max_rad']:.2g} | {target} | {verdict} | {s['tau_limit_excess']:.3g} N m / "
            f"{s['qd_limit_excess']:.3g} rad/s / {s['q_limit_excess']:.3g} rad | {s['integration_error_max']:.2g} |")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    """Run the demos, print the table (and write it with ``--results``); returns the exit status."""
    parser = argparse.ArgumentParser(prog="python -m solvers_bench.paper_demo", description=__doc__.splitlines()[0])
    parser.add_argument("--problems", nargs="+", default=list(PROBLEMS), metavar="NAME",
                        help=f"problem names in problems/ (default {' '.join(PROBLEMS)})")
    add_results_options(parser, "paper_demo")
    args = parser.parse_args(argv)
    date = time.strftime("%Y-%m-%d %H:%M:%S %Z")
    md = markdown([(name, run_one(name)) for name in args.problems])
    print(md)
    if args.results:
        path = write_result(args.results_name, "The paper's Section V demo against its targets",
                            command_line("solvers_bench.paper_demo", argv), md, out_dir=args.results, date=date)
        print(f"written {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
