"""Equations of predictions, eq. (23)-(24): ``Y_{k+1} = F_k x_k + G_k U_k``.

``F = [CA; CA^2; ...; CA^N]`` and ``G`` is block lower-triangular Toeplitz with the Markov
parameters ``H_i = C A^(i-1) B`` on its i-th block diagonal. The Markov parameters need N
matrix products (one per step of the horizon); ``G`` is then assembled by one gather from
a block-index table, with no Python loop over its N^2 blocks.
"""

from __future__ import annotations

import numpy as np


def block_toeplitz_index(horizon: int) -> np.ndarray:
    """Index table (N, N) of the Markov parameter in each block of G; ``N`` = zero block."""
    i = np.arange(horizon)
    idx = i[:, None] - i[None, :]
    return np.where(idx >= 0, idx, horizon)


def markov_parameters(A: np.ndarray, B: np.ndarray, C: np.ndarray, horizon: int) -> tuple[np.ndarray, np.ndarray]:
    """``C A^i`` for i = 1..N and ``C A^(i-1) B`` for i = 1..N.

    Returns
    -------
    CA : numpy.ndarray, shape (N, ny, nx)
    H : numpy.ndarray, shape (N, ny, nu)
    """
    ny, nx = C.shape
    CA = np.empty((horizon + 1, ny, nx))
    CA[0] = C
    for i in range(horizon):  # one product per horizon step
        CA[i + 1] = CA[i] @ A
    return CA[1:], CA[:-1] @ B


def prediction_matrices(
    A: np.ndarray, B: np.ndarray, C: np.ndarray, horizon: int, index: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """F (N ny, nx) and G (N ny, N nu) of eq. (24) for a model frozen over the horizon.

    Parameters
    ----------
    A, B, C : numpy.ndarray
        Discrete model of eq. (16), shapes (nx, nx), (nx, nu), (ny, nx).
    horizon : int
        Prediction horizon N (steps).
    index : numpy.ndarray, optional
        Precomputed :func:`block_toeplitz_index` (saves work when called every step).
    """
    ny, nx = C.shape
    nu = B.shape[1]
    CA, H = markov_parameters(A, B, C, horizon)
    if index is None:
        index = block_toeplitz_index(horizon)
    blocks = np.concatenate([H, np.zeros((1, ny, nu))])[index]  # (N, N, ny, nu)
    G = blocks.transpose(0, 2, 1, 3).reshape(horizon * ny, horizon * nu)
    return CA.reshape(horizon * ny, nx), G
