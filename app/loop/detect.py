"""Step a: detect the hand in every view of every frame of a capture, storing results as it goes.

Boxes come from the body (paper rule) where a frame has one, else from the previous frame's 3D hand (core.tracking),
else the whole image. Frames whose views are all detected already are skipped, so a rerun continues.
"""

from __future__ import annotations

import itertools
import logging
from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor

import cv2
import numpy as np

from app.loop.common import bodies_on_grid
from app.loop.detectors import load_detector, load_palm
from core.crop_priors import view_priors
from core.detect import detect_views, forearm_from_body, hand_centers_from_body, hand_centers_from_points
from core.detector.palm_boxes import with_palm_retry
from core.formats.images import ImageFileError, decodable, read_image_file
from core.params import BootstrapParams
from core.progress import Progress
from core.skeleton import hand_slot
from core.tracking import box_corners, frame_boxes, track_hand
from db.store import Store

log = logging.getLogger("mvboot.loop")

Detect = Callable[[list[np.ndarray], np.ndarray, str], tuple[np.ndarray, np.ndarray]]


def read_rgb(path: str | None) -> np.ndarray | None:
    """An image file as RGB uint8, or None if it is missing, not a regular file, too large (bytes or the pixels its
    header claims: core.formats.images) or cannot be decoded: the caller marks it and goes on."""
    if not path:
        return None
    try:
        data = read_image_file(path)
    except ImageFileError:
        return None
    if decodable(data) is not None:
        return None
    try:
        im = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    except cv2.error:
        return None
    return None if im is None else cv2.cvtColor(im, cv2.COLOR_BGR2RGB)


class FrameImages:
    """The images of grid rows `order` decoded ahead by a reader thread (`ahead` frames), so decoding overlaps the
    detector; `reader(rows)` is `detect_views`' `read_image(f, v)` over a batch's rows. Images that are missing or
    do not decode are marked in the store here, in the caller's thread, and in `grid.ok`."""

    def __init__(self, store: Store, grid, order: np.ndarray, ahead: int = 4):
        self.store, self.grid = store, grid
        self._pool = ThreadPoolExecutor(1, thread_name_prefix="mvboot-read")
        self._order = [int(r) for r in order]
        self._next = 0
        self._pending: dict[int, Future] = {}
        self._ahead = max(1, int(ahead))

    def _frame(self, row: int) -> list[np.ndarray | None]:
        return [read_rgb(p) if ok else None for p, ok in zip(self.grid.paths[row], self.grid.ok[row], strict=True)]

    def _fill(self) -> None:
        while self._next < len(self._order) and len(self._pending) < self._ahead:
            r = self._order[self._next]
            self._pending[r] = self._pool.submit(self._frame, r)
            self._next += 1

    def images(self, row: int) -> list[np.ndarray | None]:
        """The decoded views of grid row `row` (None where missing or corrupt, marked in the store)."""
        self._fill()
        fut = self._pending.pop(row, None)
        ims = fut.result() if fut is not None else self._frame(row)
        self._fill()
        for v, im in enumerate(ims):
            if im is None and self.grid.ok[row, v]:
                log.warning("image %s is missing or corrupt; skipped", self.grid.paths[row][v])
                self.store.mark_image(int(self.grid.image_ids[row, v]), "corrupt",
                                      "could not be decoded when detecting")
                self.grid.ok[row, v] = False
        return ims

    def reader(self, rows: np.ndarray):
        cache: dict[int, list] = {}

        def read(f: int, v: int) -> np.ndarray | None:
            r = int(rows[f])
            if r not in cache:
                cache[r] = self.images(r)
            return cache[r][v]

        return read

    def close(self) -> None:
        for fut in self._pending.values():
            fut.cancel()
        self._pool.shutdown(wait=True)


