"""The closed-loop pass: one timed simulation per grid cell, one CSV row per run.

Runs are serial, with one BLAS thread, and timed with ``time.perf_counter`` inside
:func:`mpcarm.simulation.simulate` (``step_times``); the first ``grid.warmup`` steps are left
out of the timing statistics (the simulation has already done one untimed step to load the
kernels). The per-step times of every run are kept in ``steps/KEY.npz`` for the plots, with the
run's motion (``t``, ``q``, ``y``, ``y_ref``: what :class:`mpcarm.report.view.RunData` holds, and
``problem_file``) for its 3-D view (the report writes ``views/KEY.html``, :func:`run_data`), and the
QPs of the capture runs in ``qps/`` for the open-loop pass.
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any

import numpy as np

from solvers_bench.grid import (
    UNCONSTRAINED,
    Cell,
    Grid,
    bench_problem,
    closed_loop_cells,
    in_grid,
    problem_name,
    supports_warm_start,
    truncate,
)
from solvers_bench.results import (
    CLOSED_CSV,
    QP_DIR,
    QP_INDEX,
    STEPS_DIR,
    Table,
    atomic_save_npz,
    atomic_write_text,
    read_rows,
)

PARTS = ("model", "build", "solve", "total")
KEY = ("problem", "backend", "formulation", "horizon", "start", "repeat")
FIELDS = (*KEY, "status", "error", "steps", "timed_steps", "Ts_ms",
          *(f"{p}_{s}_ms" for p in PARTS for s in ("median", "p99", "max")),
          "deadline_misses", "fallbacks", "inaccurate", "iterations_median", "iterations_max", "statuses",
          "cartesian_rms_mm", "cartesian_max_mm", "path_deviation_max_mm", "path_deviation_rms_mm",
          "joint_rms_rad", "joint_max_rad", "tau_limit_excess", "qd_limit_excess", "q_limit_excess", "max_abs_tau",
          "energy_tau2_Ts", "wall_s",
          "captured_qps")


def cell_id(cell: Cell) -> str:
    """A file-name-safe id of a cell."""
    return (f"{cell.problem}__{cell.backend.replace(':', '-')}__{cell.formulation}__N{cell.horizon}"
            f"__{cell.start.replace('/', '')}__r{cell.repeat}")


class _Problems:
    """Problems and their (truncated) references, loaded once."""

    def __init__(self, grid: Grid) -> None:
        self.grid = grid
        self._cache: dict[str, tuple[Any, Any]] = {}

    def get(self, name: str) -> tuple[Any, Any]:
        if name not in self._cache:
            src = next((p for p in self.grid.problems if problem_name(p) == name), name)
            problem = bench_problem(src)
            ref = problem.make_reference()
            self._cache[name] = (problem, truncate(ref, self.grid.max_steps))
        return self._cache[name]


def run_cell(cell: Cell, grid: Grid, problems: _Problems, out: Path, capture: bool) -> dict[str, Any]:
    """Simulate one cell and return its CSV row (also writes ``steps/`` and, if ``capture``, ``qps/``)."""
    from mpcarm.simulation import simulate

    problem, reference = problems.get(cell.problem)
    row: dict[str, Any] = dict(zip(KEY, cell.key(), strict=True))
    t0 = time.perf_counter()
    try:
        res = simulate(problem, solver=cell.backend, horizon=cell.horizon, reference=reference,
                       formulation=None if cell.backend in UNCONSTRAINED else cell.formulation,
                       capture_every=grid.capture_every if capture else None, warm_start=cell.start != "cold")
    except Exception as exc:  # noqa: BLE001 - a backend that cannot run is a row, not a crash
        row.update(status="error", error=f"{type(exc).__name__}: {exc}"[:300], wall_s=time.perf_counter() - t0)
        return row
    s = res.summary()
    st = res.step_times[grid.warmup:] if len(res.step_times) > grid.warmup else res.step_times
    ms = st * 1e3
    row.update(status="ok", error="", steps=s["steps"], timed_steps=len(st), Ts_ms=problem.Ts * 1e3)
    for i, p in enumerate(PARTS):
        row[f"{p}_median_ms"] = float(np.median(ms[:, i]))
        row[f"{p}_p99_ms"] = float(np.percentile(ms[:, i], 99))
        row[f"{p}_max_ms"] = float(np.max(ms[:, i]))
    its = res.iterations[grid.warmup:] if res.iterations is not None else None
    row.update(
        deadline_misses=int(np.sum(st[:, 3] > problem.Ts)), fallbacks=s["fallbacks"], inaccurate=s["inaccurate"],
        iterations_median=float(np.median(its)) if its is not None and len(its) and np.all(its >= 0) else "",
        iterations_max=int(np.max(its)) if its is not None and len(its) and np.all(its >= 0) else "",
        statuses=s["statuses"],
        **{k: s[k] for k in ("cartesian_rms_mm", "cartesian_max_mm", "path_deviation_max_mm",
                             "path_deviation_rms_mm", "joint_rms_rad", "joint_max_rad",
                             "tau_limit_excess", "qd_limit_excess", "q_limit_excess", "max_abs_tau",
                             "energy_tau2_Ts")},
        wall_s=time.perf_counter() - t0, captured_qps=len(res.qps),
    )
    atomic_save_npz(out / STEPS_DIR / f"{cell_id(cell)}.npz", step_times=res.step_times,
                    status=res.status.astype("U32"),
                    warmup=np.array(grid.warmup), **motion_arrays(res))
    if capture and res.qps:
        _save_qps(out, cell, res.qps)
    return row


MOTION = ("t", "q", "y", "y_ref")
"""The arrays of a run its view needs (:class:`mpcarm.report.view.RunData`), kept in ``steps/KEY.npz``."""


def motion_arrays(result: Any) -> dict[str, np.ndarray]:
    """The run's :data:`MOTION` arrays and its problem file (``problem_file``, "" when not from a file)."""
    src = result.problem.source
    return {k: np.asarray(getattr(result, k)) for k in MOTION} | {
        "problem_file": np.array("" if src is None else str(Path(src).resolve()))}


