"""Conditioning of the condensed QP, and what scaling its slacks does to first-order and proximal solvers.

``python -m solvers_bench.conditioning [--backends ...] [--every K] [--results DIR]`` captures the
condensed QPs of every K-th step of the fast move (the benchmarks' time law, under which its
limits bind; N = 10) twice: with the paper's criterion (``terminal = "none"``, the measured state)
and with the defaults (terminal cost, disturbance estimate). For each QP it reports the slacks'
entries of P and q and the condition number of P (its eigenvalues), as built and after the change
of variables ``s = sigma s'`` with ``sigma_i = 1 / sqrt(P_ii)`` for each slack, which makes the
slacks' diagonal of P one and leaves U, the optimum and the feasible set unchanged
(``P' = D P D``, ``q' = D q``, ``A' = A D``; D is one on U). Each backend (default: OSQP,
ProxQP and SCS, at their closed-loop default settings) solves both versions; the table gives the
solves that succeed, their median and largest iteration counts, and the largest relative
difference in U from DAQP at tight tolerances. Issue #16 asked for this measurement;
docs/constrained.md draws the conclusion.
"""

from __future__ import annotations

import argparse
from dataclasses import replace

import numpy as np
import scipy.sparse as sp

DEFAULT_BACKENDS = ("osqp", "qpsolvers:proxqp", "qpsolvers:scs")


def scaled_slacks(qp):  # noqa: ANN001, ANN201 - QP -> (QP, sigma)
    """The QP in ``z = D z'`` with the slacks' diagonal of P scaled to one, and the slacks' factors sigma."""
    from mpcarm.qp.qp import QP

    d = np.ones(qp.n)
    diag = qp.P.diagonal()
    s = np.arange(qp.n)[qp.s_slice]
    sigma = 1.0 / np.sqrt(diag[s])
    d[s] = sigma
    D = sp.diags(d, format="csc")
    P = sp.csc_matrix(D @ qp.P @ D)
    A = sp.csc_matrix(qp.A @ D)
    return QP(P=P, q=qp.q * d, A=A, l=qp.l, u=qp.u, formulation=qp.formulation, constant=qp.constant,
              scale=qp.scale, u_scale=qp.u_scale, u_slice=qp.u_slice, s_slice=qp.s_slice), sigma


def _condition(qp) -> float:  # noqa: ANN001
    lam = np.linalg.eigvalsh(qp.P_full().toarray())
    return float(lam[-1] / lam[0]) if lam[0] > 0 else float("inf")


def main(argv: list[str] | None = None) -> int:
    """Command line entry point."""
    from mpcarm.simulation import simulate
    from mpcarm.solvers import SolverSettings, get_backend
    from solvers_bench.grid import bench_problem
    from solvers_bench.results_md import add_results_options, command_line, write_result

    parser = argparse.ArgumentParser(prog="python -m solvers_bench.conditioning", description=__doc__.splitlines()[0])
    parser.add_argument("--backends", nargs="*", default=list(DEFAULT_BACKENDS))
    parser.add_argument("--every", type=int, default=30, help="capture every K-th step (default 30)")
    add_results_options(parser, "conditioning")
    args = parser.parse_args(argv)
    if args.every < 1:
        parser.error(f"--every must be a positive number of steps, got {args.every}")
    base = bench_problem("limits_fast_move")
    sets = {"paper criterion": replace(base, terminal="none", estimator=None), "defaults": base}
    rows = [f"Condensed QPs of every {args.every}th step of the fast move (the benchmarks' time law, N = 10). "
            "*As built*: the QP the controller solves; *slacks scaled*: the same QP in `s = sigma s'` with "
            "the slacks' diagonal of P one. Each backend at its closed-loop default settings "
            "(`SolverSettings.default`); U compared with DAQP's at tight tolerances.", ""]
    for label, problem in sets.items():
        r = simulate(problem, solver="qpsolvers:daqp", formulation="condensed", horizon=10, capture_every=args.every)
        qps = [qp for _, qp in r.qps]
        refs = []
        for qp in qps:
            be = get_backend("qpsolvers:daqp", SolverSettings.tight())
            be.setup(qp)
            refs.append(qp.inputs(be.solve().x))
        versions = {"as built": qps, "slacks scaled": [scaled_slacks(qp)[0] for qp in qps]}
        rows += [f"## {label.capitalize()}: {len(qps)} QPs", "",
                 "| version | slack diagonal of P: min / max | slack entries of q: max | cond(P): median / max |",
                 "|---|---|---|---|"]
        for name, vs in versions.items():
            sd = np.concatenate([qp.P.diagonal()[qp.s_slice] for qp in vs])
            sq = np.concatenate([np.abs(qp.q[qp.s_slice]) for qp in vs])
            cond = [_condition(qp) for qp in vs]
            rows.append(f"| {name} | {sd.min():.3g} / {sd.max():.3g} | {sq.max():.3g} | "
                        f"{np.median(cond):.3g} / {max(cond):.3g} |")
        rows += ["", "| backend | version | solved (of which inaccurate) | iterations: median / max "
                 "| relative difference in U: max |", "|---|---|---|---|---|"]
        for backend in args.backends:
            for name, vs in versions.items():
                its, errs, ok, inaccurate = [], [], 0, 0
                for qp, U_ref in zip(vs, refs, strict=True):
                    try:
                        be = get_backend(backend, SolverSettings.default(backend))
                        be.setup(qp)
                        sol = be.solve()
                    except Exception:  # noqa: BLE001 - counted as a failed solve
                        continue
                    if sol.iterations is not None:
                        its.append(sol.iterations)
                    if not sol.status.ok or not sol.is_finite():
                        continue
                    ok += 1
                    inaccurate += sol.status.value == "solved_inaccurate"
                    errs.append(np.linalg.norm(qp.inputs(sol.x) - U_ref) / max(np.linalg.norm(U_ref), 1.0))
                it = f"{np.median(its):.0f} / {max(its)}" if its else "-"
                err = f"{max(errs):.1e}" if errs else "-"
                rows.append(f"| {backend} | {name} | {ok} of {len(vs)} ({inaccurate}) | {it} | {err} |")
                print(rows[-1], flush=True)
        rows.append("")
    rows += ["The scaled version changes only the units of the slacks: its optimum is the built one's "
             "(U equal), so a difference in the table is the solver's, not the problem's."]
    print("\n".join(rows))
    if args.results:
        path = write_result(args.results_name, "Conditioning of the condensed QP: the slacks' scale",
                            command_line("solvers_bench.conditioning", argv), "\n".join(rows), out_dir=args.results)
        print(f"written {path}")
    return 0


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
