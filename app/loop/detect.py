"""Step a: detect the hand in every view of every frame of a capture, storing results as it goes.

Boxes come from the body (paper rule) where a frame has one, else from the previous frame's 3D hand (core.tracking),
else the whole image. Frames whose views are all detected already are skipped, so a rerun continues.
"""

from __future__ import annotations

import itertools
import logging
from collections.abc import Callable
from functools import partial

import cv2
import numpy as np

from app.loop.common import bodies_on_grid
from app.loop.detectors import load_detector, load_palm
from core.detect import detect_views, hand_centers_from_body
from core.detector.palm_boxes import with_palm_retry
from core.params import BootstrapParams
from core.progress import Progress
from core.skeleton import HANDS
from core.tracking import box_corners, frame_boxes, track_center
from db.store import Store

log = logging.getLogger("mvboot.loop")

Detect = Callable[[list[np.ndarray], np.ndarray, str], tuple[np.ndarray, np.ndarray]]


def read_rgb(path: str | None) -> np.ndarray | None:
    """An image file as RGB uint8, or None if it is missing or cannot be decoded."""
    if not path:
        return None
    im = cv2.imread(str(path), cv2.IMREAD_COLOR)
    return None if im is None else cv2.cvtColor(im, cv2.COLOR_BGR2RGB)


def image_reader(store: Store, grid, rows: np.ndarray):
    """read_image(f, v) over grid rows `rows`, marking missing or corrupt images in the store (and skipping them)."""

    def read(f: int, v: int) -> np.ndarray | None:
        fi = int(rows[f])
        if not grid.ok[fi, v]:
            return None
        im = read_rgb(grid.paths[fi][v])
        if im is None:
            log.warning("image %s is missing or corrupt; skipped", grid.paths[fi][v])
            store.mark_image(int(grid.image_ids[fi, v]), "corrupt", "could not be decoded when detecting")
            grid.ok[fi, v] = False
        return im

    return read


def detect_frames(detect: Detect, store: Store, grid, rows: np.ndarray, boxes: np.ndarray, hand: str
                  ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Run `detect(images, boxes, hand)` on the boxes (b, V, 3) of grid rows `rows` (NaN: no box): keypoints
    (b, V, P, 2), confidences (b, V, P) and done (b, V). The one place detection runs over a chunk of images."""
    return detect_views(detect, image_reader(store, grid, rows), boxes, hand)


def detect_capture(store: Store, model_row, capture_id: int, params: BootstrapParams, *, hand: str = "right",
                   progress: Progress | None = None, batch_frames: int = 4, palm_boxes: bool = True,
                   backend=None) -> int:
    """Detect `hand` in every view of every frame of a capture with the model; returns the images detected now.

    Frames with body boxes go in batches of `batch_frames`; the others one by one, tracked from the last 3D hand.
    Where a view's detection has low hand presence (detectors whose confidence is one, as MediaPipe's), the palm
    detector proposes a box inside that one (`palm_boxes`). A `backend` (app.cluster: Ray actors) runs the detector
    in place of this process, `backend.frames_per_call(V)` frames of body boxes at a time."""
    rig = store.rig(capture_id)
    unit_m = store.get_capture(capture_id).metres_per_unit
    grid = store.image_grid(capture_id)
    hand_i = HANDS.index(hand)
    done_ids = store.detected_image_ids(model_row.id, capture_id, hand=hand_i)
    have = np.isin(grid.image_ids, list(done_ids)) | ~grid.ok
    todo = np.flatnonzero(~have.all(axis=1))
    if not len(todo):
        return 0
    body = bodies_on_grid(store, capture_id, grid.frame_ids)
    centers = hand_centers_from_body(body, hand) if body is not None else np.full((len(grid.frame_ids), 3), np.nan)
    if backend is None:
        run = partial(detect_frames, _in_process(model_row, palm_boxes))
    else:
        run, batch_frames = backend.detect_frames, backend.frames_per_call(grid.image_ids.shape[1])

    n_done, i, prev_center = 0, 0, None
    while i < len(todo):
        f0 = todo[i]
        if np.isfinite(centers[f0]).all():
            batch = list(itertools.takewhile(lambda f: np.isfinite(centers[f]).all(), todo[i:i + batch_frames]))
            c = centers[batch]
        else:
            batch = [f0]
            known = prev_center if prev_center is not None else _last_known_center(store, model_row, capture_id,
                                                                                   hand_i, f0, grid, rig, params)
            c = known[None]
        rows = np.array(batch)
        boxes = frame_boxes(rig, c, params, unit_m, skip=have[rows])
        kp, cf, ok = run(store, grid, rows, boxes, hand)
        n_done += _store_detections(store, model_row.id, grid, rows, kp, cf, ok, boxes, hand_i)
        if not np.isfinite(centers[batch[-1]]).all():
            prev_center = track_center(kp[-1:], cf[-1:], rig, params, prev_center)
        i += len(batch)
        if progress:
            progress("detect", i, len(todo))
    return n_done


def _in_process(model_row, palm_boxes: bool) -> Detect:
    detector = load_detector(model_row)
    use_palm = palm_boxes and getattr(detector, "confidence_is_presence", False)
    return with_palm_retry(detector.detect, load_palm() if use_palm else None)


def _store_detections(store: Store, model_id: int, grid, rows, kp, cf, ok, boxes, hand_i: int) -> int:
    sel = np.argwhere(ok)
    if len(sel):
        f, v = sel[:, 0], sel[:, 1]
        store.bulk_add_detections(model_id, grid.image_ids[rows[f], v], kp[f, v], cf[f, v], box_corners(boxes[f, v]),
                                  hands=hand_i)
    return len(sel)


def _last_known_center(store: Store, model_row, capture_id: int, hand_i: int, f0: int, grid, rig,
                       params: BootstrapParams) -> np.ndarray:
    """When resuming a tracked capture: the 3D hand of the frame before `f0` from stored detections."""
    if f0 == 0:
        return np.full(3, np.nan)
    det = store.get_detections(capture_id, model_row.id, hand=hand_i, frame_ids=[int(grid.frame_ids[f0 - 1])])
    c = track_center(det.keypoints.astype(np.float64), det.confidence.astype(np.float64), rig, params, None)
    return c if c is not None else np.full(3, np.nan)
