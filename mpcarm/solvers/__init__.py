"""QP backends of the constrained MPC, behind one interface (:class:`Backend`).

Built in: ``"qr"`` (the paper's unconstrained square-root solution), ``"lqr"`` (the same solution by
a Riccati recursion, linear in N), ``"riccati"`` (an interior point method with a Riccati recursion
over the stages of the sparse QP, compiled here), ``"osqp"``,
``"clarabel"`` and ``"daqp"`` through their own APIs, ``"qpsolvers:<name>"`` for every solver
qpsolvers finds installed, and ``"cvxpy"`` / ``"cvxpy:<SOLVER>"`` (a DPP-parametrised problem).
Third-party backends register through the entry-point group ``mpcarm.solvers`` (see
``docs/adding_a_backend.md``). A backend whose package is missing, or a plug-in that fails to
load, never breaks the import: it is simply not listed by :func:`available`, and asking for it
by name raises :class:`mpcarm.SolverNotFound` with what to install or the import error.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable
from importlib import metadata

from mpcarm.exceptions import SolverNotFound
from mpcarm.solvers import _hints
from mpcarm.solvers.base import Backend, FeasiblePoint, Solution, SolverSettings, Status

ENTRY_POINT_GROUP = "mpcarm.solvers"

# name -> (module, class, pip hint "pip install <package>": the package is also the module it imports)
_BUILTIN = {
    "qr": ("mpcarm.solvers.qr_", "QRBackend", ""),
    "osqp": ("mpcarm.solvers.osqp_", "OSQPBackend", "pip install osqp"),
    "clarabel": ("mpcarm.solvers.clarabel_", "ClarabelBackend", "pip install clarabel"),
    "daqp": ("mpcarm.solvers.daqp_", "DAQPBackend", "pip install daqp"),
    "riccati": ("mpcarm.solvers.riccati_", "RiccatiBackend", ""),
    "lqr": ("mpcarm.solvers.lqr_", "LQRBackend", ""),
}
_FAMILIES = {
    "qpsolvers": ("mpcarm.solvers.qpsolvers_", "pip install qpsolvers"),
    "cvxpy": ("mpcarm.solvers.cvxpy_", "pip install cvxpy"),
}
_registry: dict[str, Callable[..., Backend]] = {}
_load_errors: dict[str, str] = {}
"""Backend or family name -> why its module failed to import (other than its package missing)."""


def register(name: str, factory: Callable[..., Backend]) -> None:
    """Register a backend factory ``factory(settings) -> Backend`` under ``name``."""
    _registry[name] = factory


def _import(name: str, module: str, hint: str) -> object | None:
    """``module``, or ``None`` when it fails to import.

    A failure other than its package (the last word of ``hint``) missing is kept in
    ``_load_errors[name]``, for the :class:`SolverNotFound` of that name.
    """
    try:
        mod = importlib.import_module(module)
    except ImportError as exc:
        package = hint.split()[-1] if hint else None
        missing = isinstance(exc, ModuleNotFoundError) and exc.name is not None \
            and exc.name.partition(".")[0] == package
        if missing:
            _load_errors.pop(name, None)
        else:
            _load_errors[name] = f"{type(exc).__name__}: {exc}"
        return None
    _load_errors.pop(name, None)
    return mod


def _load_builtin(name: str) -> Callable[..., Backend] | None:
    module, cls, hint = _BUILTIN[name]
    mod = _import(name, module, hint)
    return None if mod is None else getattr(mod, cls)


def _entry_points() -> dict[str, Callable[..., Backend]]:
    found = {}
    for ep in metadata.entry_points(group=ENTRY_POINT_GROUP):
        try:
            found[ep.name] = ep.load()
            _load_errors.pop(ep.name, None)
        except Exception as exc:  # noqa: BLE001 - a broken plug-in must not break mpcarm; kept for its name
            _load_errors[ep.name] = f"{type(exc).__name__}: {exc} (entry point {ep.name} = {ep.value!r})"
    return found


def _not_found(name: str, hint: str) -> SolverNotFound:
    return SolverNotFound(name, available(), hint, import_error=_load_errors.get(name, ""))


def _family_names(family: str) -> list[str]:
    module, hint = _FAMILIES[family]
    mod = _import(family, module, hint)
    if mod is None:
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
            raise _not_found(name, f"Install it with: {_BUILTIN[name][2]}.")
        return factory(settings)
    family, _, sub = name.partition(":")
    if family in _FAMILIES:
        if name not in _family_names(family):
            if family in _load_errors:  # the family's own module fails to import
                raise SolverNotFound(name, available(), import_error=_load_errors[family])
            if not _importable(_FAMILIES[family][0]):
                hint = f"Install it with: {_FAMILIES[family][1]}."
            elif family == "qpsolvers":
                hint = _hints.qpsolvers_hint(sub)
            else:
                hint = _hints.cvxpy_hint(sub)
            raise SolverNotFound(name, available(), hint)
        module = importlib.import_module(_FAMILIES[family][0])
        return module.make(sub or None, settings)
    eps = _entry_points()
    if name in eps:
        return eps[name](settings)
    raise _not_found(name, "Third-party backends register under the entry-point group "
                     f"'{ENTRY_POINT_GROUP}' (docs/adding_a_backend.md).")


def _importable(module: str) -> bool:
    try:
        importlib.import_module(module)
    except ImportError:
        return False
    return True


__all__ = [
    "ENTRY_POINT_GROUP",
    "Backend",
    "FeasiblePoint",
    "Solution",
    "SolverSettings",
    "Status",
    "available",
    "get_backend",
    "register",
]
