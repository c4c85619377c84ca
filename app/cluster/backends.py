"""Detection backends: where the chunks of a detection pass run (in this process, or on Ray actors), and the grid
methods the loop's `detect_capture` calls in place of its in-process `detect_frames`.

A backend takes `WorkItems` and yields `(indices, Detections)` chunk by chunk as they finish (any order); the driver
alone writes to the store.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Iterator

import numpy as np

from app.cluster.work import Detections, WorkItems
from core.skeleton import NUM_KEYPOINTS, hand_slot
from db.store import Store

log = logging.getLogger("mvboot.cluster")


class DetectionBackend:
    """Where chunks run: subclasses yield `(indices into items, their Detections)` per finished chunk from `run`
    (every item once, any order). The loop's `detect_capture` calls `detect_frames` and `frames_per_call`."""

    workers: int
    chunk: int

    def run(self, items: WorkItems) -> Iterator[tuple[np.ndarray, Detections]]:
        raise NotImplementedError

    def frames_per_call(self, views: int) -> int:
        """Frames of body boxes to hand over at once: about two chunks per worker, so every worker is busy."""
        return max(1, math.ceil(2 * self.workers * self.chunk / max(1, views)))

    @property
    def uses_angles(self) -> bool:
        """Whether the workers' detector takes crop priors (the loop then computes them)."""
        spec = getattr(self, "spec", None)
        return bool(spec is not None and spec.uses_angles)

    def detect_frames(self, store: Store, grid, rows: np.ndarray, boxes: np.ndarray, hand: str,
                      angles: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """As the loop's in-process `detect_frames`: keypoints (b, V, P, 2), confidences (b, V, P) and done (b, V)
        for grid rows `rows` with boxes `(b, V, 3)` and crop priors' `angles (b, V)`; images no worker could read
        are marked corrupt in the store (and in `grid`)."""
        b, V = boxes.shape[:2]
        kp = np.full((b, V, NUM_KEYPOINTS, 2), np.nan)
        cf = np.zeros((b, V, NUM_KEYPOINTS))
        done = np.zeros((b, V), bool)
        items, cells = grid_items(grid, rows, boxes, hand, angles)
        for idx, part in self.run(items):
            f, v = cells[idx, 0], cells[idx, 1]
            kp[f, v], cf[f, v], done[f, v] = part.keypoints, part.confidence, part.detected
            for i in np.flatnonzero(part.unreadable):
                _mark_unreadable(store, grid, int(rows[f[i]]), int(v[i]))
        return kp, cf, done

    def close(self) -> None:
        """Release the workers (and the Ray connection this backend opened)."""

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def grid_items(grid, rows: np.ndarray, boxes: np.ndarray, hand: str, angles: np.ndarray | None = None
               ) -> tuple[WorkItems, np.ndarray]:
    """The work items of grid rows `rows` with boxes `(b, V, 3)` (NaN: none) and crop priors' `angles (b, V)`, and
    their (frame, view) cells `(N, 2)` into the boxes' axes; images the store holds as not ok are left out."""
    usable = np.isfinite(boxes).all(axis=-1) & grid.ok[rows]
    cells = np.argwhere(usable)
    f, v = cells[:, 0], cells[:, 1]
    paths = [grid.paths[int(rows[a])][int(b)] for a, b in cells]
    items = WorkItems.of(grid.image_ids[rows[f], v], paths, boxes[f, v], hand_slot(hand),
                         None if angles is None else np.asarray(angles)[f, v])
    return items, cells


def _mark_unreadable(store: Store, grid, row: int, view: int) -> None:
    log.warning("image %s is missing or corrupt; skipped", grid.paths[row][view])
    store.mark_image(int(grid.image_ids[row, view]), "corrupt", "could not be decoded when detecting")
    grid.ok[row, view] = False
