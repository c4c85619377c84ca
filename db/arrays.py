"""Compact numpy array columns: raw little-endian bytes of a fixed dtype, shape declared on the column.

`NDArray("<f4", (21, 2))` stores a (21, 2) float32 array as its 168 raw bytes; a leading `None` in the
shape (`NDArray("|b1", (None, 21))`) lets that axis vary per row (e.g. V views). Reading gives a writable
array of the declared dtype. Bulk readers skip the per-row decoder: select the column through
`raw(col)` and decode all rows at once with `decode_many`.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
from sqlalchemy import LargeBinary, type_coerce
from sqlalchemy.types import TypeDecorator


class NDArray(TypeDecorator):
    """A numpy array of a fixed dtype and (trailing) shape, stored as raw bytes."""

    impl = LargeBinary
    cache_ok = True

    def __init__(self, dtype: str, shape: tuple[int | None, ...]):
        super().__init__()
        self.dtype = np.dtype(dtype)
        self.shape = tuple(shape)

    def _check(self, arr: np.ndarray) -> None:
        if len(self.shape) != arr.ndim or any(s is not None and s != a for s, a in zip(self.shape, arr.shape,
                                                                                        strict=True)):
            raise ValueError(f"array of shape {arr.shape} does not fit a column of shape {self.shape}")

    def process_bind_param(self, value: Any, dialect) -> bytes | None:
        if value is None:
            return None
        if isinstance(value, bytes | bytearray | memoryview):  # pre-encoded (see encode_many)
            return bytes(value)
        arr = np.ascontiguousarray(value, dtype=self.dtype)
        self._check(arr)
        return arr.tobytes()

    def process_result_value(self, value: bytes | None, dialect) -> np.ndarray | None:
        if value is None:
            return None
        return decode(bytes(value), self.dtype, self.shape)


def decode(blob: bytes, dtype: np.dtype | str, shape: Sequence[int | None]) -> np.ndarray:
    shape = tuple(-1 if s is None else s for s in shape)
    return np.frombuffer(blob, dtype=np.dtype(dtype)).reshape(shape).copy()


def raw(column) -> Any:
    """The column as plain bytes (no per-row decoding), for bulk reads with `decode_many`."""
    return type_coerce(column, LargeBinary)


def decode_many(blobs: Sequence[bytes], dtype: np.dtype | str, shape: tuple[int, ...]) -> np.ndarray:
    """(N, *shape) array from N raw blobs of fixed shape (one join and one frombuffer)."""
    if not blobs:
        return np.zeros((0,) + tuple(shape), dtype=np.dtype(dtype))
    return np.frombuffer(b"".join(blobs), dtype=np.dtype(dtype)).reshape((len(blobs),) + tuple(shape)).copy()


def encode_many(arr: np.ndarray, dtype: np.dtype | str) -> list[bytes]:
    """N raw blobs from an (N, ...) array (one conversion, then slicing one bytes object)."""
    a = np.ascontiguousarray(arr, dtype=np.dtype(dtype))
    n = a.shape[0]
    if n == 0:
        return []
    buf = a.tobytes()
    step = len(buf) // n
    return [buf[i * step:(i + 1) * step] for i in range(n)]
