"""What to install for a missing backend: true per sub-solver.

An mpcarm extra is named only where ``pyproject.toml`` defines it (:data:`EXTRAS`); otherwise
the hint names the real pip package, read from the installed qpsolvers' own metadata (its
extra for that solver lists the package it imports), with a note when the solver needs a
commercial licence.
"""

from __future__ import annotations

import importlib
import importlib.util
import re
from importlib import metadata

EXTRAS = {"proxqp": "proxqp", "piqp": "piqp", "quadprog": "quadprog", "highs": "highs"}
"""qpsolvers sub-solver -> the extra of mpcarm (``pyproject.toml``) that installs it."""

SOLVERS_EXTRA = "pip install 'mpcarm[solvers]' (proxqp, piqp, quadprog, highs)"
"""The aggregate extra of the optional qpsolvers sub-solvers."""

QPSOLVERS_EXTRA_OF = {"jaxopt_osqp": "jaxopt"}
"""qpsolvers sub-solvers whose qpsolvers extra has another name."""

QPSOLVERS_MODULES = {
    "clarabel": "clarabel", "copt": "coptpy", "cvxopt": "cvxopt", "daqp": "daqp", "ecos": "ecos",
    "gurobi": "gurobipy", "highs": "highspy", "hpipm": "hpipm_python", "jaxopt_osqp": "jaxopt", "kvxopt": "kvxopt",
    "mosek": "mosek", "nppro": "nppro", "osqp": "osqp", "pdhcg": "pdhcg", "piqp": "piqp", "proxqp": "proxsuite",
    "pyqpmad": "pyqpmad", "qpalm": "qpalm", "qpax": "qpax", "qpoases": "qpoases", "qpswift": "qpSWIFT",
    "qtqp": "qtqp", "quadprog": "quadprog", "scs": "scs", "sip": "sip_qp_python",
}
"""qpsolvers sub-solver -> the module qpsolvers imports for it (``qpsolvers/solvers/<name>_.py``)."""

LICENCE = {
    "gurobi": "commercial: it needs a Gurobi licence",
    "mosek": "commercial: it needs a MOSEK licence, free for academic use",
    "copt": "commercial: it needs a COPT licence",
    "cplex": "commercial: it needs a CPLEX licence",
    "xpress": "commercial: it needs a FICO Xpress licence",
    "knitro": "commercial: it needs an Artelys Knitro licence",
}
"""Sub-solvers that need a licence besides the pip package."""

QPSOLVERS_DOCS = "https://qpsolvers.github.io/qpsolvers/supported-solvers.html"
CVXPY_DOCS = "https://www.cvxpy.org/install/"


def qpsolvers_packages(sub: str) -> list[str]:
    """The pip packages qpsolvers' extra for ``sub`` requires (its installed metadata), or ``[]``."""
    extra = QPSOLVERS_EXTRA_OF.get(sub, sub)
    try:
        requires = metadata.requires("qpsolvers") or []
    except metadata.PackageNotFoundError:
        return []
    names = []
    for req in requires:
        spec, _, marker = req.partition(";")
        if re.search(r"""extra\s*==\s*["']""" + re.escape(extra) + r"""["']""", marker):
            m = re.match(r"\s*([A-Za-z0-9][A-Za-z0-9._-]*)", spec)
            if m and not m.group(1).startswith("qpsolvers"):
                names.append(m.group(1))
    return names


def import_failure(module: str) -> str | None:
    """Why ``module``, which is installed, fails to import; ``None`` if it is missing or imports."""
    try:
        if importlib.util.find_spec(module) is None:
            return None
    except (ImportError, ValueError):
        return None
    try:
        importlib.import_module(module)
    except Exception as exc:  # noqa: BLE001 - reported, not raised
        return f"{type(exc).__name__}: {exc}"
    return None


def _install(sub: str, packages: list[str]) -> str:
    note = f" ({LICENCE[sub]})" if sub in LICENCE else ""
    return f"Install it with: pip install {' '.join(packages)}{note}."


def qpsolvers_hint(sub: str) -> str:
    """What to do for ``qpsolvers:<sub>`` that qpsolvers does not list as available."""
    module = QPSOLVERS_MODULES.get(sub)
    if module is None:
        return (f"qpsolvers knows no solver {sub!r} (its solvers: {', '.join(sorted(QPSOLVERS_MODULES))}); "
                f"the optional ones mpcarm tests: {SOLVERS_EXTRA}.")
    broken = import_failure(module)
    if broken is not None:
        return f"Its package {module!r} is installed but fails to import: {broken}."
    if sub in EXTRAS:
        return f"Install it with: pip install 'mpcarm[{EXTRAS[sub]}]'."
    packages = qpsolvers_packages(sub)
    if packages:
        return _install(sub, packages)
    return f"qpsolvers' extras do not install it; see {QPSOLVERS_DOCS}."


def cvxpy_hint(sub: str) -> str:
    """What to do for ``cvxpy:<SUB>`` that CVXPY does not list as an installed QP solver."""
    lower = sub.lower()
    if lower in QPSOLVERS_MODULES:  # the same Python package serves CVXPY and qpsolvers
        broken = import_failure(QPSOLVERS_MODULES[lower])
        if broken is not None:
            return f"Its package {QPSOLVERS_MODULES[lower]!r} is installed but fails to import: {broken}."
        packages = qpsolvers_packages(lower)
        if packages:
            return _install(lower, packages)
    note = f" ({LICENCE[lower]})" if lower in LICENCE else ""
    return f"CVXPY lists no installed QP solver {sub!r}{note}; see {CVXPY_DOCS} for what to install."