def detect_frames(detect: Detect, images: FrameImages, rows: np.ndarray, boxes: np.ndarray, hand: str,
                  angles: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Run `detect(images, boxes, hand[, angles])` on the boxes (b, V, 3) of grid rows `rows` (NaN: no box), with
    crop priors' `angles` (b, V) where given: keypoints (b, V, P, 2), confidences (b, V, P) and done (b, V). The one
    place detection runs over a chunk of images in this process."""
    return detect_views(detect, images.reader(rows), boxes, hand, angles=angles)


def detect_capture(store: Store, model_row, capture_id: int, params: BootstrapParams, *, hand: str = "right",
                   progress: Progress | None = None, batch_frames: int = 4, palm_boxes: bool = True,
                   backend=None, rows: np.ndarray | None = None, stats: dict | None = None) -> int:
    """Detect `hand` in every view of every frame of a capture with the model (or of grid rows `rows` only);
    returns the images detected now. A view already detected by this model is never detected again.

    Boxes come from the body where a frame has one, else from the last 3D hand (tracked), else the whole image.
    A detector that takes crop priors (MediaPipe's: `uses_angles`) gets each view's angle too: from the previous
    frame's 3D hand, triangulated from this model's detections (centre and angle of its projection), else from the
    body's forearm (core.crop_priors); its frames go one at a time in this process, so each has its neighbour's
    hand. Where a view's detection has low hand presence (detectors whose confidence is one, as MediaPipe's), the
    palm detector proposes a box inside that one (`palm_boxes`). A `backend` (app.cluster: Ray actors) runs the
    detector in place of this process, `backend.frames_per_call(V)` frames of body boxes at a time. `stats` (a
    dict) gathers what an in-process detector that counts its crops ran: views, with a prior, refined, searched,
    crops."""
    rig = store.rig(capture_id)
    unit_m = store.get_capture(capture_id).unit_m
    grid = store.image_grid(capture_id)
    hand_i = hand_slot(hand)
    done_ids = store.detected_image_ids(model_row.id, capture_id, hand=hand_i)
    have = np.isin(grid.image_ids, list(done_ids)) | ~grid.ok
    todo = np.flatnonzero(~have.all(axis=1))
    if rows is not None:
        todo = np.intersect1d(todo, np.asarray(rows, np.int64))
    if not len(todo):
        return 0
    body = bodies_on_grid(store, capture_id, grid.frame_ids)
    centers = hand_centers_from_body(body, hand) if body is not None else np.full((len(grid.frame_ids), 3), np.nan)
    arm = forearm_from_body(body, hand) if body is not None else None
    images, counted, start = None, None, {}
    if backend is None:
        detector = load_detector(model_row)
        counted = getattr(detector, "counts", None)
        start = counted.as_dict() if counted is not None else {}
        priors = bool(getattr(detector, "uses_angles", False))
        images = FrameImages(store, grid, todo)
        detect = _in_process(detector, palm_boxes)

        def run(store, grid, rows, boxes, hand, angles=None):
            return detect_frames(detect, images, rows, boxes, hand, angles)
        batch_frames = 1 if priors else batch_frames
    else:
        run, batch_frames = backend.detect_frames, backend.frames_per_call(grid.image_ids.shape[1])
        priors = bool(getattr(backend, "uses_angles", False))
    hand_size = params.hand_size_m / unit_m
    tracked = _TrackedHand(*_last_known_hand(store, model_row, capture_id, hand_i, int(todo[0]), grid, rig, params))
    n_done, i = 0, 0
    try:
        while i < len(todo):
            f0 = todo[i]
            if np.isfinite(centers[f0]).all():
                batch = list(itertools.takewhile(lambda f: np.isfinite(centers[f]).all(), todo[i:i + batch_frames]))
                c = centers[batch]
            else:
                batch = [f0]
                c = tracked.center[None]
            b_rows = np.array(batch)
            boxes = frame_boxes(rig, c, params, unit_m, skip=have[b_rows])
            angles = None
            if priors:
                boxes, angles = view_priors(
                    rig, boxes, hand_size, params.crop_scale,
                    arm=None if arm is None else (arm[0][b_rows], arm[1][b_rows]),
                    hand3d=tracked.hand, use_hand=np.array([tracked.near(f) for f in batch]))
            kp, cf, ok = run(store, grid, b_rows, boxes, hand, angles=angles)
            n_done += _store_detections(store, model_row.id, grid, b_rows, kp, cf, ok, boxes, hand_i)
            if priors or not np.isfinite(centers[batch[-1]]).all():
                tracked.update(int(batch[-1]), kp[-1:], cf[-1:], rig, params)
            i += len(batch)
            if progress:
                progress("detect", i, len(todo))
    finally:
        if images is not None:
            images.close()
        if stats is not None and counted is not None:
            now = counted.as_dict()
            for k in ("views", "with_prior", "refined", "searched", "crops"):
                stats[k] = stats.get(k, 0) + now[k] - start[k]
            stats["crops_per_view"] = round(stats["crops"] / stats["views"], 3) if stats["views"] else 0.0
    return n_done


# The 3D hand of a frame is the crop prior of the frames up to this many grid rows after it.
PRIOR_MAX_ROWS = 2


def with_lead_in(rows: np.ndarray) -> np.ndarray:
    """Grid rows `rows` with the row before each: detecting a sample of frames, each then has its neighbour's 3D hand
    as its crop prior, as it had when a round detected every frame (an isolated frame would get only the forearm's,
    and measure a model by less than it does in a round). The lead-in's detections are stored like any other."""
    r = np.asarray(rows, np.int64)
    return np.unique(np.concatenate([r, r[r > 0] - 1]))


class _TrackedHand:
    """The last frame's 3D hand (21, 3) and centre (3,), and its grid row: what the next frames are cropped by."""

    def __init__(self, row: int | None, hand: np.ndarray | None):
        self.row, self.hand = row, hand
        self.center = hand_centers_from_points(hand) if hand is not None else np.full(3, np.nan)

    def near(self, row: int) -> bool:
        return self.row is not None and 0 < int(row) - self.row <= PRIOR_MAX_ROWS and self.hand is not None

    def update(self, row: int, kp: np.ndarray, cf: np.ndarray, rig, params: BootstrapParams) -> None:
        """Triangulate one frame's detections (1, V, P, 2) / (1, V, P); where nothing triangulates, the hand keeps
        its last place (the centre) but loses its shape (no angle prior from a frame that did not triangulate)."""
        X = track_hand(kp, cf, rig, params)
        if X is not None:
            self.row, self.hand, self.center = row, X, hand_centers_from_points(X)
        else:
            self.row, self.hand = row, None


def _in_process(detector, palm_boxes: bool) -> Detect:
    use_palm = palm_boxes and getattr(detector, "confidence_is_presence", False)
    return with_palm_retry(detector.detect, load_palm() if use_palm else None,
                           angles=getattr(detector, "uses_angles", False))


def _store_detections(store: Store, model_id: int, grid, rows, kp, cf, ok, boxes, hand_i: int) -> int:
    sel = np.argwhere(ok)
    if len(sel):
        f, v = sel[:, 0], sel[:, 1]
        store.bulk_add_detections(model_id, grid.image_ids[rows[f], v], kp[f, v], cf[f, v], box_corners(boxes[f, v]),
                                  hands=hand_i)
    return len(sel)


def _last_known_hand(store: Store, model_row, capture_id: int, hand_i: int, f0: int, grid, rig,
                     params: BootstrapParams) -> tuple[int | None, np.ndarray | None]:
    """When resuming: (the grid row before `f0`, its 3D hand from this model's stored detections), or (None, None)."""
    if f0 == 0:
        return None, None
    det = store.get_detections(capture_id, model_row.id, hand=hand_i, frame_ids=[int(grid.frame_ids[f0 - 1])])
    if not len(det.frame_ids):
        return None, None
    X = track_hand(det.keypoints.astype(np.float64), det.confidence.astype(np.float64), rig, params)
    return (f0 - 1, X) if X is not None else (None, None)
