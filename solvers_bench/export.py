"""``python -m solvers_bench export RESULTS_DIR --out DIR``: the captured QPs as a documented ``.npz`` test set.

One file per QP (written by ``mpcarm.qp.QP.save``; CSC parts of P (upper triangle) and
A, q, l, u, formulation, scalings), one ``NAME.solution.npz`` per QP with the reference primal
``x`` and dual ``y`` of a tight DAQP solve, and ``index.csv``. The format is in docs/benchmarks.md;
it needs numpy and scipy only to read.
"""

from __future__ import annotations

import csv
import io
import shutil
from pathlib import Path

import numpy as np

from solvers_bench.results import QP_DIR, QP_INDEX, atomic_save_npz, atomic_write_text, read_rows

COLUMNS = ("file", "solution", "problem", "formulation", "horizon", "step", "n", "m", "ref_status",
           "ref_objective", "ref_objective_J", "ref_primal", "ref_dual")


def export(results: Path, out: Path, backend: str = "qpsolvers:daqp") -> int:
    """Copy the captured QPs of ``results`` to ``out`` with reference solutions; return the number of QPs."""
    from tqdm import tqdm

    from mpcarm.qp import QP
    from mpcarm.solvers import SolverSettings, get_backend

    index = read_rows(results / QP_DIR / QP_INDEX)
    if not index:
        raise FileNotFoundError(f"no captured QPs in {results / QP_DIR} (run `python -m solvers_bench run` first)")
    out.mkdir(parents=True, exist_ok=True)
    rows = []
    for r in tqdm(index, desc="export", unit="QP"):
        src = results / QP_DIR / r["file"]
        shutil.copyfile(src, out / f".{r['file']}.tmp")
        (out / f".{r['file']}.tmp").replace(out / r["file"])
        qp = QP.load(src)
        b = get_backend(backend, SolverSettings.tight())
        b.setup(qp)
        sol = b.solve()
        ok = sol.x is not None and sol.y is not None
        sol_name = r["file"].replace(".npz", ".solution.npz")
        if ok:
            atomic_save_npz(out / sol_name, x=sol.x, y=sol.y)
            res = qp.residuals(sol.x, sol.y)
            raw = float(0.5 * sol.x @ qp.hess_dot(sol.x) + qp.q @ sol.x)
        rows.append({"file": r["file"], "solution": sol_name if ok else "", "problem": r["problem"],
                     "formulation": r["formulation"], "horizon": r["horizon"], "step": r["step"], "n": r["n"],
                     "m": r["m"], "ref_status": str(sol.status), "ref_objective": repr(raw) if ok else "",
                     "ref_objective_J": repr(qp.objective(sol.x)) if ok else "",
                     "ref_primal": repr(res["primal"]) if ok else "", "ref_dual": repr(res["dual"]) if ok else ""})
    buf = io.StringIO()
    w = csv.DictWriter(buf, COLUMNS)
    w.writeheader()
    w.writerows(rows)
    atomic_write_text(out / "index.csv", buf.getvalue())
    return len(rows)


def load_qp(path: str | Path) -> dict[str, object]:
    """Read one exported QP with numpy and scipy only: P (full symmetric), q, A, l, u and the metadata."""
    import scipy.sparse as sp

    with np.load(path) as d:
        P = sp.csc_matrix((d["P_data"], d["P_indices"], d["P_indptr"]), shape=tuple(d["P_shape"]))
        A = sp.csc_matrix((d["A_data"], d["A_indices"], d["A_indptr"]), shape=tuple(d["A_shape"]))
        return {"P": (P + sp.triu(P, 1).T).tocsc(), "q": d["q"], "A": A, "l": d["l"], "u": d["u"],
                "formulation": str(d["formulation"]), "scale": float(d["scale"]), "constant": float(d["constant"])}
