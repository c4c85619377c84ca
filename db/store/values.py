"""Argument checks and conversions shared by the store's areas (no storage here)."""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from typing import Any

import numpy as np

from core.formats.jsonable import jsonable
from core.skeleton import hand_slot as skeleton_hand_slot
from db.engine import StoreError

CHUNK = 500  # ids per IN (...) list


def set_fields(row, scalars: dict[str, Any], dicts: dict[str, dict[str, Any] | None], merge: bool) -> None:
    """Set the given (non-None) columns of an ORM row; JSON dicts are merged into the stored ones unless not merge."""
    for attr, value in scalars.items():
        if value is not None:
            setattr(row, attr, value)
    for attr, value in dicts.items():
        if value is not None:
            setattr(row, attr, {**(getattr(row, attr) if merge else {}), **jsonable(value)})


def hand_slot(hand: int | str) -> int:
    """A hand as the store keeps it: 0 right, 1 left (core.skeleton.hand_slot), given as that slot or as its name."""
    try:
        return skeleton_hand_slot(hand)
    except ValueError as exc:
        raise StoreError(str(exc)) from None


def hand_slots(value: int | str | Sequence[int | str] | np.ndarray | None, n: int) -> np.ndarray:
    """(n,) hand slots from one hand or one per row, each a slot or a name (hand_slot)."""
    if value is None or isinstance(value, int | str | np.integer):
        return np.full(n, hand_slot(0 if value is None else value), dtype=np.int64)
    return per_row([hand_slot(h) for h in (value.tolist() if isinstance(value, np.ndarray) else value)], n)


def per_row(value: int | Sequence[int] | np.ndarray | None, n: int, default: int = 0) -> np.ndarray:
    if value is None:
        return np.full(n, default, dtype=np.int64)
    arr = np.asarray(value, dtype=np.int64)
    if arr.ndim == 0:
        return np.full(n, int(arr), dtype=np.int64)
    if arr.shape != (n,):
        raise StoreError(f"expected {n} values, got shape {arr.shape}")
    return arr


def optional_ids(value: Sequence[int | None] | np.ndarray | None, n: int) -> list[int | None]:
    if value is None:
        return [None] * n
    out = [None if v is None or (isinstance(v, int | np.integer) and v < 0) else int(v) for v in value]
    if len(out) != n:
        raise StoreError(f"expected {n} ids, got {len(out)}")
    return out


def chunks(seq: Sequence, size: int = CHUNK) -> Iterator[Sequence]:
    for i in range(0, len(seq), size):
        yield seq[i:i + size]


def check_shape(name: str, arr: np.ndarray, shape: tuple[int | None, ...]) -> None:
    if arr.ndim != len(shape) or any(s is not None and s != a for s, a in zip(shape, arr.shape, strict=True)):
        want = "(" + ", ".join("N" if s is None else str(s) for s in shape) + ")"
        raise StoreError(f"{name} has shape {arr.shape}, expected {want}")
