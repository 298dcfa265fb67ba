"""Closed-loop timing of every constrained backend, both formulations, every limit on.

``python -m solvers_bench.constrained [--horizon 20] [--problem problems/limits_fast_move.toml]``
runs the problem (torque, speed, position and rate limits all on) once per backend and
formulation, one process, one BLAS thread, discards the first ``--warmup`` steps, and prints
the median, p99 and max of the controller step split into model, build and solve, as the
markdown table quoted in ``docs/constrained.md``.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
from threadpoolctl import threadpool_limits

from solvers_bench.micro import machine_info
from solvers_bench.results_md import add_results_options, command_line, write_result

PARTS = ("model", "build", "solve", "total")
# Pairs left out of the default run, with the reason (``--include-slow`` runs them).
SLOW = {
    ("osqp", "condensed"): "OSQP on the dense condensed QP: slower than the control period, many steps fall back "
                           "(docs/results/constrained.md, run with --include-slow)",
    ("qpsolvers:osqp", "condensed"): "as osqp condensed: slow, many fallbacks",
    ("qpsolvers:highs", "sparse"): "HiGHS fails on most of the sparse formulation's QPs (solve error)",
    ("cvxpy:HIGHS", "sparse"): "as qpsolvers:highs sparse",
    ("cvxpy:OSQP", "condensed"): "OSQP on the condensed QP through CVXPY: slower still, many steps fall back",
    ("cvxpy", "condensed"): "as cvxpy:OSQP condensed (CVXPY picks OSQP)",
}


def run(problem_path: str, horizon: int, warmup: int, backends: list[str] | None, include_slow: bool = False,
        rounds: int = 1, rounds_below_ms: float = 20.0) -> dict:
    """Time every backend and formulation on one problem.

    A pair whose first round's median step is below ``rounds_below_ms`` is run ``rounds`` times
    (the machine is shared: medians of sub-millisecond steps varied by up to 2x between runs);
    its row is the round with the lowest median total, and ``rounds_ms`` lists every round's.
    """
    from mpcarm.simulation import simulate
    from mpcarm.solvers import available
    from solvers_bench.grid import bench_problem

    problem = bench_problem(problem_path)
    qr = simulate(problem, solver="qr", horizon=horizon)
    reference = qr.reference
    s = qr.summary()
    rows = []
    baseline = {"backend": "qr (unconstrained baseline)", "cartesian_rms_mm": s["cartesian_rms_mm"],
                "tau_limit_excess": s["tau_limit_excess"], "qd_limit_excess": s["qd_limit_excess"],
                "max_abs_tau": s["max_abs_tau"]}
    for name in backends or [b for b in available() if b not in ("qr", "lqr")]:
        for form in ("condensed", "sparse"):
            if (name, form) in SLOW and not include_slow:
                rows.append({"backend": name, "formulation": form, "error": "skipped: " + SLOW[(name, form)]})
                continue
            t0 = time.perf_counter()
            try:
                runs = [simulate(problem, solver=name, formulation=form, horizon=horizon, reference=reference)]
                while len(runs) < rounds and np.median(runs[0].step_times[warmup:, 3]) * 1e3 < rounds_below_ms:
                    runs.append(simulate(problem, solver=name, formulation=form, horizon=horizon, reference=reference))
            except Exception as exc:  # noqa: BLE001 - a backend that cannot run is reported, not fatal
                rows.append({"backend": name, "formulation": form, "error": f"{type(exc).__name__}: {exc}"})
                continue
            medians = [float(np.median(x.step_times[warmup:, 3]) * 1e3) for x in runs]
            r = runs[int(np.argmin(medians))]
            st = r.step_times[warmup:] * 1e3
            s = r.summary()
            row = {"backend": name, "formulation": form, "steps": int(len(st)), "fallbacks": s["fallbacks"],
                   "cartesian_rms_mm": s["cartesian_rms_mm"], "tau_limit_excess": s["tau_limit_excess"],
                   "qd_limit_excess": s["qd_limit_excess"], "wall_s": time.perf_counter() - t0,
                   "rounds_ms": medians}
            for i, part in enumerate(PARTS):
                row[part] = {"median": float(np.median(st[:, i])), "p99": float(np.percentile(st[:, i], 99)),
                             "max": float(np.max(st[:, i]))}
            rows.append(row)
            print(f"{name:22s} {form:9s} total median {row['total']['median']:.3f} ms  p99 {row['total']['p99']:.3f}"
                  f"  fallbacks {row['fallbacks']}", flush=True)
    return {"date": time.strftime("%Y-%m-%d %H:%M:%S %Z"), "problem": problem.name, "horizon": horizon,
            "warmup": warmup, "machine": machine_info(), "rows": rows, "baseline": baseline}


def markdown(res: dict) -> str:
    """The results as a markdown table, fastest total median first."""
    m = res["machine"]
    lines = [
        f"Measured {res['date']} with `python -m solvers_bench.constrained` on {m['cpu']}, {m['cores']} cores, "
        f"one BLAS thread: problem `{res['problem']}` (torque, speed, position and rate limits on), "
        f"N = {res['horizon']}, the first {res['warmup']} steps discarded. Times in ms; "
        "each cell is median / p99 / max. Pairs faster than "
        f"{res.get('rounds_below_ms', 20):g} ms ran {res.get('rounds', 1)} times: the row is the round with the "
        "lowest median total, `rounds` lists each round's median total.",
        "",
        "| backend | formulation | model | build | solve | total | rounds | fallbacks | tau excess (N m) "
        "| qd excess (rad/s) |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    b = res.get("baseline")
    ok = [r for r in res["rows"] if "error" not in r]

    def failing(r: dict) -> bool:  # a backend that mostly falls back is not solving the problem
        return r["fallbacks"] > 0.05 * r["steps"]

    for r in sorted(ok, key=lambda r: (failing(r), r["total"]["median"])):
        cells = " | ".join(f"{r[p]['median']:.3f} / {r[p]['p99']:.3f} / {r[p]['max']:.2f}" for p in PARTS)
        flag = " (falls back: not solving)" if failing(r) else ""
        rounds = ", ".join(f"{x:.3f}" for x in r.get("rounds_ms", []))
        lines.append(f"| {r['backend']} | {r['formulation']}{flag} | {cells} | {rounds} | {r['fallbacks']} | "
                     f"{r['tau_limit_excess']:.2g} | {r['qd_limit_excess']:.2g} |")
    for r in res["rows"]:
        if "error" in r:
            what = r["error"] if r["error"].startswith("skipped") else "cannot run: " + r["error"][:90]
            lines.append(f"| {r['backend']} | {r['formulation']} | {what} | | | | | | | |")
    if b:
        lines += ["", "Tracking and limits (excess > 0: the limit was broken; torque: planned, before saturation):", "",
                  "| backend | formulation | Cartesian RMS (mm) | tau excess (N m) | qd excess (rad/s) |",
                  "|---|---|---|---|---|",
                  f"| {b['backend']} | – | {b['cartesian_rms_mm']:.3g} | {b['tau_limit_excess']:.3g} | "
                  f"{b['qd_limit_excess']:.3g} |"]
        for r in sorted(ok, key=lambda r: (failing(r), r["cartesian_rms_mm"])):
            flag = " (falls back)" if failing(r) else ""
            lines.append(f"| {r['backend']} | {r['formulation']}{flag} | {r['cartesian_rms_mm']:.3g} | "
                         f"{r['tau_limit_excess']:.2g} | {r['qd_limit_excess']:.2g} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    """Command line entry point."""
    parser = argparse.ArgumentParser(prog="python -m solvers_bench.constrained", description=__doc__.splitlines()[0])
    root = Path(__file__).resolve().parents[1]
    parser.add_argument("--problem", default=str(root / "problems" / "limits_fast_move.toml"))
    parser.add_argument("--horizon", type=int, default=20)
    parser.add_argument("--warmup", type=int, default=10)
    parser.add_argument("--backends", nargs="*", help="default: every installed constrained backend")
    parser.add_argument("--json", help="also write the results to this file")
    parser.add_argument("--include-slow", action="store_true", help="also run the pairs of SLOW")
    parser.add_argument("--rounds", type=int, default=3, help="rounds of the fast pairs (default 3)")
    parser.add_argument("--rounds-below", type=float, default=20.0, help="ms: pairs faster than this get --rounds")
    add_results_options(parser, "constrained")
    args = parser.parse_args(argv)
    with threadpool_limits(limits=1):
        res = run(args.problem, args.horizon, args.warmup, args.backends, args.include_slow, args.rounds,
                  args.rounds_below)
    res["rounds"], res["rounds_below_ms"] = args.rounds, args.rounds_below
    print()
    print(markdown(res))
    if args.json:
        Path(args.json).write_text(json.dumps(res, indent=2))
    if args.results:
        path = write_result(args.results_name, f"Constrained backends in closed loop: {res['problem']}, "
                            f"N = {res['horizon']}", command_line("solvers_bench.constrained", argv), markdown(res),
                            res["machine"], args.results, res["date"])
        print(f"written {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
