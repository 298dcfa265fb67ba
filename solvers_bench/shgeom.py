"""Shifted geometric mean of solve times, with qpbenchmark's convention for failures.

``shgeom(v, sh) = exp(mean(log(v + sh))) - sh`` (``qpbenchmark/shgeom.py``). qpbenchmark ranks
solvers by the shifted geometric mean of their run times, shift ``sh = 10``, where a problem a
solver did not solve counts at the test set's time limit, a time far above any success, and the
means are normalised so that the best solver scores 1.0 (``Results.build_shgeom_df``). Times of
successful solves are used as measured, never capped: a slow success is slow, and a failure is
worse than any success.

Here the times are in microseconds and ``sh = 10`` us. The time limit a failure counts at must
*dwarf* the successes: :func:`dwarfing_time_limit` gives the smallest limit (at least a stated
floor) for which a solver that fails half of the QPs scores worse than any solver that solves
them all, whatever its times: with every success at most ``t_max``, the solver that solves all
scores at most ``t_max``, and one that fails half scores at least ``sqrt((T + sh) sh) - sh``,
so ``(T + sh) sh >= (t_max + sh)**2`` is the condition.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

#: qpbenchmark's shift, in the unit of the times (microseconds here).
SHIFT = 10.0


def shgeom(v: np.ndarray, sh: float) -> float:
    """Shifted geometric mean of nonnegative values ``v`` with shift ``sh >= 1``.

    Raises
    ------
    ValueError
        A value is negative or not a number, or ``sh < 1``.
    """
    v = np.asarray(v, dtype=float)
    if np.isnan(v).any():
        raise ValueError(f"shifted geometric mean of values that are not numbers: {v}")
    if (v < 0.0).any():
        raise ValueError(f"negative values: {v[v < 0.0]}")
    if sh < 1.0:
        raise ValueError(f"invalid shift {sh=}")
    return float(np.exp(np.sum(np.log(v + sh)) / len(v)) - sh)


def dwarfing_time_limit(t_max: float, sh: float = SHIFT, floor: float = 0.0) -> float:
    """The smallest time limit ``T >= floor`` with ``(T + sh) sh >= (t_max + sh)**2``.

    Counting failures at such a ``T``, a solver that fails half the QPs (or more) scores worse
    than one that solves them all in at most ``t_max`` each.
    """
    if not (np.isfinite(t_max) and t_max >= 0.0):
        raise ValueError(f"the slowest success must be a nonnegative time, got {t_max}")
    # A relative margin of 1e-9 keeps the order strict through the rounding of exp and log.
    return max(float(floor), (t_max + sh) ** 2 / sh * (1.0 + 1e-9) - sh)


def normalised_shgeom(times: Mapping[str, np.ndarray], success: Mapping[str, np.ndarray], time_limit: float,
                      sh: float = SHIFT) -> dict[str, float]:
    """Shifted geometric means of each solver's times, failures at ``time_limit``, best solver = 1.0.

    Parameters
    ----------
    times, success : mapping solver -> array
        Times and success flags over the same test set (same order). The times of failures are
        not used (they may be NaN); those of successes are used as they are.
    time_limit : float
        The time a failure counts as (same unit as ``times``); it must dwarf every success
        (see :func:`dwarfing_time_limit`).
    sh : float
        Shift (same unit).

    Raises
    ------
    ValueError
        A success has no time or a negative one, or ``time_limit`` does not dwarf the slowest success.
    """
    values: dict[str, np.ndarray] = {}
    slowest = 0.0
    for name, t in times.items():
        t = np.asarray(t, dtype=float)
        ok = np.asarray(success[name], dtype=bool)
        if t.shape != ok.shape:
            raise ValueError(f"{name}: {t.shape[0]} times but {ok.shape[0]} success flags")
        good = t[ok]
        if not np.all(np.isfinite(good)) or (good < 0.0).any():
            raise ValueError(f"{name}: a successful solve has no time or a negative one")
        if good.size:
            slowest = max(slowest, float(good.max()))
        values[name] = np.where(ok, t, time_limit)
    need = dwarfing_time_limit(slowest, sh)
    if time_limit < need:
        raise ValueError(f"time limit {time_limit:g} does not dwarf the slowest success {slowest:g}: "
                         f"a failure must count at {need:g} or more (dwarfing_time_limit)")
    raw = {name: shgeom(v, sh) for name, v in values.items() if len(v)}
    best = max(min(raw.values()), np.finfo(float).tiny) if raw else 1.0
    return {k: v / best for k, v in raw.items()}
