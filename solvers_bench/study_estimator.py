"""``python -m solvers_bench study estimator-class``: the disturbance estimator on and off over a class of plants.

Every member of the class is a shipped problem file with its ``[simulation]`` changed: an unknown
payload, a plant mass scale (masses and inertias), measurement noise (``noise_q`` rad and ten
times that in rad/s, several noise seeds). Each runs twice: with the estimator a problem file
gives by default (``[estimator]`` absent: the input disturbance, the filter assuming the
simulation's noise) and with ``disturbance = "off"`` (the paper's controller, the raw
measurement). Both runs of a seed see the same noise. The report gives, per run and aggregated,
the worst Cartesian error of the whole run (``cartesian_max_mm``), its RMS, the after-motion
offset (the largest error from 0.3 s after the motion's end to the end of the run) and whether
the estimator's worst error is at most the one without it.

The paths are ``paper_demo.toml`` and ``limits_fast_move.toml`` over the whole grid, and
``paper_demo_payload.toml`` at its own payload (it is ``paper_demo.toml`` with that payload), each
with the solver of its file. Apart from that grid, a few small disturbances (``Grid.small``) run
without noise on ``paper_demo`` and ``limits_fast_move``: the members near the threshold of the
estimator's gate (``mpcarm/control/estimation.py``, "The gate"), reported in a section of their
own. Runs go in parallel in a process pool; the rows are kept in ``OUT/estimator_class.csv`` (a
run already there is not run again) and the report is ``OUT/estimator_class.md`` (with
``--results DIR``, also ``DIR/estimator_class.md``).
"""

from __future__ import annotations

import dataclasses
import tomllib
from collections import defaultdict
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from solvers_bench import UserError
from solvers_bench.grid import problem_path
from solvers_bench.results import Table, atomic_write_text, read_rows

CSV = "estimator_class.csv"
REPORT = "estimator_class.md"
FIELDS = ("run", "problem", "solver", "payload", "mass_scale", "noise_q", "seed", "estimator", "status", "error",
          "steps", "cartesian_max_mm", "t_max_s", "cartesian_rms_mm", "after_motion_mm", "fallbacks")
AFTER_S = 0.3
"""The after-motion offset is the largest error from this long after the motion's end (s)."""
AFTER_TARGET_MM = 0.05
"""The after-motion offset the estimator must reach without measurement noise (mm)."""


@dataclasses.dataclass(frozen=True)
class Grid:
    """The class: payloads (kg), mass scales, noise levels (rad; ten times in rad/s) and seeds per path."""

    problems: tuple[str, ...] = ("paper_demo", "paper_demo_payload", "limits_fast_move")
    payloads: tuple[float, ...] = (0.0, 0.25, 0.5)
    mass_scales: tuple[float, ...] = (0.9, 1.0, 1.1, 1.2)
    noises: tuple[float, ...] = (0.0, 1e-5, 1e-4)
    seeds: int = 3
    """Noise seeds of each noisy member on the qr paths."""
    seeds_constrained: int = 1
    """Noise seeds on a constrained solver's path (its runs take far longer)."""
    own_payload: tuple[str, ...] = ("paper_demo_payload",)
    """Problems run at their file's own payload only."""
    small: tuple[tuple[float, float], ...] = ((0.05, 1.0), (0.005, 1.0), (0.0, 0.95), (0.0, 0.995), (0.0, 0.9965),
                                              (0.0, 0.997), (0.0, 0.998), (0.0, 0.9983), (0.0, 0.999), (0.0, 1.002),
                                              (0.0, 1.003), (0.0, 1.05))
    """Small disturbances, ``(payload, mass scale)``, run without noise on ``small_problems``: the members
    near the estimator gate's threshold (reported apart from the class grid)."""
    small_problems: tuple[str, ...] = ("paper_demo", "limits_fast_move")


FULL = Grid()
QUICK = Grid(payloads=(0.0, 0.5), mass_scales=(1.0, 1.2), noises=(0.0, 1e-4), seeds=1, small=())


def _file_data(problem: str) -> dict[str, Any]:
    path = problem_path(problem)
    if not path.exists():
        raise UserError(f"no problem file {path}")
    with path.open("rb") as fh:
        return tomllib.load(fh)


