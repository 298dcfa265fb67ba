"""What building the QP once and updating it in place buys: solves of QPs rebuilt from scratch.

``python -m solvers_bench.rebuild [--horizon 20] [--every 5]`` captures the QPs of every
``--every``-th step of ``problems/limits_fast_move.toml`` in closed loop (condensed form,
every limit on) and times, per QP, one BLAS thread:

- ``qpsolvers, dense QP rebuilt``: the QP converted to fresh dense numpy arrays (the symmetric
  Hessian, the rows split into ``G z <= h`` and ``A_eq z = b``) and ``qpsolvers.solve_qp``
  with DAQP: what a straightforward implementation does at every step, given the QP matrices;
- ``cvxpy, problem rebuilt``: a new ``cvxpy.Problem`` with these arrays as constants, compiled
  and solved (CLARABEL and DAQP) at every step;
- the same QPs through mpcarm's backends, set up once and updated in place (``daqp``,
  ``cvxpy:DAQP``, ``cvxpy:CLARABEL``; update + solve).

The rebuilt variants start from the finished QP: a straightforward implementation would also
form the prediction matrices (eq. 23-24) in numpy at every step, which mpcarm's QP builder does
in a fraction of the solve's time (``docs/results/breakdown.md``), so their times are a lower bound.
"""

from __future__ import annotations

import argparse
import time
import warnings
from collections.abc import Callable

import numpy as np

from solvers_bench import require_bench
from solvers_bench.results_md import add_results_options, command_line, write_result


def _dense_parts(qp) -> tuple:  # noqa: ANN001
    """Fresh dense arrays of the QP in qpsolvers' form: P, q, G, h, A_eq, b."""
    eq, up, lo, _ = qp.row_split()
    A = qp.A.toarray()
    G = np.vstack([A[up], -A[lo]])
    h = np.concatenate([qp.u[up], -qp.l[lo]])
    return qp.P_full().toarray(), np.array(qp.q), G, h, A[eq], qp.u[eq].copy()


def _qpsolvers_rebuilt(qp) -> np.ndarray:  # noqa: ANN001
    import qpsolvers

    P, q, G, h, Aeq, b = _dense_parts(qp)
    return qpsolvers.solve_qp(P, q, G, h, Aeq if len(b) else None, b if len(b) else None, solver="daqp")


def _cvxpy_rebuilt(solver: str) -> Callable:
    def solve(qp) -> np.ndarray:  # noqa: ANN001
        import cvxpy as cp

        P, q, G, h, Aeq, b = _dense_parts(qp)
        z = cp.Variable(qp.n)
        cons = [G @ z <= h] + ([Aeq @ z == b] if len(b) else [])
        problem = cp.Problem(cp.Minimize(0.5 * cp.quad_form(z, cp.psd_wrap(P)) + q @ z), cons)
        problem.solve(solver=solver)
        return z.value

    return solve


def _built_once(name: str) -> Callable:
    from mpcarm.solvers import get_backend

    state: dict = {}

    def solve(qp) -> np.ndarray:  # noqa: ANN001
        be = state.get("be")
        if be is None:
            be = state["be"] = get_backend(name)
            be.setup(qp)
        else:
            be.update(qp)
        return be.solve().x

    return solve


def run(horizon: int, every: int) -> dict:
    """Median and p99 (ms) per QP of each variant, and its largest difference from DAQP's U."""
    from threadpoolctl import threadpool_limits

    from mpcarm.simulation import simulate
    from solvers_bench.grid import bench_problem

    problem = bench_problem("limits_fast_move")
    with threadpool_limits(1):
        r = simulate(problem, solver="daqp", formulation="condensed", horizon=horizon, capture_every=every)
        qps = [qp for _, qp in r.qps]
        variants = {
            "qpsolvers (DAQP), dense QP rebuilt": _qpsolvers_rebuilt,
            "cvxpy (CLARABEL), problem rebuilt": _cvxpy_rebuilt("CLARABEL"),
            "cvxpy (DAQP), problem rebuilt": _cvxpy_rebuilt("DAQP"),
            "mpcarm daqp, built once": _built_once("daqp"),
            "mpcarm cvxpy:DAQP, built once": _built_once("cvxpy:DAQP"),
            "mpcarm cvxpy:CLARABEL, built once": _built_once("cvxpy:CLARABEL"),
        }
        ref = [_built_once("daqp")(qp) for qp in qps]
        rows = {}
        for label, solve in variants.items():
            times, err = [], 0.0
            for qp, z in zip(qps, ref, strict=True):
                with warnings.catch_warnings():
                    warnings.simplefilter("ignore")
                    t0 = time.perf_counter()
                    x = solve(qp)
                    times.append(time.perf_counter() - t0)
                U, Ur = qp.inputs(np.asarray(x, dtype=float)), qp.inputs(z)
                err = max(err, float(np.linalg.norm(U - Ur) / max(np.linalg.norm(Ur), 1.0)))
            t = np.array(times[1:]) * 1e3  # the first call of each variant includes its set-up / compilation
            rows[label] = {"median": float(np.median(t)), "p99": float(np.percentile(t, 99)), "max_u_diff": err}
    return {"date": time.strftime("%Y-%m-%d %H:%M:%S %Z"), "horizon": horizon, "every": every, "qps": len(qps),
            "rows": rows}


def markdown(res: dict) -> str:
    """The result as a markdown table."""
    lines = [f"Measured {res['date']} with `python -m solvers_bench.rebuild --horizon {res['horizon']}`: "
             f"{res['qps']} QPs (every {res['every']}th step) of `limits_fast_move` (condensed, every limit on), "
             "one BLAS thread; ms per QP "
             "(the first QP of each variant left out).", "",
             "| variant | median (ms) | p99 (ms) | largest difference in U from DAQP |", "|---|---|---|---|"]
    for label, row in res["rows"].items():
        lines.append(f"| {label} | {row['median']:.3f} | {row['p99']:.3f} | {row['max_u_diff']:.1e} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    """Command line entry point."""
    parser = argparse.ArgumentParser(prog="python -m solvers_bench.rebuild", description=__doc__.splitlines()[0])
    parser.add_argument("--horizon", type=int, default=20)
    parser.add_argument("--every", type=int, default=5, help="capture every n-th step's QP")
    add_results_options(parser, "rebuild")
    args = parser.parse_args(argv)
    require_bench(("threadpoolctl",))
    if args.horizon < 1 or args.every < 1:
        parser.error("--horizon and --every must be positive integers")
    res = run(args.horizon, args.every)
    print(markdown(res))
    if args.results:
        path = write_result(args.results_name, "Building the QP once against rebuilding it at every step",
                            command_line("solvers_bench.rebuild", argv), markdown(res), out_dir=args.results,
                            date=res["date"])
        print(f"written {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
