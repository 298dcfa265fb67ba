"""The QP of one controller step: ``min z'Pz/2 + q'z  s.t.  l <= A z <= u``.

Every formulation (:mod:`mpcarm.qp.condensed`, :mod:`mpcarm.qp.sparse`) produces this one type,
in the OSQP form, with P (upper triangle stored) and A in CSC with a **fixed sparsity pattern**,
explicit zeros kept, so that a backend set up once can be updated in place at every step.
``J = scale (z' P z / 2 + q' z) + constant`` is the criterion (18) plus the slack penalties: the
objective is divided by ``scale`` (the largest diagonal entry of the unscaled Hessian's input
block); this changes neither the minimiser nor the constraints. :meth:`QP.save` writes a QP to
``.npz`` and :meth:`QP.load` reads it back.
"""

from __future__ import annotations

import zipfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import scipy.sparse as sp

from mpcarm.exceptions import ParameterError
from mpcarm.qp import _kernel

FORMULATIONS = ("condensed", "sparse")
"""The QP formulations of one step's optimal-control problem."""

_NPZ_KEYS = ("P_data", "P_indices", "P_indptr", "P_shape", "q", "A_data", "A_indices", "A_indptr", "A_shape",
             "l", "u", "formulation", "constant", "scale", "u_scale", "u_slice", "s_slice")


