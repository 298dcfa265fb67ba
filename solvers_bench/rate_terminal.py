"""``python -m solvers_bench.rate_terminal``: where the terminal cost needs its rate-aware weight; its cost to OSQP.

With ``terminal = "dare"``, a constrained backend and a ``du_max``, the controller takes the
rate-aware terminal weight only where the rate limit is tight against the reference
(:func:`mpcarm.control.terminal.rate_limit_tight`: some joint's ``du_max`` below ``RATE_MARGIN``
times the change per step of the acceleration its reference asks for, the *demand*), else the
plain DARE weight. Two parts:

* **The boundary.** Closed loops with a hard rate limit of the same value on every joint, at
  multiples of the demand of the joint that asks most (over the whole reference), each with the
  terminal weight forced: the plain one (``RATE_MARGIN = 0``) and the rate-aware one (``inf``).
  The paper demo and the fast move under the path time law, DAQP, several horizons, a long hold
  after the motion. A run *holds* when it does not diverge, never falls back, keeps the speed
  limits and ends within a millimetre of the path's end. The column "rule" is the weight the
  controller's rule picks for that limit.
* **OSQP.** The fast move under the path time law as shipped (its soft rate limit, far above the
  demand), OSQP on the sparse formulation, with ``terminal = "none"``, ``"dare"`` (the rule) and
  ``"dare"`` with the rate-aware weight forced: iterations per step, steps that end
  ``solved_inaccurate``, the step time (one BLAS thread, runs one after the other). And on the QPs
  of every ``CAPTURE_EVERY``-th step of each run: a fresh OSQP's iterations (a cold start, no warm
  start) and the condition number of the Hessian on the null space of the equality rows (the
  reduced Hessian: the curvature the solver meets on the feasible set's affine hull).

``python -m solvers_bench.rate_terminal [--quick] [--results DIR]``; in ``make results``.
"""

from __future__ import annotations

import argparse
import dataclasses as dc
import time
import warnings
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np
from threadpoolctl import threadpool_limits

from solvers_bench.results_md import add_results_options, command_line, write_result

ROOT = Path(__file__).resolve().parents[1]
RATIOS = (0.25, 0.5, 1.0, 1.5, 2.0, 4.0, 8.0)
"""``du_max`` of the boundary runs, in multiples of the reference's largest demand."""
HORIZONS = (5, 10, 20)
HOLD_END = {"paper_demo": 2.5, "limits_fast_move": 1.5}
"""Seconds of hold after the motion in the boundary runs (time to settle, or to show that a run does not)."""
END_MM = 1.0
"""A boundary run holds when it ends within this distance of the path's end (mm), among the other checks."""
WEIGHTS = {"plain": 0.0, "rate-aware": np.inf}
"""The forced weights: the ``RATE_MARGIN`` that gives each."""
CAPTURE_EVERY = 10
"""The OSQP runs' QPs solved again cold, one in this many steps."""


@contextmanager
def rate_margin(value: float) -> Iterator[None]:
    """Controllers built inside take ``RATE_MARGIN = value`` (0: the plain weight, inf: the rate-aware one)."""
    from mpcarm.control import terminal

    old = terminal.RATE_MARGIN
    terminal.RATE_MARGIN = value
    try:
        yield
    finally:
        terminal.RATE_MARGIN = old


def _rate_limited(name: str, du: float) -> Any:
    """``problems/NAME.toml`` under the path time law with a hard rate limit ``du`` on every joint."""
    from mpcarm.problem import load_problem

    p = load_problem(ROOT / "problems" / f"{name}.toml")
    lim = dc.replace(p.limits, du_max=float(du), soft={**p.limits.soft, "du": False})
    return dc.replace(p, limits=lim, reference=dc.replace(p.reference, time_law="path"), terminal="dare",
                      hold_end=HOLD_END[name])