def make_runs(grid: Grid) -> list[dict[str, Any]]:
    """Every run of the class: one dict per (member, seed, estimator on/off)."""
    runs = []
    for prob in grid.problems:
        data = _file_data(prob)
        solver = data.get("mpc", {}).get("solver", "qr")
        own = float(data.get("simulation", {}).get("payload", 0.0))
        payloads = (own,) if prob in grid.own_payload else grid.payloads
        n_seeds = grid.seeds if solver in ("qr", "lqr") else grid.seeds_constrained
        for payload in payloads:
            for scale in grid.mass_scales:
                for noise in grid.noises:
                    for seed in range(1, (n_seeds if noise > 0 else 1) + 1):
                        for est in ("on", "off"):
                            runs.append({"run": f"{Path(prob).stem}__p{payload:g}__m{scale:g}__n{noise:g}__s{seed}"
                                                f"__{est}", "problem": prob, "solver": solver, "payload": payload,
                                         "mass_scale": scale, "noise_q": noise, "seed": seed, "estimator": est})
    for prob in grid.small_problems:
        if prob not in grid.problems:
            continue
        solver = _file_data(prob).get("mpc", {}).get("solver", "qr")
        for payload, scale in grid.small:
            for est in ("on", "off"):
                runs.append({"run": f"{Path(prob).stem}__p{payload:g}__m{scale:g}__n0__s1__{est}", "problem": prob,
                             "solver": solver, "payload": payload, "mass_scale": scale, "noise_q": 0.0, "seed": 1,
                             "estimator": est})
    # the long runs (a constrained solver) first, so that the pool ends together
    return sorted(runs, key=lambda r: r["solver"] in ("qr", "lqr"))


_REFERENCES: dict[str, Any] = {}


def run_one(run: dict[str, Any], max_steps: int | None = None) -> dict[str, Any]:
    """One closed-loop run of the class (in a worker); returns its CSV row."""
    import warnings

    from mpcarm.problem import problem_from_dict
    from mpcarm.simulation import simulate
    from solvers_bench.grid import truncate

    row = {k: run[k] for k in FIELDS if k in run}
    try:
        data = _file_data(run["problem"])
        sim = dict(data.get("simulation", {}))
        sim.update(payload=run["payload"], mass_scale=run["mass_scale"], noise_q=run["noise_q"],
                   noise_qd=10 * run["noise_q"], seed=run["seed"])
        data["simulation"] = sim
        if run["estimator"] == "off":
            data["estimator"] = {"disturbance": "off"}
        path = problem_path(run["problem"])
        p = problem_from_dict(data, source=str(path), base_dir=path.parent)
        if run["problem"] not in _REFERENCES:  # the reference does not depend on the plant
            _REFERENCES[run["problem"]] = p.make_reference()
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # a formulation warning of the file's solver, once per run
            r = simulate(p, reference=truncate(_REFERENCES[run["problem"]], max_steps))
    except Exception as exc:  # noqa: BLE001 - reported as a row
        return row | {"status": "error", "error": f"{type(exc).__name__}: {exc}"[:300]}
    e = r.cartesian_error() * 1e3
    end_motion = _REFERENCES[run["problem"]].t[-1] - p.hold_end  # of the whole reference (--max-steps: none)
    after = e[r.t >= end_motion + AFTER_S]
    s = r.summary()
    return row | {"status": "ok" if r.diverged is None else "diverged", "error": "", "steps": s["steps"],
                  "cartesian_max_mm": s["cartesian_max_mm"], "t_max_s": float(r.t[int(np.argmax(e))]),
                  "cartesian_rms_mm": s["cartesian_rms_mm"],
                  "after_motion_mm": float(np.max(after)) if len(after) else float("nan"),
                  "fallbacks": s["fallbacks"]}


