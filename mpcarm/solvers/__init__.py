"""QP backends of the constrained MPC, behind one interface (:class:`Backend`).

Built in: ``"qr"`` (the paper's unconstrained square-root solution), ``"osqp"``,
``"clarabel"`` and ``"daqp"`` through their own APIs, ``"qpsolvers:<name>"`` for every solver
qpsolvers finds installed, and ``"cvxpy"`` / ``"cvxpy:<SOLVER>"`` (a DPP-parametrised problem).
Third-party backends register through the entry-point group ``mpcarm.solvers`` (see
``docs/adding_a_backend.md``). A backend whose package is missing never breaks the import: it
is simply not listed by :func:`available`.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable
from importlib import metadata

from mpcarm.exceptions import SolverNotFound
from mpcarm.solvers.base import Backend, Solution, SolverSettings, Status

ENTRY_POINT_GROUP = "mpcarm.solvers"

# name -> (module, class, pip extra hint)
_BUILTIN = {
    "qr": ("mpcarm.solvers.qr_", "QRBackend", ""),
    "osqp": ("mpcarm.solvers.osqp_", "OSQPBackend", "pip install osqp"),
    "clarabel": ("mpcarm.solvers.clarabel_", "ClarabelBackend", "pip install clarabel"),
    "daqp": ("mpcarm.solvers.daqp_", "DAQPBackend", "pip install daqp"),
}
_FAMILIES = {
    "qpsolvers": ("mpcarm.solvers.qpsolvers_",
                  "pip install 'mpcarm[solvers]' (all of daqp, proxqp, piqp, quadprog, highs)"),
    "cvxpy": ("mpcarm.solvers.cvxpy_", "pip install cvxpy"),
}
# pip extras of mpcarm that add a qpsolvers sub-solver (pyproject.toml)
_EXTRAS = {"daqp": "daqp", "proxqp": "proxqp", "piqp": "piqp", "quadprog": "quadprog", "highs": "highs"}
_registry: dict[str, Callable[..., Backend]] = {}


def register(name: str, factory: Callable[..., Backend]) -> None:
    """Register a backend factory ``factory(settings) -> Backend`` under ``name``."""
    _registry[name] = factory


def _load_builtin(name: str) -> Callable[..., Backend] | None:
    module, cls, _ = _BUILTIN[name]
    try:
        return getattr(importlib.import_module(module), cls)
    except ImportError:
        return None


def _entry_points() -> dict[str, Callable[..., Backend]]:
    found = {}
    for ep in metadata.entry_points(group=ENTRY_POINT_GROUP):
        try:
            found[ep.name] = ep.load()
        except Exception:  # noqa: BLE001 - a broken plug-in must not break mpcarm
            continue
    return found


def _family_names(family: str) -> list[str]:
    module, _ = _FAMILIES[family]
    try:
        mod = importlib.import_module(module)
    except ImportError:
        return []
    return [f"{family}:{n}" for n in mod.installed()] + ([family] if family == "cvxpy" else [])


def available() -> list[str]:
    """Names of the installed backends, e.g. ``["qr", "osqp", "clarabel", "daqp", "qpsolvers:daqp", ..., "cvxpy"]``."""
    names = [n for n in _BUILTIN if _load_builtin(n) is not None]
    for family in _FAMILIES:
        names += _family_names(family)
    names += [n for n in list(_registry) + list(_entry_points()) if n not in names]
    return names


def get_backend(name: str, settings: SolverSettings | None = None) -> Backend:
    """Instantiate the backend ``name``.

    Raises
    ------
    SolverNotFound
        Unknown or not installed; the message lists the installed backends and the pip
        extra that would add the missing one.
    """
    if name in _registry:
        return _registry[name](settings)
    if settings is None and (name in _BUILTIN or name.partition(":")[0] in _FAMILIES):
        settings = SolverSettings.default(name)
    if name in _BUILTIN:
        factory = _load_builtin(name)
        if factory is None:
            raise SolverNotFound(name, available(), f"Install it with: {_BUILTIN[name][2]}.")
        return factory(settings)
    family, _, sub = name.partition(":")
    if family in _FAMILIES:
        if name not in _family_names(family):
            extra = _EXTRAS.get(sub) if family == "qpsolvers" else None
            hint = f"pip install 'mpcarm[{extra}]'" if extra else _FAMILIES[family][1]
            raise SolverNotFound(name, available(), f"Install it with: {hint}.")
        module = importlib.import_module(_FAMILIES[family][0])
        return module.make(sub or None, settings)
    eps = _entry_points()
    if name in eps:
        return eps[name](settings)
    raise SolverNotFound(name, available(), "Third-party backends register under the entry-point group "
                         f"'{ENTRY_POINT_GROUP}' (docs/adding_a_backend.md).")


__all__ = [
    "ENTRY_POINT_GROUP",
    "Backend",
    "Solution",
    "SolverSettings",
    "Status",
    "available",
    "get_backend",
    "register",
]
