"""What a detection worker is given and what it gives back: image paths with their boxes and hands in, keypoint and
confidence arrays out. Pixels never travel: a worker reads its images itself from the (shared) file system, so the
driver ships a few hundred bytes per image, and a worker never touches the store.
"""

from __future__ import annotations

import math
import os
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from app.loop.detect import read_rgb
from core.skeleton import NUM_KEYPOINTS, hand_name

BATCH = 64  # images per detector call, as core.detect.detect_views (results do not depend on it)


@dataclass(frozen=True)
class WorkItems:
    """N images to detect: `image_ids (N,)`, `paths` (N absolute paths), `boxes (N, 3)` squares (cx, cy, side) in
    image pixels, `hands (N,)` indices into core.skeleton.HANDS and `angles (N,)` crop priors in degrees (NaN: none;
    core.crop_priors)."""

    image_ids: np.ndarray
    paths: tuple[str, ...]
    boxes: np.ndarray
    hands: np.ndarray
    angles: np.ndarray

    def __post_init__(self) -> None:
        n = len(self.paths)
        if (self.image_ids.shape != (n,) or self.boxes.shape != (n, 3) or self.hands.shape != (n,)
                or self.angles.shape != (n,)):
            raise ValueError(f"work items: {n} paths but ids {self.image_ids.shape}, boxes {self.boxes.shape}, "
                             f"hands {self.hands.shape}, angles {self.angles.shape}")

    def __len__(self) -> int:
        return len(self.paths)

    def take(self, idx: np.ndarray) -> WorkItems:
        return WorkItems(self.image_ids[idx], tuple(self.paths[i] for i in idx), self.boxes[idx], self.hands[idx],
                         self.angles[idx])

    @classmethod
    def of(cls, image_ids, paths, boxes, hands, angles=None) -> WorkItems:
        ids = np.asarray(image_ids, dtype=np.int64).ravel()
        hands_a = np.broadcast_to(np.asarray(hands, dtype=np.int64), ids.shape).copy()
        a = np.full(ids.shape, np.nan) if angles is None else np.asarray(angles, np.float64).reshape(ids.shape)
        return cls(ids, tuple(str(p) for p in paths), np.asarray(boxes, dtype=np.float64).reshape(-1, 3), hands_a, a)


@dataclass(frozen=True)
class Detections:
    """Per work item: `keypoints (N, P, 2)` image pixels (NaN where not detected), `confidence (N, P)` (0 there),
    `detected (N,)` and `unreadable (N,)` (the file is missing or does not decode)."""

    keypoints: np.ndarray
    confidence: np.ndarray
    detected: np.ndarray
    unreadable: np.ndarray

    @classmethod
    def empty(cls, n: int) -> Detections:
        return cls(np.full((n, NUM_KEYPOINTS, 2), np.nan), np.zeros((n, NUM_KEYPOINTS)), np.zeros(n, bool),
                   np.zeros(n, bool))

    def put(self, idx: np.ndarray, part: Detections) -> None:
        """Write a chunk's results at item indices `idx`."""
        self.keypoints[idx] = part.keypoints
        self.confidence[idx] = part.confidence
        self.detected[idx] = part.detected
        self.unreadable[idx] = part.unreadable


@dataclass(frozen=True)
class DetectorSpec:
    """How a worker opens its detector: the model's checkpoint `path` (absolute, on storage every node sees) and
    `architecture`, MediaPipe's palm detector for low-presence boxes (`palm`, as the in-process loop), `threads`
    per worker; `loader(spec)` replaces the checkpoint loader (a detector with `detect(images, boxes, hands)`);
    `training_set` carries the registered sha256, which the worker checks as the driver does."""

    name: str
    path: str
    architecture: str | None = None
    palm: bool = True
    threads: int | None = 1
    loader: Callable[[DetectorSpec], object] | None = None
    training_set: dict | None = None  # the model's, for its registered sha256: a worker checks the file it loads

    @classmethod
    def of_model(cls, model_row, *, palm: bool = True, threads: int | None = 1) -> DetectorSpec:
        if not model_row.path:
            raise ValueError(f"model {model_row.name!r} has no checkpoint path")
        from db.store.detections import SHA256_KEY

        digest = (model_row.training_set or {}).get(SHA256_KEY)
        return cls(str(model_row.name), str(model_row.path), model_row.architecture, palm, threads,
                   training_set={SHA256_KEY: digest} if digest else None)

    def open(self) -> Callable:
        """`detect(images, boxes, hands[, angles])`, with the palm retry where the in-process loop would use it; the
        angles are passed only to a detector that takes crop priors."""
        from app.loop.detectors import load_detector, load_palm
        from core.detector.palm_boxes import with_palm_retry

        detector = self.loader(self) if self.loader is not None else load_detector(self, self.threads)
        use_palm = self.palm and getattr(detector, "confidence_is_presence", False)
        takes = bool(getattr(detector, "uses_angles", False))
        detect = with_palm_retry(detector.detect, load_palm() if use_palm else None, angles=takes)
        if takes:
            return detect
        return lambda images, boxes, hands, angles=None: detect(images, boxes, hands)

    @property
    def uses_angles(self) -> bool:
        """Whether the detector takes crop priors, from its architecture (MediaPipe's landmark networks do)."""
        return str(self.architecture or "").startswith("mediapipe")


def detect_chunk(detect: Callable, items: WorkItems, batch: int = BATCH) -> Detections:
    """Read each item's image and run `detect(images, boxes, hands)` on the readable ones, `batch` at a time."""
    out = Detections.empty(len(items))
    for start in range(0, len(items), batch):
        idx = np.arange(start, min(start + batch, len(items)))
        images = [read_rgb(items.paths[i]) for i in idx]
        ok = np.array([im is not None for im in images], bool)
        out.unreadable[idx[~ok]] = True
        keep = idx[ok]
        if len(keep):
            kp, cf = detect([im for im in images if im is not None], items.boxes[keep],
                            [hand_name(h) for h in items.hands[keep]], angles=items.angles[keep])
            out.keypoints[keep], out.confidence[keep], out.detected[keep] = kp, cf, True
    return out


def split(n: int, workers: int, most: int) -> list[np.ndarray]:
    """Indices 0..n-1 in contiguous chunks of at most `most`, their number a multiple of `workers` where n allows
    (equal shares, so no worker waits on another's long tail)."""
    if n == 0:
        return []
    k = math.ceil(n / max(1, most))
    k = min(n, math.ceil(k / workers) * workers)
    return [c for c in np.array_split(np.arange(n), k) if len(c)]


class DetectWorker:
    """Loads its detector once, then detects chunk after chunk (run in process, or as a Ray actor). A detector that
    does not load is kept as the error `ready()` returns, so the driver reports it instead of retrying."""

    def __init__(self, spec: DetectorSpec):
        self.error: Exception | None = None
        try:
            self.detect = spec.open()
        except Exception as exc:  # noqa: BLE001 - handed to the driver whole
            self.error = exc

    def ready(self) -> tuple[int, Exception | None]:
        return os.getpid(), self.error

    def run(self, items: WorkItems) -> Detections:
        if self.error is not None:
            raise self.error
        return detect_chunk(self.detect, items)
