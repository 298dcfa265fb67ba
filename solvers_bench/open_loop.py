"""The open-loop pass: every captured QP fed to every backend, cold and warm, qpbenchmark-style.

Cold: a new backend per QP, ``setup`` then ``solve``. Warm: the backend is set up on the
previous captured QP of the same run and solved, then ``update`` to this QP,
``warm_start`` from the previous solution, and ``solve``. The time of a row is the
``perf_counter`` wall time of that work (Python wrapper included); the solver's own
``solve_time`` is kept too. A row succeeds when the status is ok AND the KKT residuals
(``QP.residuals``, inf-norms) are within the tolerances below.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import numpy as np

from solvers_bench.grid import Grid, excluded
from solvers_bench.results import OPEN_CSV, QP_DIR, QP_INDEX, Table, read_rows

#: Success tolerances on the primal residual, dual residual and complementarity (absolute, inf-norm).
TOL_PRIMAL = 1e-4
TOL_DUAL = 1e-4
TOL_COMPL = 1e-4

KEY = ("problem", "formulation", "horizon", "step", "backend", "start")
FIELDS = (*KEY, "n", "m", "status", "success", "time_ms", "solver_solve_ms", "solver_setup_ms", "iterations",
          "primal", "dual", "complementarity", "dual_sign", "objective", "error")


def _residual_row(qp: Any, sol: Any) -> dict[str, Any]:
    if sol.x is None or sol.y is None or not np.all(np.isfinite(sol.x)) or not np.all(np.isfinite(sol.y)):
        return {"primal": float("inf"), "dual": float("inf"), "complementarity": float("inf"),
                "dual_sign": float("inf"), "objective": ""}
    r = qp.residuals(sol.x, sol.y)
    return {**r, "objective": qp.objective(sol.x)}


def solve_one(backend: str, qp: Any, prev: tuple[Any, Any] | None = None) -> tuple[dict[str, Any], Any]:
    """Solve ``qp`` with a fresh backend (``prev=None``) or warm from ``prev = (previous QP, its solution)``.

    Returns
    -------
    row : dict
        Status, success, times, iterations and residuals.
    solution : mpcarm.solvers.Solution or None
    """
    from mpcarm.solvers import get_backend

    b = get_backend(backend)
    clock = time.perf_counter
    try:
        if prev is None:
            t0 = clock()
            b.setup(qp)
            sol = b.solve()
            dt = clock() - t0
        else:
            pqp, _ = prev
            b.setup(pqp)
            psol = b.solve()
            t0 = clock()
            b.update(qp)
            b.warm_start(psol.x, psol.y)
            sol = b.solve()
            dt = clock() - t0
    except Exception as exc:  # noqa: BLE001 - a failing solver is a failed row
        return {"status": "error", "success": False, "time_ms": float("nan"), "error": f"{type(exc).__name__}: {exc}"
                [:200]}, None
    row = {"status": str(sol.status), "time_ms": dt * 1e3, "solver_solve_ms": sol.solve_time * 1e3,
           "solver_setup_ms": sol.setup_time * 1e3, "iterations": "" if sol.iterations is None else sol.iterations,
           **_residual_row(qp, sol), "error": ""}
    row["success"] = bool(sol.status.ok and row["primal"] <= TOL_PRIMAL and row["dual"] <= TOL_DUAL
                          and row["complementarity"] <= TOL_COMPL)
    return row, sol


def run_open_loop(grid: Grid, out: Path, available: list[str], progress: bool = True) -> tuple[int, int]:
    """Solve every captured QP in ``out/qps`` with every constrained backend of the grid, cold and warm.

    Returns
    -------
    (ran, skipped) : tuple of int
    """
    from tqdm import tqdm

    from mpcarm.qp import QP

    index = read_rows(out / QP_DIR / QP_INDEX)
    seqs: dict[tuple[str, str, str], list[dict[str, str]]] = {}
    for r in index:
        seqs.setdefault((r["problem"], r["formulation"], r["horizon"]), []).append(r)
    backends = [b for b in grid.backends if b != "qr" and b in available]
    table = Table(out / OPEN_CSV, FIELDS, KEY)
    jobs = []
    for (prob, form, h), rows in seqs.items():
        rows.sort(key=lambda r: int(r["step"]))
        for i, r in enumerate(rows):
            for b in backends:
                if excluded(b, form):
                    continue
                for start in ("cold", "warm"):
                    if start == "warm" and i == 0:
                        continue
                    key = (prob, form, h, r["step"], b, start)
                    if not table.done(key):
                        jobs.append((key, r, rows[i - 1] if start == "warm" else None))
    cache: dict[str, Any] = {}

    def load(name: str) -> Any:
        if name not in cache:
            if len(cache) > 64:
                cache.clear()
            cache[name] = QP.load(out / QP_DIR / name)
        return cache[name]

    for key, r, prev in tqdm(jobs, desc="open loop", unit="QP", disable=not progress):
        qp = load(r["file"])
        prev_pair = None
        if prev is not None:
            prev_pair = (load(prev["file"]), None)
        row, _ = solve_one(key[4], qp, prev_pair)
        table.append({**dict(zip(KEY, key, strict=True)), "n": r["n"], "m": r["m"], **row})
    return len(jobs), len(table) - len(jobs)
