"""Per-tick records of the control loop: preallocated column arrays that grow by doubling.

Appending a row writes into existing arrays; memory is reallocated only when the capacity is
exhausted (rarely, and never more than log2(ticks) times), so the loop does not allocate per
tick.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

ColumnSpec = Mapping[str, tuple[np.dtype | type, tuple[int, ...]]]


class TickRecord:
    """Named columns, one row per tick.

    Args:
        columns: name -> (dtype, per-row shape), e.g. ``{"t_s": (np.float64, ()),
            "action": (np.float64, (7,))}``.
        capacity: rows preallocated.
    """

    def __init__(self, columns: ColumnSpec, capacity: int = 1024) -> None:
        if capacity < 1:
            raise ValueError("capacity must be >= 1")
        self._spec = dict(columns)
        self._cols = {
            name: np.zeros((capacity, *shape), dtype=dtype)
            for name, (dtype, shape) in self._spec.items()
        }
        self._n = 0
        self._cap = capacity

    def __len__(self) -> int:
        return self._n

    @property
    def names(self) -> tuple[str, ...]:
        return tuple(self._spec)

    def next_row(self) -> int:
        """Reserve the next row (zero-initialized) and return its index."""
        if self._n == self._cap:
            self._cap *= 2
            for name, col in self._cols.items():
                grown = np.zeros((self._cap, *col.shape[1:]), dtype=col.dtype)
                grown[: self._n] = col[: self._n]
                self._cols[name] = grown
        i = self._n
        self._n += 1
        return i

    def col(self, name: str) -> np.ndarray:
        """The full backing array of a column (write row ``i`` after :meth:`next_row`)."""
        return self._cols[name]

    def __getitem__(self, name: str) -> np.ndarray:
        """The filled part of a column (a view)."""
        return self._cols[name][: self._n]

    def as_arrays(self) -> dict[str, np.ndarray]:
        """Copies of every filled column."""
        return {name: col[: self._n].copy() for name, col in self._cols.items()}
