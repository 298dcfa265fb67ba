"""``python -m solvers_bench study soft-limits``: how far the soft limits bend, with the penalty alone and exact.

Each case is one problem, horizon, rate limit and unknown payload, run three times in closed loop:
with the limit groups **hard**, **soft with the penalty alone** (``soft_mode = "penalty"``: one slack
per joint and group at the fixed ``l1``) and **soft exact** (``soft_mode = "exact"``, the default:
the hard version solved where a slack comes out positive, :mod:`mpcarm.control.soft`). For the soft
runs the table gives how far each soft group went past the limit the QP enforces (the plant's
speeds and angles against the backed-off bounds, the applied moves' change per step against
``du_max``), the steps the exact mode held by the hard version or had to bend, the tracking and
the controller's step time (one BLAS thread, runs one after the other). Where the hard run never
falls back the hard version is feasible at every step, and there the exact mode must bend nothing
beyond the hard run's own excess.

Why the penalty alone bends: a second pass of the penalty run solves the hard version of every
step whose slacks come out positive, and reports how many of them were feasible and, at the first
feasible one, the sum of the hard version's multipliers of the bent joint's rows over the horizon
and the largest single one, each against ``l1`` (the penalty is exact when ``l1`` exceeds the sum).
"""

from __future__ import annotations

import dataclasses as dc
import json
import sys
import time
import warnings
from pathlib import Path
from typing import Any

import numpy as np

from solvers_bench.grid import bench_problem, truncate
from solvers_bench.results import atomic_write_text

MODES = ("hard", "penalty", "exact")
TOL = {"velocity": 1e-3, "position": 1e-3, "du": 1e-6}
"""What counts as bent (the units of each group past the QP's limit), as ``SimulationResult.soft_limit_bends``."""


def cases(quick: bool) -> list[dict[str, Any]]:
    """The study's cases: by horizon (the fast move) and by rate limit (the paper demo)."""
    out = []
    horizons = (5, 10) if quick else (5, 10, 20, 80, 160)
    for N in horizons:
        out.append({"part": "horizon", "problem": "limits_fast_move", "N": N, "du": 20.0, "payload": 0.2,
                    "solver": "daqp" if N <= 20 else "riccati"})
    fractions = (1 / 2,) if quick else (1 / 2, 1 / 6, 1 / 12)
    for frac in fractions:
        out.append({"part": "rate limit", "problem": "paper_demo", "N": 10, "du_fraction": frac, "payload": 0.0,
                    "solver": "daqp"})
    for N in (10,) if quick else (5, 10, 20):  # the same under an unknown payload: the arm sags at the start
        out.append({"part": "rate limit, payload", "problem": "paper_demo", "N": N, "du_fraction": 1 / 6,
                    "payload": 0.2, "solver": "daqp"})
    return out


def _problem(case: dict[str, Any]) -> tuple[Any, Any, np.ndarray]:
    from mpcarm.arm.arm import Arm

    p = bench_problem(case["problem"])
    p = dc.replace(p, simulation=dc.replace(p.simulation, payload=case["payload"]))
    ref = p.make_reference(Arm(p.controller_arm()))
    if "du_fraction" in case:  # a share of what the reference's acceleration ramps ask, per joint
        need = np.abs(np.diff(np.diff(ref.qd, axis=0), axis=0)).max(axis=0) / p.Ts
        du = np.maximum(need * case["du_fraction"], 1e-3)
    else:
        du = np.full(ref.q.shape[1], case["du"])
    return p, ref, du


def _limits(p: Any, du: np.ndarray, mode: str) -> Any:
    soft = {g: (v or g == "du") and mode != "hard" for g, v in p.limits.soft.items()}
    return dc.replace(p.limits, du_max=du, soft=soft, soft_mode="penalty" if mode == "penalty" else "exact")


