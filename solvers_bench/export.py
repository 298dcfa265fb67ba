"""``python -m solvers_bench export RESULTS_DIR --out DIR``: the captured QPs as a documented ``.npz`` test set.

One file per QP (written by ``mpcarm.qp.QP.save``; CSC parts of P (upper triangle) and
A, q, l, u, formulation, scalings), one ``NAME.solution.npz`` per QP with the reference primal
``x`` and dual ``y`` of a tight DAQP solve, ``index.csv`` and ``README.md`` (the format, the sign
convention, the rows free on both sides, the licence, and the machine and versions that produced
the set). The format is also in docs/benchmarks.md; it needs numpy and scipy only to read.
"""

from __future__ import annotations

import csv
import io
import json
import shutil
from pathlib import Path

import numpy as np

from solvers_bench.results import MACHINE_JSON, QP_DIR, QP_INDEX, atomic_save_npz, atomic_write_text, read_rows

COLUMNS = ("file", "solution", "problem", "formulation", "horizon", "step", "n", "m", "ref_status",
           "ref_objective", "ref_objective_J", "ref_primal", "ref_dual")

LICENCE = "MIT"
"""Licence of the exported data: that of mpcarm (``pyproject.toml``), whose code generated it."""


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
    free = {r["file"]: _free_rows(QP.load(out / r["file"])) for r in rows}
    atomic_write_text(out / "README.md", readme(results, rows, free, backend))
    return len(rows)


def _free_rows(qp: object) -> list[int]:
    """Rows of ``l <= A z <= u`` with both sides infinite (``l = -inf`` and ``u = +inf``)."""
    return np.flatnonzero(np.isneginf(qp.l) & np.isposinf(qp.u)).tolist()  # type: ignore[attr-defined]


def _ranges(idx: list[int]) -> str:
    """``[3, 4, 5, 9]`` as ``3-5, 9``."""
    out: list[str] = []
    for i in idx:
        if out and int(out[-1].split("-")[-1]) == i - 1:
            out[-1] = f"{out[-1].split('-')[0]}-{i}"
        else:
            out.append(str(i))
    return ", ".join(out)


def _machine_line(info: dict) -> str:
    blas = ", ".join(f"{b.get('internal_api')} {b.get('version')}" for b in info.get("blas", []))
    vers = ", ".join(f"{k} {v}" for k, v in info.get("versions", {}).items() if v)
    return (f"{info.get('cpu', '?')}, {info.get('cores', '?')} cores, Python {info.get('python', '?')}, "
            f"BLAS {blas or '?'}; {vers or 'versions not recorded'}")


