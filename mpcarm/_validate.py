"""Validation of scalar inputs, shared by the modules that take numbers from users."""

from __future__ import annotations

import math

import numpy as np

from mpcarm.exceptions import ParameterError

NJ = 5


def number(field: str, value: object, *, lower: float | None = None, strict: bool = False) -> float:
    """``value`` as a finite float, or :class:`ParameterError` naming ``field``.

    Parameters
    ----------
    field : str
        Name reported in the error.
    value : object
        A real number; booleans and strings are refused (``float("3")`` would accept one).
    lower : float, optional
        Lower bound; ``strict`` makes it exclusive.
    """
    if isinstance(value, (bool, str, bytes)):
        raise ParameterError(field, f"must be a number, got {value!r}", value)
    try:
        v = float(value)  # type: ignore[arg-type]
    except (TypeError, ValueError) as exc:
        raise ParameterError(field, f"must be a number, got {value!r}", value) from exc
    if not math.isfinite(v):
        raise ParameterError(field, f"must be finite, got {value!r}", value)
    if lower is not None and (v <= lower if strict else v < lower):
        raise ParameterError(field, f"must be finite and {'>' if strict else '>='} {lower:g}, got {value!r}", value)
    return v


# -- the optimal-control problem's arrays (mpcarm.qp) ---------------------------------------
def horizon_steps(field: str, value: object, *, upper: int = 1000) -> int:
    """``value`` as a horizon (an integer in ``[1, upper]``), or :class:`ParameterError` naming ``field``."""
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or not 1 <= value <= upper:
        raise ParameterError(field, f"must be an integer in [1, {upper}], got {value!r}", value)
    return int(value)


def period(field: str, value: object, *, lower: float = 1e-5, upper: float = 1.0) -> float:
    """``value`` as a finite number of seconds in ``[lower, upper]``."""
    v = number(field, value)
    if not lower <= v <= upper:
        raise ParameterError(field, f"must lie in [{lower:g}, {upper:g}] s, got {value!r}", value)
    return v


def joint_bounds(field: str, value: object, *, finite: bool = True) -> np.ndarray:
    """``value`` broadcast to one number per joint, shape (5,); ``finite=False`` admits ``+-inf``."""
    try:
        arr = np.broadcast_to(np.asarray(value, dtype=float), (NJ,)).copy()
    except (TypeError, ValueError) as exc:
        raise ParameterError(field, f"must be a number or 5 numbers, got {value!r}", value) from exc
    bad = np.flatnonzero(np.isnan(arr) | (~np.isfinite(arr) if finite else False))
    if len(bad):
        j = int(bad[0])
        raise ParameterError(field, f"[{j}] (joint {j + 1}) must be {'finite' if finite else 'a number'}, "
                             f"got {arr[j]}", value)
    return arr


def ordered(field: str, lower: np.ndarray, upper: np.ndarray) -> None:
    """Raise :class:`ParameterError` naming the first joint whose ``lower`` exceeds its ``upper``."""
    bad = np.flatnonzero(lower > upper)
    if len(bad):
        j = int(bad[0])
        raise ParameterError(field, f"joint {j + 1}: lower bound {lower[j]} exceeds upper bound {upper[j]}",
                             (lower[j], upper[j]))


def weights(field: str, value: object, *, positive: bool) -> np.ndarray:
    """Five finite weights, ``> 0`` (``positive``) or ``>= 0``, from a number or 5 numbers."""
    arr = joint_bounds(field, value)
    bad = np.flatnonzero(arr <= 0 if positive else arr < 0)
    if len(bad):
        j = int(bad[0])
        raise ParameterError(field, f"every weight must be {'> 0' if positive else '>= 0'}; joint {j + 1} has "
                             f"{arr[j]}", value)
    return arr
