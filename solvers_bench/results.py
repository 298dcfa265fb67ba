"""Result files: append-only CSV tables with resume keys, atomic whole-file writes, machine.json.

Every row is written and flushed as soon as it is finished, so that Ctrl-C keeps every run
that completed; a re-run reads the keys already present and skips them.
"""

from __future__ import annotations

import csv
import json
import os
from collections.abc import Iterable, Sequence
from importlib import metadata
from pathlib import Path
from typing import Any

CLOSED_CSV = "closed_loop.csv"
OPEN_CSV = "open_loop.csv"
MACHINE_JSON = "machine.json"
QP_DIR = "qps"
QP_INDEX = "index.csv"
STEPS_DIR = "steps"

PACKAGES = ("mpcarm", "numpy", "scipy", "osqp", "clarabel", "qpsolvers", "daqp", "proxsuite", "piqp", "quadprog",
            "highspy", "scs", "cvxpy", "ruckig", "numba", "threadpoolctl", "matplotlib", "tqdm", "dask", "distributed")


def atomic_write_text(path: str | os.PathLike[str], text: str) -> None:
    """Write a whole text file atomically (temporary file in the same directory, then ``os.replace``)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    with tmp.open("w") as fh:
        fh.write(text)
        fh.flush()
        os.fsync(fh.fileno())
    os.replace(tmp, path)


def atomic_save_npz(path: str | os.PathLike[str], **arrays: Any) -> None:
    """``numpy.savez_compressed`` to ``path`` atomically."""
    import numpy as np

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    with tmp.open("wb") as fh:
        np.savez_compressed(fh, **arrays)
    os.replace(tmp, path)


class Table:
    """An append-only CSV table with a resume key.

    Parameters
    ----------
    path : path-like
        The CSV file (created with a header if missing).
    fields : sequence of str
        Column names; rows may leave some out (empty cells).
    key : sequence of str
        Columns that identify a row; :meth:`done` tells whether a key is present.
    """

    def __init__(self, path: str | os.PathLike[str], fields: Sequence[str], key: Sequence[str]) -> None:
        self.path = Path(path)
        self.fields = list(fields)
        self.key_fields = list(key)
        self._done: set[tuple[str, ...]] = set()
        if self.path.exists() and self.path.stat().st_size > 0:
            with self.path.open(newline="") as fh:
                reader = csv.DictReader(fh)
                if reader.fieldnames and list(reader.fieldnames) != self.fields:
                    raise ValueError(f"{self.path}: columns differ from this version's; use a new --out directory")
                for row in reader:
                    k = tuple(row.get(f) or "" for f in self.key_fields)
                    if all(k):
                        self._done.add(k)
        else:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            with self.path.open("w", newline="") as fh:
                csv.writer(fh).writerow(self.fields)

    def done(self, key: Iterable[object]) -> bool:
        """Whether a row with this key is already in the table."""
        return tuple(str(k) for k in key) in self._done

    def append(self, row: dict[str, Any]) -> None:
        """Append one row and flush it to disk."""
        unknown = set(row) - set(self.fields)
        if unknown:
            raise KeyError(f"unknown columns {sorted(unknown)}")
        with self.path.open("a", newline="") as fh:
            csv.DictWriter(fh, self.fields).writerow({k: _cell(v) for k, v in row.items()})
            fh.flush()
            os.fsync(fh.fileno())
        self._done.add(tuple(str(row[f]) for f in self.key_fields))

    def __len__(self) -> int:
        return len(self._done)


def _cell(v: Any) -> Any:
    if isinstance(v, float):
        return repr(v)
    if isinstance(v, dict | list | tuple):
        return json.dumps(v)
    return v


def read_rows(path: str | os.PathLike[str]) -> list[dict[str, str]]:
    """All complete rows of a CSV table (an empty list when it does not exist)."""
    path = Path(path)
    if not path.exists():
        return []
    with path.open(newline="") as fh:
        return [r for r in csv.DictReader(fh) if None not in r.values()]


def package_versions() -> dict[str, str | None]:
    """Versions of the benchmark's packages from installed metadata (None: not installed)."""
    out: dict[str, str | None] = {}
    for pkg in PACKAGES:
        try:
            out[pkg] = metadata.version(pkg)
        except metadata.PackageNotFoundError:
            out[pkg] = None
    return out


def write_machine(out_dir: str | os.PathLike[str], extra: dict[str, Any] | None = None) -> dict[str, Any]:
    """Write ``machine.json``: CPU, cores, BLAS and thread settings, package versions."""
    import time

    from solvers_bench.micro import machine_info

    info: dict[str, Any] = machine_info()
    info["versions"] = package_versions()
    info["thread_env"] = {v: os.environ.get(v) for v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS",
                                                         "MKL_NUM_THREADS")}
    info["date"] = time.strftime("%Y-%m-%d %H:%M:%S %Z")
    info.update(extra or {})
    atomic_write_text(Path(out_dir) / MACHINE_JSON, json.dumps(info, indent=2) + "\n")
    return info
