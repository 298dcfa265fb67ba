"""``python -m solvers_bench {run,report,study,export,realtime}``: the benchmark harness's command line.

One BLAS thread is set before numpy is imported (timing runs are serial; study workers
inherit the setting). User errors print one line ``error: ...`` and exit with status 2.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import shlex
import sys
from pathlib import Path

from solvers_bench import BENCH_MODULES, UserError, require_bench
from solvers_bench.results_md import add_results_options


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> None:  # type: ignore[override]
        raise UserError(message)


def _csv(kind: type) -> object:
    def parse(text: str) -> tuple:
        try:
            return tuple(kind(x) for x in text.split(",") if x)
        except ValueError as exc:
            raise argparse.ArgumentTypeError(f"bad list {text!r}: {exc}") from None
    return parse


def _parser() -> argparse.ArgumentParser:
    p = _Parser(prog="python -m solvers_bench", description="Benchmarks of mpcarm's QP backends.")
    sub = p.add_subparsers(dest="cmd", required=True, parser_class=_Parser)
    r = sub.add_parser("run", help="closed-loop and open-loop timing grid")
    r.add_argument("--quick", action="store_true", help="the small grid (a couple of minutes)")
    r.add_argument("--full", action="store_true", help="the whole grid: 3 problems, 8 backends, N 5-40 (hours)")
    r.add_argument("--out", default="bench_results", help="results directory (resumed when it exists)")
    r.add_argument("--problems", type=_csv(str), help="comma-separated problem names or .toml paths")
    r.add_argument("--backends", type=_csv(str), help="comma-separated backends")
    r.add_argument("--horizons", type=_csv(int), help="comma-separated horizons")
    r.add_argument("--formulations", type=_csv(str), help="condensed,sparse")
    r.add_argument("--repeats", type=int)
    r.add_argument("--max-steps", type=int, help="truncate every closed-loop run to this many steps")
    r.add_argument("--capture-every", type=int)
    r.add_argument("--no-open-loop", action="store_true")
    r.add_argument("--no-sweep", action="store_true",
                   help="without the grid's horizon sweep (also left out when --problems or --backends is given)")
    add_results_options(r, "bench")
    rp = sub.add_parser("report", help="report.md/html and plots of a results directory")
    rp.add_argument("results_dir", metavar="results")
    add_results_options(rp, "bench")
    s = sub.add_parser("study", help="parallel studies (no timing)")
    s.add_argument("name", choices=["constrained-vs-unconstrained", "estimator-class", "soft-limits"])
    s.add_argument("--quick", action="store_true")
    s.add_argument("--scheduler", help="address of a Dask distributed scheduler (default: a local process pool)")
    s.add_argument("--out", default="study_results")
    s.add_argument("--problems", type=_csv(str))
    s.add_argument("--backends", type=_csv(str), help="constrained backends compared with qr")
    s.add_argument("--mc-samples", type=int)
    s.add_argument("--max-steps", type=int)
    add_results_options(s, "study")
    rt = sub.add_parser("realtime", help="jitter and deadline misses per backend and horizon, pinned to one core")
    rt.add_argument("--quick", action="store_true", help="paper_demo, qr and daqp, N 5, 60 steps (seconds)")
    rt.add_argument("--out", default="realtime_results")
    rt.add_argument("--problem", help="problem name or .toml path (default limits_fast_move)")
    rt.add_argument("--backends", type=_csv(str))
    rt.add_argument("--horizons", type=_csv(int))
    rt.add_argument("--max-steps", type=int)
    rt.add_argument("--core", type=int, help="core to pin to (default: the last one this process may use)")
    rt.add_argument("--time-law", choices=("path", "limits", "problem"),
                    help="the reference's time law (default path, the benchmarks'; problem: the file's own)")
    rt.add_argument("--budgets", type=_csv(str),
                    help="time budgets of the constrained backends: problem (the file's time_budget), none "
                         "(default problem)")
    rt.add_argument("--repeats", type=int, help="closed-loop runs of every cell, interleaved (default 1)")
    add_results_options(rt, "realtime")
    e = sub.add_parser("export", help="captured QPs as an .npz test set")
    e.add_argument("results")
    e.add_argument("--out", required=True)
    return p


def _run(args: argparse.Namespace, command: str) -> int:
    from threadpoolctl import threadpool_limits

    from mpcarm.solvers import available
    from solvers_bench.closed_loop import run_closed_loop
    from solvers_bench.grid import DEFAULT, FULL, QUICK, problem_path
    from solvers_bench.open_loop import run_open_loop
    from solvers_bench.report import write_report
    from solvers_bench.results import QP_DIR, QP_INDEX, write_machine

    grid = QUICK if args.quick else FULL if getattr(args, "full", False) else DEFAULT
    over = {k: getattr(args, k) for k in ("problems", "backends", "horizons", "formulations", "repeats", "max_steps",
                                          "capture_every") if getattr(args, k) is not None}
    if args.no_open_loop:
        over["open_loop"] = False
    if args.no_sweep or args.problems or args.backends:  # a grid of one's own: no sweep of other routes
        over["sweep"] = None
    grid = dataclasses.replace(grid, **over)
    avail = available()
    for prob in grid.problems:
        if not problem_path(prob).exists():
            raise UserError(f"no problem file {problem_path(prob)}")
    unknown = [b for b in grid.backends if b not in avail]
    if unknown and args.backends:
        raise UserError(f"backend(s) not available: {', '.join(unknown)} (available: {', '.join(avail)})")
    bad = [f for f in grid.formulations if f not in ("condensed", "sparse")]
    if bad or any(h < 1 for h in grid.horizons) or grid.repeats < 1:
        raise UserError("formulations must be condensed/sparse, horizons and repeats >= 1")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    write_machine(out, {"command": command, "grid": dataclasses.asdict(grid)})
    with threadpool_limits(limits=1):
        ran, skipped = run_closed_loop(grid, out, avail)
        print(f"closed loop: {ran} runs, {skipped} already done", file=sys.stderr)
        if not (out / QP_DIR / QP_INDEX).exists():
            print("no QPs captured (no constrained backend in the grid): `export` has nothing to write and the "
                  "open-loop pass nothing to solve", file=sys.stderr)
        if grid.open_loop:
            ran, skipped = run_open_loop(grid, out, avail)
            print(f"open loop: {ran} solves, {skipped} already done", file=sys.stderr)
    report = write_report(out)
    print(report)
    _write_results(args, out, report, "Solver benchmark: closed loop and open loop", ("Plots",))
    return 0


def _write_results(args: argparse.Namespace, out: Path, report: Path, title: str, drop: tuple[str, ...]) -> None:
    """With ``--results DIR``: the report's tables as ``DIR/NAME.md``, under the run's command and machine."""
    if not args.results:
        return
    from solvers_bench.results import MACHINE_JSON
    from solvers_bench.results_md import from_report, write_result

    machine = json.loads((out / MACHINE_JSON).read_text()) if (out / MACHINE_JSON).exists() else {}
    command = machine.get("command", "(command not recorded in machine.json)")
    note = (f"The measurement is in the results directory `{out.name}` (plots there); this file holds its "
            "report's tables.")
    path = write_result(args.results_name, title, command, from_report(report.read_text(), drop), machine,
                        args.results, machine.get("date"), note)
    print(f"written {path}")


def _realtime(args: argparse.Namespace, command: str) -> int:
    from mpcarm.solvers import available
    from solvers_bench.grid import problem_path
    from solvers_bench.realtime import DEFAULT, QUICK, main_realtime

    grid = QUICK if args.quick else DEFAULT
    prob = args.problem or grid.problem
    if not problem_path(prob).exists():
        raise UserError(f"no problem file {problem_path(prob)}")
    unknown = [b for b in args.backends or () if b not in available()]
    if unknown:
        raise UserError(f"backend(s) not available: {', '.join(unknown)} (available: {', '.join(available())})")
    if (any(h < 1 for h in args.horizons or ()) or (args.max_steps is not None and args.max_steps < 1)
            or (args.repeats is not None and args.repeats < 1)):
        raise UserError("horizons, --max-steps and --repeats must be >= 1")
    if args.core is not None and hasattr(os, "sched_getaffinity") and args.core not in os.sched_getaffinity(0):
        raise UserError(f"--core {args.core} is not a core this process may use ({sorted(os.sched_getaffinity(0))})")
    from solvers_bench.realtime import BUDGETS

    bad = [b for b in args.budgets or () if b not in BUDGETS]
    if bad:
        raise UserError(f"--budgets {','.join(bad)}: each is one of {', '.join(BUDGETS)}")
    md = main_realtime(Path(args.out), args.quick, args.problem, args.backends, args.horizons, args.max_steps,
                       args.core, command, time_law=args.time_law, budgets=args.budgets, repeats=args.repeats)
    print(md)
    if args.results:  # the tables under the run's command and machine (the plots stay in --out)
        from solvers_bench.micro import machine_info
        from solvers_bench.results_md import from_report, write_result

        note = (f"The measurement is in the results directory `{Path(args.out).name}` (plots there); this file "
                "holds its report's tables.")
        path = write_result(args.results_name, "Real-time study: jitter and deadlines", command,
                            from_report(md.read_text(), ("Plots",)), machine_info(), args.results,
                            note=note)
        print(f"written {path}")
    return 0


def _estimator_class(args: argparse.Namespace, command: str) -> int:
    from solvers_bench.study_estimator import main_estimator_class

    if args.scheduler or args.backends or args.mc_samples is not None:
        raise UserError("study estimator-class takes --quick, --out, --problems, --max-steps and --results only")
    out = Path("estimator_class_results" if args.out == "study_results" else args.out)  # not the other study's
    report = main_estimator_class(out, args.quick, args.problems, args.max_steps, command)
    print(report)
    if args.results:  # the report under the run's command and machine
        from solvers_bench.micro import machine_info
        from solvers_bench.results_md import from_report, write_result

        name = "estimator_class" if args.results_name == "study" else args.results_name  # not the other study's
        path = write_result(name, "The disturbance estimator over a class of plants", command,
                            from_report(report.read_text()), machine_info(), args.results)
        print(f"written {path}")
    return 0


def main(argv: list[str] | None = None) -> int:
    """Entry point; returns the exit status."""
    argv = sys.argv[1:] if argv is None else argv
    command = "python -m solvers_bench " + shlex.join(argv)
    try:
        args = _parser().parse_args(argv)
        require_bench(BENCH_MODULES + (("distributed",) if getattr(args, "scheduler", None) else ()))
        if args.cmd == "run":
            return _run(args, command)
        if args.cmd == "report":
            from solvers_bench.report import write_report
            from solvers_bench.study import STUDY_CSV, write_study_report

            res = Path(args.results_dir)
            if not res.is_dir():
                raise UserError(f"no results directory {res}")
            if (res / STUDY_CSV).exists():
                report = write_study_report(res)
                print(report)
                _write_results(args, res, report, "Constrained against unconstrained MPC", ("Trajectories",))
            else:
                report = write_report(res)
                print(report)
                _write_results(args, res, report, "Solver benchmark: closed loop and open loop", ("Plots",))
            return 0
        if args.cmd == "study" and args.name == "estimator-class":
            return _estimator_class(args, command)
        if args.cmd == "study" and args.name == "soft-limits":
            from solvers_bench.study_soft import main_soft

            report = main_soft(Path(args.out), args.quick, args.max_steps, command)
            print(report)
            if args.results:
                from solvers_bench.micro import machine_info
                from solvers_bench.results_md import from_report, write_result

                name = "soft_limits" if args.results_name == "study" else args.results_name
                path = write_result(name, "Soft limits: bend with the penalty alone and exact", command,
                                    from_report(report.read_text()), machine_info(), args.results)
                print(f"written {path}")
            return 0
        if args.cmd == "study":
            from solvers_bench.study import main_study

            report = main_study(Path(args.out), args.quick, args.scheduler, list(args.problems or []) or None,
                                list(args.backends or []) or None, args.mc_samples, args.max_steps, command)
            print(report)
            _write_results(args, Path(args.out), report, "Constrained against unconstrained MPC", ("Trajectories",))
            return 0
        if args.cmd == "realtime":
            return _realtime(args, command)
        if args.cmd == "export":
            from solvers_bench.export import export

            res = Path(args.results)
            if not res.is_dir():
                raise UserError(f"no results directory {res}")
            try:
                n = export(res, Path(args.out))
            except FileNotFoundError as exc:
                raise UserError(str(exc)) from None
            print(f"{n} QPs written to {args.out}")
            return 0
    except UserError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted: finished rows are kept; run the same command again to resume", file=sys.stderr)
        return 130
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
