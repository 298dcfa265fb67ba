"""Shifted geometric mean, as in qpbenchmark (``qpbenchmark/shgeom.py``).

``shgeom(v, sh) = exp(mean(log(v + sh))) - sh``. Used on solve times with the shift ``sh``
in the unit of the times; failures are counted at a timeout value; the means are then
normalised so that the best solver scores 1.0.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np


def shgeom(v: np.ndarray, sh: float) -> float:
    """Shifted geometric mean of nonnegative values ``v`` with shift ``sh >= 1``."""
    v = np.asarray(v, dtype=float)
    if (v < 0.0).any():
        raise ValueError(f"negative values: {v[v < 0.0]}")
    if sh < 1.0:
        raise ValueError(f"invalid shift {sh=}")
    return float(np.exp(np.sum(np.log(v + sh)) / len(v)) - sh)


def normalised_shgeom(times: Mapping[str, np.ndarray], success: Mapping[str, np.ndarray], timeout: float,
                      sh: float = 10.0) -> dict[str, float]:
    """Shifted geometric means of each solver's times, failures at ``timeout``, best solver = 1.0.

    Parameters
    ----------
    times, success : mapping solver -> array
        Times and success flags over the same test set (same order).
    timeout : float
        The time a failure counts as (same unit as ``times``).
    sh : float
        Shift (same unit).
    """
    raw = {}
    for name, t in times.items():
        t = np.where(np.asarray(success[name], dtype=bool), np.minimum(np.asarray(t, dtype=float), timeout), timeout)
        raw[name] = shgeom(np.nan_to_num(t, nan=timeout), sh)
    best = min(raw.values()) if raw else 1.0
    return {k: v / best for k, v in raw.items()}