def readme(results: Path, rows: list[dict[str, str]], free: dict[str, list[int]], backend: str) -> str:
    """The ``README.md`` of an exported test set (format, conventions, licence, provenance).

    Parameters
    ----------
    results : pathlib.Path
        The results directory the QPs were captured in (its ``machine.json`` is the capture's provenance).
    rows : list of dict
        The rows of the set's ``index.csv``.
    free : dict of str to list of int
        Per QP file, the rows free on both sides.
    backend : str
        The backend of the reference solutions.

    Returns
    -------
    str
        Markdown text.
    """
    from solvers_bench.micro import machine_info
    from solvers_bench.results import package_versions

    capture = json.loads((results / MACHINE_JSON).read_text()) if (results / MACHINE_JSON).exists() else {}
    here = machine_info() | {"versions": package_versions()}
    forms = sorted({r["formulation"] for r in rows})
    probs = sorted({r["problem"] for r in rows})
    with_free = {f: v for f, v in free.items() if v}
    free_steps = sorted({r["step"] for r in rows if r["file"] in with_free})
    lines = [
        "# mpcarm QP test set", "",
        f"{len(rows)} convex QPs captured from closed-loop MPC runs of mpcarm (a 5-DOF arm; problems "
        f"{', '.join(probs)}; formulations {', '.join(forms)}), each with a reference solution. `index.csv` "
        "lists them.", "",
        "## Format", "",
        "Every QP is `min ½ z'Pz + q'z  s.t.  l ≤ A z ≤ u`, one `numpy.savez_compressed` file "
        "`PROBLEM__FORMULATION__NN__kSTEP.npz` with:", "",
        "- `P_data`, `P_indices`, `P_indptr`, `P_shape`: P in CSC, **upper triangle only** (OSQP's convention); "
        "the Hessian is `P + triu(P, 1)'`.",
        "- `A_data`, `A_indices`, `A_indptr`, `A_shape`: A in CSC.",
        "- **Explicit zeros are kept** in P and A: the sparsity pattern is fixed for a controller and filled "
        "with each step's values, so stored entries may be 0.0. Do not `eliminate_zeros()` if you compare "
        "patterns or `nnz` across QPs of the same run; a solver may drop them.",
        "- `q`, `l`, `u`: dense vectors; `-inf` / `inf` on a free side, `l == u` on an equality row.",
        "- `formulation`: `condensed` (z = the inputs U and the slacks) or `sparse` (z = the state deviations, "
        "the inputs times Ts and the slacks; the dynamics are equality rows).",
        "- `scale`, `constant`: the controller's criterion is `J = scale · (½ z'Pz + q'z) + constant`.",
        "- `u_scale`, `u_slice`, `s_slice`: `u_slice` and `s_slice` are int arrays `[start, stop]` (Python "
        "half-open ranges): the inputs are `U = u_scale · z[u_slice[0]:u_slice[1]]`, the slacks "
        "`z[s_slice[0]:s_slice[1]]` (an empty range when the limits are hard).", "",
        "Every `NAME.solution.npz` holds `x` (primal) and `y` (dual) of a tight solve by "
        f"`{backend}` (`SolverSettings.tight()`); `index.csv` gives its status, `ref_objective` "
        "(½ x'Px + q'x), `ref_objective_J` (J) and its KKT residuals `ref_primal`, `ref_dual` (inf-norm).", "",
        "## Sign convention of y", "",
        "OSQP's: `P x + q + A'y = 0`, `y_i > 0` where the upper bound `u_i` is active, `y_i < 0` where the "
        "lower bound `l_i` is active, 0 on an inactive row (any sign on an equality).", "",
        "## Rows free on both sides", "",
    ]
    if with_free:
        lines += [
            f"{len(with_free)} QP(s) (step(s) {', '.join(free_steps)}) have rows with `l = -inf` **and** "
            "`u = +inf`: the first move's rate-limit rows `u_0 − u_prev`, which have no previous input at the "
            "first step of a run. They constrain nothing; a solver that refuses such rows can drop them "
            "(their multipliers are 0).", "",
            "| file | free rows |", "|---|---|",
            *(f"| {f} | {_ranges(v)} |" for f, v in sorted(with_free.items())), "",
        ]
    else:
        lines += ["None in this set: every row has at least one finite side.", ""]
    lines += [
        "## Reading one with numpy and scipy", "",
        "```python",
        "import numpy as np, scipy.sparse as sp",
        f'd = np.load("{rows[0]["file"] if rows else "QP.npz"}")',
        'P = sp.csc_matrix((d["P_data"], d["P_indices"], d["P_indptr"]), shape=tuple(d["P_shape"]))',
        "P = P + sp.triu(P, 1).T                                  # the full symmetric Hessian",
        'A = sp.csc_matrix((d["A_data"], d["A_indices"], d["A_indptr"]), shape=tuple(d["A_shape"]))',
        'q, l, u = d["q"], d["l"], d["u"]',
        "```", "",
        "## Licence", "",
        f"The data are released under the {LICENCE} licence, the licence of mpcarm, whose code generated "
        "them (`license` in mpcarm's `pyproject.toml`).", "",
        "## Provenance", "",
        f"- Captured by `{capture.get('command', '?')}` on {capture.get('date', '?')}: "
        f"{_machine_line(capture) if capture else 'no machine.json in the results directory'}.",
        f"- Reference solutions computed on {_machine_line(here)}.", "",
    ]
    return "\n".join(lines)


def load_qp(path: str | Path) -> dict[str, object]:
    """Read one exported QP with numpy and scipy only: P (full symmetric), q, A, l, u and the metadata."""
    import scipy.sparse as sp

    with np.load(path) as d:
        P = sp.csc_matrix((d["P_data"], d["P_indices"], d["P_indptr"]), shape=tuple(d["P_shape"]))
        A = sp.csc_matrix((d["A_data"], d["A_indices"], d["A_indptr"]), shape=tuple(d["A_shape"]))
        return {"P": (P + sp.triu(P, 1).T).tocsc(), "q": d["q"], "A": A, "l": d["l"], "u": d["u"],
                "formulation": str(d["formulation"]), "scale": float(d["scale"]), "constant": float(d["constant"])}
