"""Validation of scalar inputs, shared by the modules that take numbers from users."""

from __future__ import annotations

import math

from mpcarm.exceptions import ParameterError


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