def _diagnose(p: Any, ref: Any, N: int, solver: str, du: np.ndarray, terminal: str) -> dict[str, Any]:
    """The penalty run again, the hard version solved at each step whose slacks are positive."""
    from mpcarm.arm.arm import Arm
    from mpcarm.control import MPC, soft
    from mpcarm.simulation.plant import Plant

    lim = _limits(p, du, "penalty")
    arm = Arm(p.controller_arm())
    ctrl = MPC(arm, horizon=N, Ts=p.Ts, weights=p.weights, solver=solver, limits=lim, estimator=p.estimator,
               terminal=terminal)
    plant = Plant(Arm(p.plant_arm()), p.Ts, p.simulation.substeps)
    hv = soft.HardVersion(ctrl.builder, solver, None, ctrl.builder.want_ls, ctrl.builder.want_dense)
    names = [f"{g.name} joint {a + 1}" for g in ctrl.builder.soft_groups for a in range(g.count)]
    x = ref.x0.copy()
    bent = feasible = 0
    first: dict[str, Any] | None = None
    worst = 0.0  # the largest sum / l1 over the bent steps with a feasible hard version
    for k in range(len(ref) - 1):
        r = ctrl.step(x, ref.window(k, N))
        if r.soft_limits == soft.BENT:
            bent += 1
            qp = ctrl.last_qp
            hqp, hsol, rej = hv.solve(ctrl.last_problem, None, None, True)
            if rej is None and hsol.y is not None:
                feasible += 1
                s = soft.slacks(qp, ctrl._z)
                j = int(np.argmax(s / hv.tolerance))
                y = np.abs(hsol.y[hv._slack_rows[j]]) * hqp.scale
                worst = max(worst, float(y.sum() / hv.base_l1[j]))
                if first is None:
                    first = {"step": k, "slack": names[j], "sum_over_l1": float(y.sum() / hv.base_l1[j]),
                             "max_over_l1": float(y.max() / hv.base_l1[j]),
                             "stages": int(np.sum(y > 1e-9 * max(y.max(), 1e-300)))}
        x, _ = plant.step(x, np.clip(r.tau, -ctrl.limits.tau_max, ctrl.limits.tau_max))
    return {"bent": bent, "feasible": feasible, "first": first, "worst_sum_over_l1": worst if feasible else None}


def run_case(case: dict[str, Any], max_steps: int | None) -> dict[str, Any]:
    """The three runs of a case and the penalty run's diagnosis."""
    from mpcarm.simulation import simulate

    p, ref, du = _problem(case)
    ref = truncate(ref, max_steps)
    row: dict[str, Any] = {**case, "du_max": du.tolist()}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        for mode in MODES:
            r = simulate(dc.replace(p, limits=_limits(p, du, mode)), solver=case["solver"], horizon=case["N"],
                         reference=ref)
            s = r.summary()
            exc = {g: float(np.max(v)) for g, v in r.limit_excess().items()}
            step = r.step_times[:, 3] * 1e3
            row[mode] = {"fallbacks": s["fallbacks"], "excess": exc, "soft_steps": s["soft_steps"],
                         "cartesian_max_mm": s["cartesian_max_mm"], "step_median_ms": float(np.median(step)),
                         "step_p99_ms": float(np.percentile(step, 99)), "bends": s["soft_limit_bends"]}
        row["diagnosis"] = _diagnose(p, ref, case["N"], case["solver"], du, p.terminal)
        row["diagnosis_no_terminal"] = _diagnose(p, ref, case["N"], case["solver"], du, "none")
    return row


def _du_text(row: dict[str, Any]) -> str:
    if "du_fraction" in row:
        return f"1/{round(1 / row['du_fraction'])} of the ramps"
    return f"{row['du']:g}"


def _exc(e: float, hard: float | None, tol: float) -> str:
    """An excess, bold where it is past the hard run's (or the limit, for the hard run itself) by more than tol."""
    return f"**{e:.3g}**" if hard is not None and e > max(hard, 0.0) + tol else f"{e:.3g}"


