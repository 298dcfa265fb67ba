"""Agreement of every backend with DAQP on QPs captured from closed-loop runs.

``python -m solvers_bench.agreement`` captures the QPs of every 60th step of
``limits_fast_move`` (limits active) and ``paper_demo`` (inactive) at N = 10, both
formulations, solves each with DAQP at tight tolerances (the reference: a dual active-set
method is exact once its active set is found) and with every other backend, and prints the
largest and the median relative difference in U (``||U - U_ref|| / max(||U_ref||, 1 rad/s^2)``),
the largest relative difference in the objective J (``|J - J_ref| / max(|J_ref|, 1e-8)``) and
the number of failed solves, as the tables quoted in ``docs/constrained.md``.
``--settings default`` solves with each backend's ``SolverSettings.default`` (what it runs with
in closed loop) instead of ``.tight``; ``--eps E`` with one tolerance E for every backend.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np


def main(argv: list[str] | None = None) -> int:
    """Command line entry point."""
    from mpcarm.simulation import simulate
    from mpcarm.solvers import SolverSettings, available, get_backend
    from solvers_bench.grid import bench_problem
    from solvers_bench.results_md import add_results_options, command_line, write_result

    parser = argparse.ArgumentParser(prog="python -m solvers_bench.agreement", description=__doc__.splitlines()[0])
    parser.add_argument("--backends", nargs="*", help="default: every installed backend but qr")
    parser.add_argument("--settings", choices=("tight", "default"), default="tight",
                        help="each backend's SolverSettings.tight (the cross-checks) or .default (what it runs with)")
    parser.add_argument("--eps", type=float, help="instead: one tolerance (eps_abs = eps_rel) for every backend")
    add_results_options(parser, "agreement")
    args = parser.parse_args(argv)
    if args.eps is not None and not (args.eps > 0):
        parser.error(f"--eps must be a positive number, got {args.eps}")
    root = Path(__file__).resolve().parents[1] / "problems"
    qps = []
    for name in ("limits_fast_move", "paper_demo"):
        problem = bench_problem(root / f"{name}.toml")
        for form in ("condensed", "sparse"):
            r = simulate(problem, solver="qpsolvers:daqp", formulation=form, horizon=10, capture_every=60)
            qps += [(form, qp) for _, qp in r.qps]
    refs = []
    for _, qp in qps:
        be = get_backend("qpsolvers:daqp", SolverSettings.tight())
        be.setup(qp)
        refs.append(be.solve().x)
    command = "python -m solvers_bench.agreement" + (
        f" --eps {args.eps:g}" if args.eps is not None else "" if args.settings == "tight" else " --settings default")
    rows = [f"Measured {time.strftime('%Y-%m-%d')} with `{command}`: {len(qps)} QPs.", "",
            "| backend | formulation (* = the backend's preferred) | relative difference in U: max / median "
            "| relative difference in J: max | failed solves |",
            "|---|---|---|---|---|"]
    for backend in args.backends or [b for b in available() if b not in ("qr", "lqr", "qpsolvers:daqp")]:
        if args.eps is not None:
            settings = SolverSettings(eps_abs=args.eps, eps_rel=args.eps, max_iter=200000)
        elif args.settings == "tight":
            settings = SolverSettings.tight(backend)
        else:
            settings = SolverSettings.default(backend)
        preferred = get_backend(backend, settings).preferred_formulation
        for form in ("condensed", "sparse"):
            errs, jerrs, failed = [], [], 0
            for (f, qp), z in zip(qps, refs, strict=True):
                if f != form:
                    continue
                try:
                    be = get_backend(backend, settings)
                    be.setup(qp)
                    sol = be.solve()
                except Exception:  # noqa: BLE001 - counted as a failure
                    failed += 1
                    continue
                if not sol.status.ok or not sol.is_finite():
                    failed += 1
                    continue
                U, Ur = qp.inputs(sol.x), qp.inputs(z)
                errs.append(np.linalg.norm(U - Ur) / max(np.linalg.norm(Ur), 1.0))
                J, Jr = qp.objective(sol.x), qp.objective(z)
                jerrs.append(abs(J - Jr) / max(abs(Jr), 1e-8))  # J of an inactive QP can be ~0: floor 1e-8
            worst = f"{max(errs):.1e} / {np.median(errs):.1e} | {max(jerrs):.1e}" if errs else "– | –"
            mark = " *" if form == preferred else ""
            rows.append(f"| {backend} | {form}{mark} | {worst} | {failed} of {sum(1 for f, _ in qps if f == form)} |")
            print(rows[-1], flush=True)
    print()
    print("\n".join(rows))
    if args.results:
        which = (f"one tolerance {args.eps:g} for every backend" if args.eps is not None
                 else f"each backend's SolverSettings.{args.settings}")
        path = write_result(args.results_name, f"Agreement of every backend with DAQP ({which})",
                            command_line("solvers_bench.agreement", argv), "\n".join(rows), out_dir=args.results)
        print(f"written {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
