"""The loop's one error type and the store look-ups its steps share (rounds, captures, the frame axis)."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from db.store import Store

MULTIVIEW_KINDS = ("panoptic", "synthetic", "videos")


class PipelineError(RuntimeError):
    """A round cannot proceed (no model, no capture, wrong state); the message says what to do."""


def open_round(store: Store, round_index: int | None):
    """The round `round_index` (default: the latest); PipelineError saying what to run when there is none."""
    if round_index is not None:
        r = store.get_round(round_index)
        if r is None:
            latest = store.get_round()
            raise PipelineError(f"no round {round_index}" + (f" (the latest is round {latest.index})" if latest
                                                              else ": run `mvboot round start`"))
        return r
    r = store.get_round()
    if r is None:
        raise PipelineError("no round yet: run `mvboot round start`")
    return r


def multiview_capture_ids(store: Store, capture_ids: Sequence[int] | None) -> list[int]:
    """`capture_ids` checked against the store's multiview captures (default: all of them)."""
    caps = [c.id for c in store.captures() if c.kind in MULTIVIEW_KINDS]
    if capture_ids:
        missing = set(int(c) for c in capture_ids) - set(caps)
        if missing:
            raise PipelineError(f"no multiview capture with id {sorted(missing)}")
        caps = [int(c) for c in capture_ids]
    if not caps:
        raise PipelineError("no multiview capture in the store: run `mvboot import panoptic DIR` first")
    return caps


def pick_capture(store: Store, capture_id: int | None) -> int:
    """One multiview capture: `capture_id`, else the store's only one (PipelineError listing them otherwise)."""
    caps = [c for c in store.captures() if c.kind in MULTIVIEW_KINDS]
    if capture_id is not None:
        if not any(c.id == capture_id for c in caps):
            raise PipelineError(f"no multiview capture with id {capture_id} (have {[c.id for c in caps]})")
        return int(capture_id)
    if len(caps) != 1:
        raise PipelineError(f"{len(caps)} multiview captures in the store: pick one with --capture "
                            f"({', '.join(f'{c.id} {c.name}' for c in caps) or 'none: import one first'})")
    return int(caps[0].id)


def grid_rows(grid, frame_ids) -> np.ndarray:
    """Rows of the capture's (F, V) image grid for frame ids (KeyError for a frame not in it)."""
    row_of = {int(f): i for i, f in enumerate(grid.frame_ids)}
    return np.array([row_of[int(f)] for f in frame_ids], dtype=np.int64)


def bodies_on_grid(store: Store, capture_id: int, frame_ids: np.ndarray, person: int = 0) -> np.ndarray | None:
    """coco19 bodies (F, 19, 4) on the frame axis (NaN rows where a frame has none), or None without any."""
    bodies = store.get_bodies(capture_id)
    if not bodies:
        return None
    out = np.full((len(frame_ids), 19, 4), np.nan)
    for i, fid in enumerate(frame_ids):
        got = bodies.get(int(fid))
        if got is not None and len(got[0]) > person:
            out[i] = got[1][person]
    return out