def run_data(steps_file: Path, problems: dict[str, Any]) -> Any:
    """The :class:`mpcarm.report.view.RunData` of a run from its ``steps/KEY.npz``, or None.

    Parameters
    ----------
    steps_file : pathlib.Path
        The run's file.
    problems : dict
        Problems loaded so far by file (filled here): the arm is rebuilt once per problem file.

    Returns
    -------
    RunData or None
        None when the file holds no motion (a results directory of an older harness) or names no
        problem file that exists.
    """
    from mpcarm.report.view import RunData

    with np.load(steps_file) as d:
        if not set(MOTION) <= set(d.files) or "problem_file" not in d.files:
            return None
        arrays = {k: np.asarray(d[k]) for k in MOTION}
        src = str(d["problem_file"])
    if not src or not Path(src).is_file():
        return None
    if src not in problems:
        problems[src] = bench_problem(src)
    return RunData(problems[src], **arrays)


def _save_qps(out: Path, cell: Cell, qps: list) -> None:
    """Write captured QPs to ``qps/`` and rewrite ``qps/index.csv`` (atomically)."""
    qdir = out / QP_DIR
    qdir.mkdir(parents=True, exist_ok=True)
    rows = [r for r in read_rows(qdir / QP_INDEX)
            if (r["problem"], r["formulation"], r["horizon"]) != (cell.problem, cell.formulation, str(cell.horizon))]
    for step, qp in qps:
        name = f"{cell.problem}__{cell.formulation}__N{cell.horizon}__k{step:05d}.npz"
        qp.save(qdir / name)
        rows.append({"file": name, "problem": cell.problem, "formulation": cell.formulation,
                     "horizon": str(cell.horizon), "step": str(step), "n": str(qp.n), "m": str(qp.m),
                     "source_backend": cell.backend})
    cols = ["file", "problem", "formulation", "horizon", "step", "n", "m", "source_backend"]
    text = ",".join(cols) + "\n" + "".join(",".join(r[c] for c in cols) + "\n" for r in rows)
    atomic_write_text(qdir / QP_INDEX, text)


def capture_backend(grid: Grid, available: list[str]) -> str | None:
    """The backend whose runs supply the captured QPs: ``grid.capture_backend`` or the first constrained one.

    Its repeat-0 runs are captured: the warm ones when it supports warm starts, else the cold ones
    (clarabel, the default, is an interior-point solver without warm start).
    """
    cands = [grid.capture_backend] + [b for b in grid.backends if b not in UNCONSTRAINED]
    return next((b for b in cands if b in available and b in grid.backends), None)


def run_closed_loop(grid: Grid, out: Path, available: list[str], progress: bool = True) -> tuple[int, int]:
    """Run every cell of the grid that is not yet in ``closed_loop.csv``.

    Returns
    -------
    (ran, skipped) : tuple of int
        Cells run now, and cells already done.
    """
    from tqdm import tqdm

    cells, excluded = closed_loop_cells(grid, available)
    table = Table(out / CLOSED_CSV, FIELDS, KEY)
    todo = [c for c in cells if not table.done(c.key())]
    cap = capture_backend(grid, available)
    problems = _Problems(grid)
    atomic_write_text(out / "excluded.json", json.dumps([list(e) for e in excluded], indent=1) + "\n")
    for cell in tqdm(todo, desc="closed loop", unit="run", disable=not progress):
        # captured with or without the open-loop pass, so that `export` works after `run --no-open-loop`
        capture = (cell.backend == cap and cell.repeat == 0 and in_grid(cell, grid)
                   and (cell.start == "warm" or not supports_warm_start(cell.backend)))
        table.append(run_cell(cell, grid, problems, out, capture))
    return len(todo), len(cells) - len(todo)
