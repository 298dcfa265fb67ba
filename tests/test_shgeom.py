"""The shifted geometric mean ranks as qpbenchmark's does: successes uncapped, failures far behind."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from solvers_bench.shgeom import SHIFT, dwarfing_time_limit, normalised_shgeom, shgeom

# Solve times in microseconds, from sub-microsecond to far beyond the control period.
TIMES = st.floats(min_value=0.0, max_value=5e6, allow_nan=False, allow_infinity=False)


@settings(max_examples=300, deadline=None)
@given(n=st.integers(1, 30), data=st.data())
def test_failing_half_never_outranks_solving_all(n: int, data: st.DataObject) -> None:
    m = 2 * n
    all_times = np.array(data.draw(st.lists(TIMES, min_size=m, max_size=m)))
    half_times = np.array(data.draw(st.lists(TIMES, min_size=m, max_size=m)))
    failed = data.draw(st.lists(st.integers(0, m - 1), min_size=n, max_size=m, unique=True))
    half_ok = np.ones(m, dtype=bool)
    half_ok[failed] = False  # at least half of the QPs failed
    slowest = max(all_times.max(), half_times[half_ok].max(initial=0.0))
    limit = dwarfing_time_limit(slowest, SHIFT, floor=data.draw(st.sampled_from([0.0, 1e7])))
    norm = normalised_shgeom({"all": all_times, "half": half_times}, {"all": np.ones(m, bool), "half": half_ok},
                             limit)
    assert norm["half"] >= norm["all"]


@settings(max_examples=200, deadline=None)
@given(times=st.lists(TIMES, min_size=1, max_size=20), factor=st.floats(1.01, 100.0))
def test_successes_are_not_capped(times: list[float], factor: float) -> None:
    """Slower successes score worse, however slow (the old code tied everything slower than Ts)."""
    t = np.array(times) + 1.0
    ok = np.ones(len(t), dtype=bool)
    limit = dwarfing_time_limit(float(t.max() * factor), SHIFT)
    norm = normalised_shgeom({"fast": t, "slow": t * factor}, {"fast": ok, "slow": ok}, limit)
    assert norm["fast"] == 1.0 and norm["slow"] > 1.0


def test_definition_and_errors() -> None:
    v = np.array([1.0, 10.0, 100.0])
    assert shgeom(v, 10.0) == pytest.approx(np.exp(np.mean(np.log(v + 10.0))) - 10.0)
    for bad in (np.array([-1.0]), np.array([np.nan])):
        with pytest.raises(ValueError):
            shgeom(bad, 10.0)
    ok = np.array([True, True])
    with pytest.raises(ValueError, match="does not dwarf"):
        normalised_shgeom({"a": np.array([1.0, 1e4])}, {"a": ok}, time_limit=1e4)
    with pytest.raises(ValueError, match="no time"):
        normalised_shgeom({"a": np.array([1.0, np.nan])}, {"a": ok}, time_limit=1e9)
    # a failure's time is not used: NaN there is fine, and it counts at the limit
    norm = normalised_shgeom({"a": np.array([1.0, 2.0]), "b": np.array([1.0, np.nan])},
                             {"a": ok, "b": np.array([True, False])}, time_limit=1e6)
    assert norm["a"] == 1.0
    assert norm["b"] == pytest.approx(shgeom(np.array([1.0, 1e6]), SHIFT) / shgeom(np.array([1.0, 2.0]), SHIFT))