def boundary(problems: Sequence[str], ratios: Sequence[float], horizons: Sequence[int]) -> list[dict[str, Any]]:
    """The boundary runs: one row per (problem, N, ratio) with both forced weights."""
    from mpcarm.control.terminal import rate_limit_tight, reference_rate_demand
    from mpcarm.simulation import simulate

    rows = []
    for name in problems:
        p0 = _rate_limited(name, 1.0)
        ref = p0.make_reference(p0.controller_model())
        demand = reference_rate_demand(ref.q, p0.Ts)
        top = float(np.max(demand))
        for N in horizons:
            for ratio in ratios:
                du = ratio * top
                p = _rate_limited(name, du)
                row: dict[str, Any] = {"problem": name, "N": N, "ratio": ratio, "du_max": du, "demand": top,
                                       "rule": "rate-aware" if rate_limit_tight(ref.q, p.limits.du_max, p.Ts)
                                       else "plain"}
                for weight, margin in WEIGHTS.items():
                    with rate_margin(margin), warnings.catch_warnings():
                        warnings.simplefilter("ignore")
                        r = simulate(p, solver="daqp", horizon=N, reference=ref)
                    s = r.summary()
                    holds = (s["diverged"] is None and s["fallbacks"] == 0 and s["qd_limit_excess"] <= 1e-3
                             and s["end_error_mm"] < END_MM)
                    row[weight] = {"max_mm": s["cartesian_max_mm"], "end_mm": s["end_error_mm"],
                                   "qd_excess": s["qd_limit_excess"], "holds": bool(holds), "terminal": s["terminal"]}
                print(f"{name:17s} N={N:3d} du/demand={ratio:5.2f} rule={row['rule']:10s} "
                      f"plain {'holds' if row['plain']['holds'] else 'FAILS'}  "
                      f"rate-aware {'holds' if row['rate-aware']['holds'] else 'FAILS'}", flush=True)
                rows.append(row)
    return rows


def osqp_runs() -> list[dict[str, Any]]:
    """The fast move under the path law, OSQP sparse: terminal none, the rule, the rate-aware weight forced.

    The whole run: a reference cut short stops abruptly at its end (the window repeats its last
    sample), which is a demand no rate limit follows, and the rule takes the rate-aware weight there.
    """
    from mpcarm.simulation import simulate
    from solvers_bench.grid import bench_problem

    p = bench_problem("limits_fast_move")
    ref = p.make_reference(p.controller_model())
    rows = []
    for label, terminal, margin in (("none", "none", None), ("dare (the rule)", "dare", None),
                                    ("dare, rate-aware forced", "dare", np.inf)):
        with rate_margin(margin) if margin is not None else _nothing(), warnings.catch_warnings():
            warnings.simplefilter("ignore")
            r = simulate(dc.replace(p, terminal=terminal), solver="osqp", formulation="sparse", reference=ref,
                         capture_every=CAPTURE_EVERY)
        s = r.summary()
        cold, cond = _cold_starts([qp for _, qp in r.qps])
        it = np.asarray(r.iterations, dtype=float)
        st = r.step_times[:, 3] * 1e3
        rows.append({"label": label, "terminal": s["terminal"], "steps": s["steps"],
                     "it_median": float(np.median(it)), "it_mean": float(np.mean(it)), "it_max": int(np.max(it)),
                     "inaccurate": int(np.sum(r.status == "solved_inaccurate")), "fallbacks": s["fallbacks"],
                     "step_median_ms": float(np.median(st)), "step_p99_ms": float(np.percentile(st, 99)),
                     "rms_mm": s["cartesian_rms_mm"], "max_mm": s["cartesian_max_mm"],
                     "captured": len(cold), "cold_median": float(np.median(cold)), "cold_max": int(np.max(cold)),
                     "cond_median": float(np.median(cond)), "cond_max": float(np.max(cond))})
        print(f"osqp {label:24s} weight {s['terminal']:10s} iterations mean {rows[-1]['it_mean']:.0f} "
              f"inaccurate {rows[-1]['inaccurate']} step median {rows[-1]['step_median_ms']:.2f} ms", flush=True)
    return rows


@contextmanager
def _nothing() -> Iterator[None]:
    yield


def _cold_starts(qps: list) -> tuple[list[int], list[float]]:
    """A fresh OSQP's iterations on each QP (closed-loop settings) and each QP's reduced Hessian's condition."""
    from scipy.linalg import null_space

    from mpcarm.solvers import get_backend

    its, conds = [], []
    for qp in qps:
        be = get_backend("osqp")
        be.setup(qp)
        its.append(int(be.solve().iterations))
        P = qp.P.toarray()
        P = P + np.triu(P, 1).T
        eq = qp.l == qp.u
        Z = null_space(qp.A.toarray()[eq])
        lam = np.linalg.eigvalsh(Z.T @ P @ Z)
        conds.append(float(lam[-1] / lam[0]) if lam[0] > 0 else np.inf)
    return its, conds