def report(rows: list[dict[str, Any]]) -> str:
    """The markdown tables of the study."""
    md = ["Every case is run three times in closed loop: the limit groups hard, soft with the penalty alone "
          "(`soft_mode = \"penalty\"`) and soft exact (`soft_mode = \"exact\"`, the default). The speed and "
          "position limits of `[limits]` stay soft in the soft runs, the rate limit `du_max` is made soft; the "
          "torque limit stays hard. The time law is the path-parameter one (the reference asks more than the "
          "limits allow), the payload is unknown to the controller.", "",
          "**Excess** is how far a soft group went past the limit the QP enforces, over the run: the plant's speeds "
          "(rad/s) and angles (rad) against the QP's backed-off bounds (`margin`), the applied moves' change per "
          "step (rad/s² per step) against `du_max`; negative: the margin left. A hard run's positive speed or position "
          "excess is model error (the plant, with its unknown payload, against the prediction), which the soft runs "
          "share. Bold: a soft run past the hard run's excess (or the limit) by more than the tolerance of a bent "
          f"limit ({TOL['velocity']:g} rad/s, {TOL['position']:g} rad, {TOL['du']:g} rad/s² per step).", "",
          "## Bend by horizon and by rate limit", "",
          "| part | problem | N | du_max | payload (kg) | solver | hard: fallbacks, speed / position / rate excess "
          "| penalty: speed / position / rate excess | exact: speed / position / rate excess "
          "| exact: steps held / bent | Cartesian max (mm) hard / penalty / exact |", "|" + "---|" * 11]
    for r in rows:
        cells = []
        for mode in MODES:
            e = r[mode]["excess"]
            h = r["hard"]["excess"]
            text = " / ".join(_exc(e[g], None if mode == "hard" else h[g], TOL[g])
                              for g in ("velocity", "position", "du"))
            cells.append(f"{r[mode]['fallbacks']}, {text}" if mode == "hard" else text)
        st = r["exact"]["soft_steps"] or {"held": 0, "bent": 0}
        md.append(f"| {r['part']} | {r['problem']} | {r['N']} | {_du_text(r)} | {r['payload']:g} | {r['solver']} | "
                  f"{cells[0]} | {cells[1]} | {cells[2]} | {st['held']} / {st['bent']} | "
                  + " / ".join(f"{r[m]['cartesian_max_mm']:.3g}" for m in MODES) + " |")
    md += ["", "Where the hard run has no fallback, its hard version was feasible at every step: there the exact "
           "mode's excess is the hard run's (no bold in its columns), while the penalty alone may bend. Where "
           "the hard run falls back, the limits cannot all be kept; the exact mode then bends them where the hard "
           "version is infeasible, and says so (`soft_limit_bends` in the run's summary, steps *bent*).", "",
           "## Why the penalty alone bends", "",
           "The penalty run again, the hard version solved at each step whose slacks came out positive (past their "
           "tolerance). *Sum / l1*: at the first such step with a feasible hard version, the sum over the horizon "
           "of the hard version's multipliers of the bent slack's rows, against the slack's `l1` (the penalty is "
           "exact only when `l1` exceeds it); *max / l1*: the largest single multiplier against `l1` (what one slack "
           "per stage would have to exceed); *stages*: how many rows of that joint carry a multiplier; *largest sum "
           "/ l1*: the largest sum against `l1` over all the bent steps with a feasible hard version. The same "
           "without the terminal cost (`terminal = \"none\"`, the paper's criterion) tells whether the terminal "
           "cost's pull is what bends the limits.", "",
           "| part | problem | N | du_max | terminal cost | steps bent | of them hard-feasible | first: step, slack "
           "| sum / l1 | max / l1 | stages | largest sum / l1 |", "|" + "---|" * 12]
    for r in rows:
        for label, key in (("on", "diagnosis"), ("none", "diagnosis_no_terminal")):
            d = r[key]
            f = d["first"]
            first = ("-", "-", "-", "-") if f is None else (f"{f['step']}, {f['slack']}", f"{f['sum_over_l1']:.3g}",
                                                            f"{f['max_over_l1']:.3g}", str(f["stages"]))
            worst = "-" if d["worst_sum_over_l1"] is None else f"{d['worst_sum_over_l1']:.3g}"
            md.append(f"| {r['part']} | {r['problem']} | {r['N']} | {_du_text(r)} | {label} | {d['bent']} | "
                      f"{d['feasible']} | " + " | ".join(first) + f" | {worst} |")
    md += ["", "## What it costs", "",
           "The controller's full step (model, build, solve, the acceptance check), median and p99 over the run, "
           "one BLAS thread, the runs one after the other; the exact mode's steps held by the hard version pay a "
           "second solve (the hard version's, its backend set up at the first such step, which is in the p99).", "",
           "| part | problem | N | du_max | solver | step median (ms) hard / penalty / exact "
           "| step p99 (ms) hard / penalty / exact |", "|---|---|---|---|---|---|---|"]
    for r in rows:
        md.append(f"| {r['part']} | {r['problem']} | {r['N']} | {_du_text(r)} | {r['solver']} | "
                  + " / ".join(f"{r[m]['step_median_ms']:.3g}" for m in MODES) + " | "
                  + " / ".join(f"{r[m]['step_p99_ms']:.3g}" for m in MODES) + " |")
    return "\n".join(md) + "\n"


def main_soft(out: Path, quick: bool, max_steps: int | None, command: str) -> Path:
    """Run the study (one BLAS thread, serially) and write ``soft_limits.md`` and ``soft_limits.json`` in ``out``."""
    from threadpoolctl import threadpool_limits

    out.mkdir(parents=True, exist_ok=True)
    rows = []
    t0 = time.perf_counter()
    with threadpool_limits(limits=1):
        for case in cases(quick):
            print(f"soft-limits: {case}", file=sys.stderr, flush=True)
            rows.append(run_case(case, max_steps if max_steps is not None else (80 if quick else None)))
    atomic_write_text(out / "soft_limits.json", json.dumps({"command": command, "rows": rows}, indent=1))
    md = report(rows)
    atomic_write_text(out / "soft_limits.md", f"# Soft limits: bend with the penalty alone and exact\n\n{md}")
    print(f"soft-limits: {time.perf_counter() - t0:.0f} s", file=sys.stderr)
    return out / "soft_limits.md"


def main(argv: list[str] | None = None) -> int:  # pragma: no cover - the CLI is solvers_bench.__main__
    """``python -m solvers_bench.study_soft ARGS``: the same as ``python -m solvers_bench study soft-limits ARGS``."""
    from solvers_bench.__main__ import main as bench_main

    return bench_main(["study", "soft-limits", *(sys.argv[1:] if argv is None else argv)])


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