def run_class(out: Path, runs: Sequence[dict[str, Any]], workers: int = 2, max_steps: int | None = None,
              progress: bool = True) -> tuple[int, int]:
    """Run the runs not yet in ``OUT/estimator_class.csv``, in parallel; rows are appended as they finish."""
    from concurrent.futures import ProcessPoolExecutor, as_completed

    from tqdm import tqdm

    table = Table(out / CSV, FIELDS, ("run",))
    todo = [r for r in runs if not table.done([r["run"]])]
    with tqdm(total=len(todo), desc="estimator class", unit="run", disable=not progress) as bar, \
            ProcessPoolExecutor(max_workers=workers) as pool:
        for fut in as_completed([pool.submit(run_one, r, max_steps) for r in todo]):
            table.append(fut.result())
            bar.update()
    return len(todo), len(runs) - len(todo)


def _f(row: dict[str, str], key: str) -> float:
    return float(row[key]) if row.get(key) not in (None, "") else float("nan")


def _member(row: dict[str, str]) -> tuple[str, float, float, float]:
    return row["problem"], float(row["payload"]), float(row["mass_scale"]), float(row["noise_q"])


def _same(p: dict[str, Any]) -> bool:
    """The pair's two runs have the same worst error and RMS (the estimator's gate never engaged)."""
    return all(p["on"][k] == p["off"][k] for k in ("cartesian_max_mm", "cartesian_rms_mm", "after_motion_mm"))


def pairs(rows: Sequence[dict[str, str]]) -> list[dict[str, Any]]:
    """The on and off runs of every (member, seed), with the comparison: the report's data."""
    by: dict[tuple, dict[str, dict[str, str]]] = defaultdict(dict)
    for r in rows:
        by[(*_member(r), int(r["seed"]))][r["estimator"]] = r
    out = []
    for key, runs in sorted(by.items()):
        on, off = runs.get("on"), runs.get("off")
        if on is None or off is None:
            continue
        ok = on["status"] == "ok" and off["status"] != "error"
        out.append({"member": key[:4], "seed": key[4], "on": on, "off": off, "complete": ok,
                    "held": ok and (off["status"] == "diverged"
                                    or _f(on, "cartesian_max_mm") <= _f(off, "cartesian_max_mm"))})
    return out