def markdown(bound: list[dict[str, Any]], osqp: list[dict[str, Any]]) -> str:
    """The two tables with what they show."""
    from mpcarm.control.terminal import RATE_MARGIN

    lines = ["## OSQP on the fast move", "",
             "`limits_fast_move` under the path time law as shipped (its `du_max` soft and far above what the "
             "reference asks), OSQP on the sparse formulation, its default settings, the whole run. "
             "Iterations per step are summed over the step's solves (the exact soft mode solves again where a "
             "slack comes out positive). `weight` is the terminal weight the controller used.", "",
             "| terminal | weight | iterations median / mean / max | mean against `none` | solved_inaccurate steps "
             "| fallbacks | step median / p99 (ms) | Cartesian RMS / max (mm) |",
             "|---|---|---|---|---|---|---|---|"]
    cold = ["", f"The same runs' QPs of every {CAPTURE_EVERY}th step, each solved again by a fresh OSQP (same "
            "settings, no warm start), and the condition number of each QP's Hessian on the null space of its "
            "equality rows:", "",
            "| terminal | weight | QPs | cold-start iterations median / max | reduced Hessian condition median / max |",
            "|---|---|---|---|---|"]
    base = next((r["it_mean"] for r in osqp if r["label"] == "none"), None)
    for r in osqp:
        rel = f"{r['it_mean'] / base:.2f}" if base else "-"
        lines.append(f"| {r['label']} | {r['terminal']} | {r['it_median']:.0f} / {r['it_mean']:.0f} / {r['it_max']} | "
                     f"{rel} | {r['inaccurate']} | {r['fallbacks']} | {r['step_median_ms']:.2f} / "
                     f"{r['step_p99_ms']:.2f} | {r['rms_mm']:.3g} / {r['max_mm']:.3g} |")
        cold.append(f"| {r['label']} | {r['terminal']} | {r['captured']} | {r['cold_median']:.0f} / {r['cold_max']} | "
                    f"{r['cond_median']:.3g} / {r['cond_max']:.3g} |")
    lines += cold
    lines += ["", "## The boundary of the plain weight", "",
              "A hard `du_max` of the same value on every joint, in multiples of the largest *demand* (the change per "
              "step of the acceleration the reference asks for, `terminal.reference_rate_demand`, over the whole "
              "reference); the path time law, DAQP, a hold after the motion "
              f"({', '.join(f'{k} {v:g} s' for k, v in HOLD_END.items())}). A run *holds* when it does not diverge, "
              f"never falls back, keeps the speed limits and ends within {END_MM:g} mm of the path's end; each cell "
              "gives the largest Cartesian error and the end error (mm). `rule` is the weight the controller picks "
              f"(`RATE_MARGIN` = {RATE_MARGIN:g}).", "",
              "| problem | N | du_max / demand | du_max (rad/s² per step) | rule | plain: max / end (mm) "
              "| rate-aware: max / end (mm) |",
              "|---|---|---|---|---|---|---|"]

    def cell(c: dict[str, Any]) -> str:
        verdict = "holds" if c["holds"] else "**fails**"
        return f"{c['max_mm']:.3g} / {c['end_mm']:.3g}, {verdict}"

    for r in bound:
        lines.append(f"| {r['problem']} | {r['N']} | {r['ratio']:g} | {r['du_max']:.3g} | {r['rule']} | "
                     f"{cell(r['plain'])} | {cell(r['rate-aware'])} |")
    fails = [r["ratio"] for r in bound if not r["plain"]["holds"]]
    if fails:
        lines += ["", f"The plain weight fails up to `du_max` = {max(fails):g} times the demand in these runs; "
                  f"the rule takes the rate-aware weight below {RATE_MARGIN:g} times it."]
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    """Run both parts, print the tables (and write them with ``--results``); returns the exit status."""
    parser = argparse.ArgumentParser(prog="python -m solvers_bench.rate_terminal", description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true",
                        help="a small boundary grid (N 5, three ratios); the OSQP runs as in the full one")
    parser.add_argument("--problems", nargs="+", default=list(HOLD_END), choices=list(HOLD_END),
                        help="the boundary's problems")
    add_results_options(parser, "rate_terminal")
    args = parser.parse_args(argv)
    date = time.strftime("%Y-%m-%d %H:%M:%S %Z")
    ratios, horizons = ((0.5, 2.0, 8.0), (5,)) if args.quick else (RATIOS, HORIZONS)
    with threadpool_limits(limits=1):
        osqp = osqp_runs()
        bound = boundary(args.problems, ratios, horizons)
    md = markdown(bound, osqp)
    print(md)
    if args.results:
        path = write_result(args.results_name, "The terminal cost's rate-aware weight: its boundary and OSQP",
                            command_line("solvers_bench.rate_terminal", argv), md, out_dir=args.results, date=date,
                            note="A quick run: a small boundary grid." if args.quick else None)
        print(f"written {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