@dataclass
class QP:
    """One QP ``min z'Pz/2 + q'z  s.t.  l <= A z <= u``.

    Attributes
    ----------
    P : scipy.sparse.csc_matrix, shape (n, n)
        Upper triangle of the Hessian (fixed pattern, explicit zeros kept), as OSQP takes it: every
        backend reads each stored entry as one of a symmetric pair, so a QP built by hand must
        not store entries below the diagonal (:meth:`load` rejects them).
    q : numpy.ndarray, shape (n,)
    A : scipy.sparse.csc_matrix, shape (m, n)
    l, u : numpy.ndarray, shape (m,)
        Bounds; ``-inf``/``inf`` for a free side; ``l == u`` for an equality.
    formulation : str
        ``"condensed"`` or ``"sparse"``.
    constant : float
        ``J = scale * (z'Pz/2 + q'z) + constant``.
    scale : float
        Objective scaling (see the module docstring).
    u_slice : slice
        Where the (scaled) inputs lie in z: ``U = u_scale * z[u_slice]``, shape (N nu,).
    u_scale : float
        Input scaling (1 for the condensed form; ``1/Ts`` for the sparse form, whose inputs
        are ``u Ts`` so that their columns are of the size of the states').
    s_slice : slice
        Where the slacks lie in z.
    ls : tuple or None
        For the condensed form, the square-root form ``(A_ls, b_ls)`` of its cost without
        slacks, eq. (27), used by the "qr" backend.
    P_dense, A_dense : numpy.ndarray or None, shapes (n, n) and (m, n)
        For the condensed form, when a backend asks for them (``Builder.want_dense``): the
        symmetric Hessian and A as dense arrays (C order), filled in the same pass as P and A.
        A is a large fraction full in the condensed form, so dense BLAS products on them beat
        sparse loops (history in CHANGELOG.md).
    """

    P: sp.csc_matrix
    q: np.ndarray
    A: sp.csc_matrix
    l: np.ndarray
    u: np.ndarray
    formulation: str
    constant: float = 0.0
    scale: float = 1.0
    u_scale: float = 1.0
    u_slice: slice = field(default_factory=lambda: slice(0, 0))
    s_slice: slice = field(default_factory=lambda: slice(0, 0))
    ls: tuple[np.ndarray, np.ndarray] | None = None
    P_dense: np.ndarray | None = field(default=None, repr=False)
    A_dense: np.ndarray | None = field(default=None, repr=False)
    _P_full: sp.csc_matrix | None = field(default=None, repr=False)

    @property
    def n(self) -> int:
        """Number of variables."""
        return self.P.shape[0]

    @property
    def m(self) -> int:
        """Number of constraint rows."""
        return self.A.shape[0]

    def P_full(self) -> sp.csc_matrix:
        """The symmetric Hessian (computed once per QP)."""
        if self._P_full is None:
            self._P_full = (self.P + sp.triu(self.P, 1).T).tocsc()
        return self._P_full

    def hess_dot(self, z: np.ndarray) -> np.ndarray:
        """``P_full z`` from the stored upper triangle, without forming the symmetric matrix."""
        P = self.P
        return _kernel.csc_sym_upper_matvec(P.indptr, P.indices, P.data, np.asarray(z, dtype=float))

    def A_dot(self, z: np.ndarray) -> np.ndarray:
        """``A z``, shape (m,)."""
        return self.A @ np.asarray(z, dtype=float)

    def AT_dot(self, y: np.ndarray) -> np.ndarray:
        """``A' y``, shape (n,)."""
        A = self.A
        return _kernel.csr_matvec(A.indptr, A.indices, A.data, np.asarray(y, dtype=float))  # A's CSC = A' in CSR

    def objective(self, z: np.ndarray) -> float:
        """The criterion J at z: ``scale (z'Pz/2 + q'z) + constant``."""
        return float(self.scale * (0.5 * z @ self.hess_dot(z) + self.q @ z) + self.constant)

    def residuals(self, z: np.ndarray, y: np.ndarray) -> dict[str, float]:
        """KKT residuals (inf-norms) in OSQP's sign convention for y.

        ``primal``: violation of ``l <= A z <= u``; ``dual``: ``||P z + q + A' y||``;
        ``complementarity``: ``max |y_i| * distance of A_i z to the bound y_i pushes on``;
        also ``dual_sign``: multipliers of the wrong sign for a free side.
        """
        Az = self.A_dot(z)
        primal = float(np.max(np.maximum(self.l - Az, 0.0) + np.maximum(Az - self.u, 0.0), initial=0.0))
        dual = float(np.max(np.abs(self.hess_dot(z) + self.q + self.AT_dot(y)), initial=0.0))
        yu, yl = np.maximum(y, 0.0), np.maximum(-y, 0.0)
        gap_u = np.where(np.isfinite(self.u), self.u - Az, 0.0)
        gap_l = np.where(np.isfinite(self.l), Az - self.l, 0.0)
        comp = float(np.max(np.abs(yu * gap_u) + np.abs(yl * gap_l), initial=0.0))
        sign = float(np.max(np.where(np.isfinite(self.u), 0.0, yu) + np.where(np.isfinite(self.l), 0.0, yl),
                            initial=0.0))
        return {"primal": primal, "dual": dual, "complementarity": comp, "dual_sign": sign}

    def row_split(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Rows by kind, for solvers of the forms ``A x = b`` / ``G x <= h`` / cones.

        Returns the indices of the equality rows (``l == u``), of the rows with a finite upper
        side and of those with a finite lower side (equalities excluded from both), and a key
        (boolean masks concatenated) that changes exactly when this split does.
        """
        eq = np.isfinite(self.l) & np.isfinite(self.u) & (self.l == self.u)
        up = np.isfinite(self.u) & ~eq
        lo = np.isfinite(self.l) & ~eq
        return np.flatnonzero(eq), np.flatnonzero(up), np.flatnonzero(lo), np.concatenate([eq, up, lo])

    def inputs(self, z: np.ndarray) -> np.ndarray:
        """The input sequence U (N nu,) (rad/s^2) of a solution z."""
        return self.u_scale * z[self.u_slice]

    def copy(self) -> QP:
        """A deep copy (the builder reuses its arrays at the next step)."""
        ls = None if self.ls is None else (self.ls[0].copy(), self.ls[1].copy())
        return QP(P=self.P.copy(), q=self.q.copy(), A=self.A.copy(), l=self.l.copy(), u=self.u.copy(),
                  formulation=self.formulation, constant=self.constant, scale=self.scale, u_scale=self.u_scale,
                  u_slice=self.u_slice, s_slice=self.s_slice, ls=ls,
                  P_dense=None if self.P_dense is None else self.P_dense.copy(),
                  A_dense=None if self.A_dense is None else self.A_dense.copy())

    def to_dict(self) -> dict[str, Any]:
        """Plain arrays (CSC parts of P and A) for ``numpy.savez``; the format: ``docs/benchmarks.md`` (export)."""
        return {
            "P_data": self.P.data, "P_indices": self.P.indices, "P_indptr": self.P.indptr,
            "P_shape": np.array(self.P.shape),
            "q": self.q,
            "A_data": self.A.data, "A_indices": self.A.indices, "A_indptr": self.A.indptr,
            "A_shape": np.array(self.A.shape),
            "l": self.l, "u": self.u,
            "formulation": np.array(self.formulation),
            "constant": np.array(self.constant),
            "scale": np.array(self.scale),
            "u_scale": np.array(self.u_scale),
            "u_slice": np.array([self.u_slice.start, self.u_slice.stop]),
            "s_slice": np.array([self.s_slice.start, self.s_slice.stop]),
        }

    def save(self, path: str | Path) -> None:
        """Write the QP to ``.npz`` (atomically)."""
        path = Path(path)
        tmp = path.with_name(f".{path.name}.tmp")
        with tmp.open("wb") as fh:
            np.savez_compressed(fh, **self.to_dict())
        tmp.replace(path)

    @classmethod
    def load(cls, path: str | Path) -> QP:
        """Read a QP written by :meth:`save`.

        Raises
        ------
        ParameterError
            The file is missing, is not an ``.npz`` archive, lacks keys of the format, or its P is not
            an upper triangle; the message names the file.
        """
        try:
            d = np.load(path, allow_pickle=False)
        except FileNotFoundError as exc:
            raise ParameterError("path", f"{path}: no such QP file", path) from exc
        except (OSError, ValueError, zipfile.BadZipFile) as exc:
            raise ParameterError("path", f"{path}: not a QP file written by QP.save (an .npz archive): {exc}",
                                 path) from exc
        if not isinstance(d, np.lib.npyio.NpzFile):
            raise ParameterError("path", f"{path}: not a QP file written by QP.save (a single array, not an "
                                 f".npz archive)", path)
        with d:
            missing = [k for k in _NPZ_KEYS if k not in d.files]
            if missing:
                raise ParameterError("path", f"{path}: not a QP file written by QP.save: missing {missing}", path)
            try:
                P = sp.csc_matrix((d["P_data"], d["P_indices"], d["P_indptr"]), shape=tuple(d["P_shape"]))
                A = sp.csc_matrix((d["A_data"], d["A_indices"], d["A_indptr"]), shape=tuple(d["A_shape"]))
            except (ValueError, TypeError) as exc:
                raise ParameterError("path", f"{path}: P or A is not a valid CSC matrix: {exc}", path) from exc
            us, ss = d["u_slice"], d["s_slice"]
            below = P.indices > np.repeat(np.arange(P.shape[1]), np.diff(P.indptr))
            if np.any(below):
                raise ParameterError("P", f"{path}: P must hold the upper triangle of the Hessian only (OSQP's "
                                     f"convention); {int(np.sum(below))} stored entries lie below the diagonal", path)
            return cls(P=P, q=d["q"].copy(), A=A, l=d["l"].copy(), u=d["u"].copy(),
                       formulation=str(d["formulation"]), constant=float(d["constant"]), scale=float(d["scale"]),
                       u_scale=float(d["u_scale"]),
                       u_slice=slice(int(us[0]), int(us[1])), s_slice=slice(int(ss[0]), int(ss[1])))
