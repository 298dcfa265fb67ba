"""Helpers of the robot-model tests (tests/test_robots.py, tests/test_mujoco_plant.py)."""

from __future__ import annotations

import math

import numpy as np

from mpcarm.model import PinocchioModel


def random_q(model: PinocchioModel, rng: np.random.Generator, margin: float = 0.0) -> np.ndarray:
    """A configuration within the limits (within +-pi on an unbounded joint), ``margin`` of each range left free."""
    lo = np.where(np.isfinite(model.q_min), model.q_min, -math.pi)
    hi = np.where(np.isfinite(model.q_max), model.q_max, math.pi)
    span = hi - lo
    return rng.uniform(lo + margin * span, hi - margin * span)


def rel(a: np.ndarray, b: np.ndarray) -> float:
    """Relative difference ``|a - b| / |b|``."""
    return float(np.linalg.norm(a - b) / max(np.linalg.norm(b), 1e-300))
