"""Measure the limit-aware references: durations, planning time, closed-loop path deviation.

``python -m solvers_bench.reference_timing [--out docs/results/reference_timing.md]`` writes a
Markdown table for the shipped problems (path law vs limit-aware law: planned durations, planner
time, the share of each limit the reference uses) and the closed loop of the fast move with the
qr baseline and DAQP (path deviation, tracking error, limit excesses, end error), plus the planner
time of two long (about 20 s) limit-bound paths: one bound by the speed limits, one by the torque
limits on every segment (TOPP-RA re-times each).
"""

from __future__ import annotations

import argparse
import platform
import statistics
import time
from dataclasses import replace
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _long_problem():  # noqa: ANN202 - a Problem
    """The fast move with its speed limits x 0.16, so that the limit-aware motion lasts about 20 s."""
    from mpcarm.problem import load_problem

    p = load_problem(ROOT / "problems" / "limits_fast_move.toml")
    return replace(p, name="limits_fast_move, qd_max x 0.16 (long)",
                   limits=replace(p.limits, qd_max=p.limits.qd_max * 0.16))


def _tour_problem():  # noqa: ANN202 - a Problem
    """The fast move there and back three times (six lines, about 20 s), its limits as shipped.

    Its torque limits bind on every segment, so that TOPP-RA re-times each one: the planner time of
    a long path where the limit-aware law does its full work (the speed-bound long problem above
    keeps the path law's profile, capped).
    """
    from mpcarm.problem import load_problem
    from mpcarm.references.path import Line
    from mpcarm.references.path import Path as GeoPath

    p = load_problem(ROOT / "problems" / "limits_fast_move.toml")
    a, b = p.path.start, p.path.segments[0].to
    path = GeoPath(a, [Line(to=b), Line(to=a)] * 3, point=p.path.point, s=p.path.s)
    return replace(p, name="limits_fast_move there and back x 3 (long, torque-bound)", path=path)


def _plan_times(problem, law: str, repeat: int = 3) -> tuple[object, float]:  # noqa: ANN001
    problem.make_reference(time_law=law)  # one-off loads
    refs = [problem.make_reference(time_law=law) for _ in range(repeat)]
    return refs[-1], statistics.median(r.planning_time for r in refs)


def main(argv: list[str] | None = None) -> int:
    """Entry point."""
    from mpcarm.problem import load_problem
    from mpcarm.simulation import simulate

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default=str(ROOT / "docs" / "results" / "reference_timing.md"))
    ap.add_argument("--results", help="write reference_timing.md into this results directory (make results)")
    args = ap.parse_args(argv)
    if args.results:
        args.out = str(Path(args.results) / "reference_timing.md")
    lines = ["# Limit-aware references: measured", "",
             f"Written by `python -m solvers_bench.reference_timing` on {time.strftime('%Y-%m-%d')}, "
             f"Python {platform.python_version()}, {platform.platform()}.", "",
             "## Planned durations and planner time", "",
             "| problem | law | motion (s) | path limits alone (s) | planner (ms, median of 3) | segments re-timed "
             "| largest share of a limit |", "|---|---|---|---|---|---|---|"]
    problems = [load_problem(ROOT / "problems" / f"{n}.toml")
                for n in ("paper_demo", "paper_demo_payload", "limits_fast_move")] + [_long_problem(), _tour_problem()]
    for p in problems:
        for law in ("path", "limits"):
            ref, t = _plan_times(p, law)
            share = "-" if ref.limit_usage is None else f"{max(u.worst() for u in ref.limit_usage):.3f}"
            lines.append(f"| {p.name} | {law} | {ref.planned_duration:.2f} | {ref.path_limits_duration:.2f} | "
                         f"{t * 1e3:.0f} | {sum(law_ == 'limits' for law_ in ref.segment_law)} of "
                         f"{len(ref.segment_law)} | {share} |")
    lines += ["", "The planner time excludes the one-off import of toppra and the load of the compiled dynamics. "
              "The target: under a second for a 20 s path; the last row is a long path on which "
              "TOPP-RA re-times every segment.",
              "", "## Closed loop on `limits_fast_move.toml`", "",
              "| law | solver | path deviation max / RMS (mm) | tracking RMS / max (mm) | torque excess (N m) "
              "| speed excess (rad/s) | end error (mm) |", "|---|---|---|---|---|---|---|"]
    fm = load_problem(ROOT / "problems" / "limits_fast_move.toml")
    for law in ("path", "limits"):
        p = replace(fm, reference=replace(fm.reference, time_law=law))
        ref = p.make_reference()
        for solver in ("qr", "daqp"):
            s = simulate(p, solver=solver, reference=ref).summary()
            lines.append(f"| {law} | {solver} | {s['path_deviation_max_mm']:.3g} / {s['path_deviation_rms_mm']:.3g} | "
                         f"{s['cartesian_rms_mm']:.3g} / {s['cartesian_max_mm']:.3g} | {s['tau_limit_excess']:.3g} | "
                         f"{s['qd_limit_excess']:.3g} | {s['end_error_mm']:.3g} |")
    from solvers_bench.micro import machine_info
    from solvers_bench.results_md import write_result

    out = Path(args.out)
    path = write_result(out.stem, "Limit-aware references: measured", "python -m solvers_bench.reference_timing",
                        "\n".join(lines[4:]) + "\n", machine_info(), out.parent)
    print(path)
    return 0


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
