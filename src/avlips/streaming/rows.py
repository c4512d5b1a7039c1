"""A growing array of frames, for outputs appended a few rows at a time over a long stream."""

from __future__ import annotations

import numpy as np


class Rows:
    """Frames appended a few at a time into one array, so a long session's outputs take what their numbers take.

    ``capacity`` (the frames expected) sets the array's length at the first rows; beyond it the array grows by half
    (``ndarray.resize``), and it is trimmed to the rows there are at the end.
    """

    def __init__(self, capacity: int = 4096) -> None:
        self._data: np.ndarray | None = None
        self._capacity = max(int(capacity), 1)
        self.n = 0

    def append(self, rows: np.ndarray) -> None:
        rows = np.asarray(rows, dtype=np.float64)
        k = rows.shape[0]
        if k == 0:
            return
        if self._data is None:
            self._data = np.empty((max(k, self._capacity), *rows.shape[1:]), dtype=np.float64)
        elif self.n + k > self._data.shape[0]:
            # no view of the buffer exists until array() (the last call), so it may move
            self._data.resize((max(self.n + k, self._data.shape[0] * 3 // 2), *self._data.shape[1:]), refcheck=False)
        self._data[self.n : self.n + k] = rows
        self.n += k

    def copy(self) -> np.ndarray:
        """The rows appended so far, as a new array (more may be appended after)."""
        return np.zeros((0,)) if self._data is None else self._data[: self.n].copy()

    def array(self) -> np.ndarray:
        """The rows appended, as one array (nothing may be appended after)."""
        if self._data is None:
            return np.zeros((0,))
        self._data.resize((self.n, *self._data.shape[1:]), refcheck=False)  # give back the spare rows
        data, self._data = self._data, None
        return data