def write_report(out: Path, grid: Grid) -> Path:
    """Write ``OUT/estimator_class.md`` from the CSV rows."""
    rows = read_rows(out / CSV)
    every = pairs(rows)
    small_keys = {(p, float(a), float(m)) for p in grid.small_problems for a, m in grid.small}

    def in_grid(p: dict[str, Any]) -> bool:
        prob, payload, scale, _ = p["member"]
        own = prob in grid.own_payload
        return (prob in grid.problems and scale in grid.mass_scales and p["member"][3] in grid.noises
                and (own or payload in grid.payloads))

    ps = [p for p in every if in_grid(p)]
    small = [p for p in every if not in_grid(p) and p["member"][:3] in small_keys and p["complete"]]
    errors = [r for r in rows if r["status"] == "error"]
    held = [p for p in ps if p["held"]]
    failed = [p for p in ps if not p["held"]]
    quiet = [p for p in ps if p["member"][3] == 0.0 and p["complete"]]
    after_ok = [p for p in quiet if _f(p["on"], "after_motion_mm") <= AFTER_TARGET_MM]
    mm = lambda v: f"{v:.4f}"  # noqa: E731
    md = ["# The disturbance estimator over a class of plants", "",
          f"The class: payload {', '.join(f'{x:g}' for x in grid.payloads)} kg unknown to the "
          f"controller; plant masses and inertias scaled by {', '.join(f'{x:g}' for x in grid.mass_scales)}; "
          f"measurement noise {', '.join(f'{x:g}' for x in grid.noises)} rad on the angles and ten times that in "
          f"rad/s on the speeds ({grid.seeds} noise seed(s) per noisy member on the qr paths, "
          f"{grid.seeds_constrained} on the constrained one, the same noise for both runs of a seed); the "
          f"problem files {', '.join(f'`{p}`' for p in grid.problems)} with their own solvers "
          f"({', '.join(f'`{p}`' for p in grid.own_payload)} at its own payload only: it is `paper_demo` with "
          "that payload). *on*: the estimator a problem file gives by default (`[estimator]` absent: the input "
          "disturbance, the filter assuming the simulation's noise); *off*: `disturbance = \"off\"`, the "
          "paper's controller. *max*: the largest Cartesian error of the run (the first hold counting like any "
          f"other part); *RMS*: over the run; *after*: the largest error from {AFTER_S:g} s after the motion's "
          "end to the end of the run. *on <= off*: the estimator's max at most the max without it.", "",
          "## Summary", "",
          f"- Runs compared (on and off of one member and seed): {len(ps)}; on <= off held in {len(held)}"
          + (f", not in {len(failed)} (listed below)." if failed else "."),
          f"- After-motion offset without noise at most {AFTER_TARGET_MM:g} mm with the estimator: "
          f"{len(after_ok)} of {len(quiet)} runs (worst "
          f"{mm(max((_f(p['on'], 'after_motion_mm') for p in quiet), default=float('nan')))} mm)."]
    nominal = [p for p in failed if p["member"][1] == 0.0 and p["member"][2] == 1.0]
    if failed:
        md.append(f"- Of the runs where it did not, {len(nominal)} are of the member without a disturbance (no "
                  "payload, mass scale 1: the plant is the controller's model, the estimator has nothing to "
                  "remove).")
    undisturbed = [p for p in ps if p["complete"] and p["member"][1] == 0.0 and p["member"][2] == 1.0]
    if undisturbed:
        md.append(f"- The member without a disturbance: the run with the estimator is the run without it (the same "
                  f"max and RMS, to the last digit) in {sum(_same(p) for p in undisturbed)} of {len(undisturbed)} "
                  "runs (the estimator's gate did not engage).")
    disturbed = [p for p in ps if p["complete"] and not (p["member"][1] == 0.0 and p["member"][2] == 1.0)]
    if disturbed:
        ratio = max(_f(p["on"], "cartesian_max_mm") / _f(p["off"], "cartesian_max_mm") for p in disturbed)
        md.append(f"- Members with a disturbance: on <= off held in {sum(p['held'] for p in disturbed)} of "
                  f"{len(disturbed)} runs; the largest ratio of the max, on/off: {ratio:.3f}.")
    if errors:
        md.append(f"- Runs that raised: {len(errors)} ({'; '.join(r['run'] + ': ' + r['error'] for r in errors)}).")
    md += ["", "Worst over the class, per path and noise level (the largest max of its runs, on and off; the "
           "largest ratio on/off of a run's max; after: the largest after-motion offset):", "",
           "| problem | noise (rad) | runs | on <= off | worst max on (mm) | worst max off (mm) | largest on/off "
           "| worst after on (mm) | worst after off (mm) |", "|" + "---|" * 9]
    agg: dict[tuple[str, float], list[dict[str, Any]]] = defaultdict(list)
    for p in ps:
        if p["complete"]:
            agg[(p["member"][0], p["member"][3])].append(p)
    for (prob, noise), group in sorted(agg.items()):
        on_max = [_f(p["on"], "cartesian_max_mm") for p in group]
        off_max = [_f(p["off"], "cartesian_max_mm") for p in group]
        md.append(f"| {prob} | {noise:g} | {len(group)} | {sum(p['held'] for p in group)} | {mm(max(on_max))} "
                  f"| {mm(max(off_max))} | {max(a / b for a, b in zip(on_max, off_max, strict=True)):.3f} | "
                  f"{mm(max(_f(p['on'], 'after_motion_mm') for p in group))} | "
                  f"{mm(max(_f(p['off'], 'after_motion_mm') for p in group))} |")
    if failed:
        md += ["", "## Runs where the estimator's worst error was larger", "",
               "| problem | payload (kg) | mass scale | noise (rad) | seed | max on (mm) | at (s) | max off (mm) "
               "| at (s) | on - off (mm) |", "|" + "---|" * 10]
        for p in failed:
            prob, payload, scale, noise = p["member"]
            on, off = p["on"], p["off"]
            md.append(f"| {prob} | {payload:g} | {scale:g} | {noise:g} | {p['seed']} | "
                      f"{mm(_f(on, 'cartesian_max_mm'))} | {_f(on, 't_max_s'):.2f} | "
                      f"{mm(_f(off, 'cartesian_max_mm'))} | {_f(off, 't_max_s'):.2f} | "
                      f"{_f(on, 'cartesian_max_mm') - _f(off, 'cartesian_max_mm'):+.5f} |")
    md += ["", "## Every member", "",
           "Over a member's seeds: the largest max and after-motion offset, the mean RMS, and in how many seeds "
           "on <= off held.", "",
           "| problem | payload (kg) | mass scale | noise (rad) | seeds | on <= off | max on (mm) | max off (mm) "
           "| RMS on (mm) | RMS off (mm) | after on (mm) | after off (mm) |", "|" + "---|" * 12]
    members: dict[tuple, list[dict[str, Any]]] = defaultdict(list)
    for p in ps:
        members[p["member"]].append(p)
    for (prob, payload, scale, noise), group in sorted(members.items()):
        def worst(side: str, key: str, group: list[dict[str, Any]] = group) -> str:
            return mm(max(_f(p[side], key) for p in group))

        def mean(side: str, key: str, group: list[dict[str, Any]] = group) -> str:
            return mm(float(np.mean([_f(p[side], key) for p in group])))

        md.append(f"| {prob} | {payload:g} | {scale:g} | {noise:g} | {len(group)} | "
                  f"{sum(p['held'] for p in group)}/{len(group)} | {worst('on', 'cartesian_max_mm')} | "
                  f"{worst('off', 'cartesian_max_mm')} | {mean('on', 'cartesian_rms_mm')} | "
                  f"{mean('off', 'cartesian_rms_mm')} | {worst('on', 'after_motion_mm')} | "
                  f"{worst('off', 'after_motion_mm')} |")
    if small:
        held_small = [p for p in small if p["held"]]
        after_small = [p for p in small if _f(p["on"], "after_motion_mm") <= AFTER_TARGET_MM]
        md += ["", "## Small disturbances", "",
               "Members outside the grid above with a small disturbance, without noise, near the threshold of the "
               "estimator's gate and its materiality test (`mpcarm/control/estimation.py`, \"The gate\"; "
               "`offset_tol`): below them the estimator plans from the measurement, as without it, and the two runs "
               "are the same (*same*: equal max and RMS); above them the disturbance is compensated. "
               f"on <= off held in {len(held_small)} of {len(small)}; after-motion "
               f"offset at most {AFTER_TARGET_MM:g} mm with the estimator in {len(after_small)} of {len(small)}.", "",
               "| problem | payload (kg) | mass scale | max on (mm) | max off (mm) | on - off (mm) | after on (mm) "
               "| after off (mm) | same |", "|" + "---|" * 9]
        for p in sorted(small, key=lambda p: p["member"]):
            prob, payload, scale, _ = p["member"]
            on, off = p["on"], p["off"]
            md.append(f"| {prob} | {payload:g} | {scale:g} | {mm(_f(on, 'cartesian_max_mm'))} | "
                      f"{mm(_f(off, 'cartesian_max_mm'))} | "
                      f"{_f(on, 'cartesian_max_mm') - _f(off, 'cartesian_max_mm'):+.5f} | "
                      f"{mm(_f(on, 'after_motion_mm'))} | {mm(_f(off, 'after_motion_mm'))} | "
                      f"{'yes' if _same(p) else 'no'} |")
    diverged = [r["run"] for r in rows if r["status"] == "diverged"]
    if diverged:
        md += ["", f"Runs stopped by the divergence check: {', '.join(diverged)} (an *off* run that diverged "
               "counts as on <= off)."]
    text = "\n".join(md) + "\n"
    atomic_write_text(out / REPORT, text)
    return out / REPORT


def main_estimator_class(out: Path, quick: bool, problems: Sequence[str] | None, max_steps: int | None,
                         command: str, workers: int = 2, progress: bool = True) -> Path:
    """Run the class (``QUICK`` with ``quick``) and write its report; returns the report's path."""
    grid = QUICK if quick else FULL
    if problems:
        grid = dataclasses.replace(grid, problems=tuple(problems))
    if max_steps is not None and max_steps < 1:
        raise UserError("--max-steps must be >= 1")
    out.mkdir(parents=True, exist_ok=True)
    run_class(out, make_runs(grid), workers, max_steps, progress)
    return write_report(out, grid)
