"""Training and evaluation samples: one hand in one image (`Sample`), the synthetic singles layout
(`load_singles`), image decoding with errors that name the file, and the batches detection runs on.

Shared by core.training and core.evaluate (neither imports the other for these).
"""

from __future__ import annotations

import json
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from core.crop import training_boxes
from core.formats.images import ImageFileError, decodable, probe_image_bytes, read_image_file
from core.skeleton import HANDS, NUM_KEYPOINTS

TRAIN_SCALE = 2.2


class ImageReadError(ValueError):
    """A training image that is missing or cannot be decoded; `path` names it, `missing` tells which."""

    def __init__(self, message: str, path: str | None = None, missing: bool = False):
        super().__init__(message)
        self.path = path
        self.missing = missing


def load_image(src: str | Path | np.ndarray | bytes, name: str | None = None) -> np.ndarray:
    """RGB uint8 `(H, W, 3)` from a file path, encoded bytes or an array; ImageReadError (a ValueError) naming the
    file if it is missing or cannot be decoded."""
    if isinstance(src, np.ndarray):
        if src.ndim != 3 or src.shape[2] != 3 or src.dtype != np.uint8:
            raise ValueError(f"{name or 'image'}: expected an RGB uint8 (H, W, 3) array, got {src.shape} {src.dtype}")
        return src
    if isinstance(src, bytes | bytearray | memoryview):
        data = np.frombuffer(src, np.uint8)
    else:
        path = Path(src)
        name = name or str(path)
        try:
            data = np.frombuffer(read_image_file(path), np.uint8)
        except ImageFileError as exc:
            raise ImageReadError(f"{name}: cannot read image ({str(exc).removeprefix(f'{path}: ')})", str(path),
                                 missing=exc.status == "missing") from None
    why = decodable(bytes(data[:65536])) if data.size else None  # the header is within the first bytes
    if why is not None:
        raise ImageReadError(f"{name or 'image'}: {why}", None if isinstance(src, bytes | bytearray | memoryview)
                             else str(src))
    try:
        img = cv2.imdecode(data, cv2.IMREAD_COLOR) if data.size else None
    except cv2.error:
        img = None
    if img is None:
        raise ImageReadError(f"{name or 'image'}: not a readable image (corrupt or unknown format)",
                             None if isinstance(src, bytes | bytearray | memoryview) else str(src))
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def image_problem(path: str | Path) -> tuple[str, str] | None:
    """None if the image file is sound, else ('missing' | 'corrupt', why), to check a training set before training.

    JPEG and PNG files get the structural check of `probe_image_bytes` (garbage inside an intact header decodes
    with mere warnings; about 1 ms an image, so checking a whole training set costs seconds); other formats are
    decoded at 1/8 scale. A file that passes and still fails to decode in training is marked then."""
    try:
        raw = read_image_file(path)
    except ImageFileError as exc:
        return exc.status, str(exc).removeprefix(f"{path}: ")
    if raw[:2] == b"\xff\xd8" or raw[:8] == b"\x89PNG\r\n\x1a\n":
        status, _, _, why = probe_image_bytes(raw)
        return None if status == "ok" else ("corrupt", str(why))
    data = np.frombuffer(raw, np.uint8)
    if not data.size or cv2.imdecode(data, cv2.IMREAD_REDUCED_GRAYSCALE_8) is None:
        return "corrupt", "cannot be decoded"
    return None


@dataclass
class Sample:
    """One hand: an image (path or RGB array), keypoints `(P, 2)` in its pixels (NaN = missing), weights `(P,)`.

    `box` is the training box `(cx, cy, side)` (default: the paper's rule, 2.2 × the tight box of the joints);
    `norm` the PCK normalising length in pixels (default: the tight box's larger side B); `test_box` the test-time
    box (default: 2.2 × `norm` around the tight box's centre). `meta` carries view angles and the like.
    """

    image: str | Path | np.ndarray
    keypoints: np.ndarray
    weights: np.ndarray | None = None
    hand: str = "right"
    box: np.ndarray | None = None
    norm: float | None = None
    test_box: np.ndarray | None = None
    meta: dict = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.keypoints = np.asarray(self.keypoints, dtype=np.float64).reshape(-1, 2)
        P = len(self.keypoints)
        finite = np.all(np.isfinite(self.keypoints), axis=-1)
        self.weights = (np.ones(P) if self.weights is None else np.asarray(self.weights, np.float64)) * finite
        if self.hand not in HANDS:
            raise ValueError(f"{self.name}: hand must be 'right' or 'left', not {self.hand!r}")
        if not (self.weights > 0).any() and (self.box is None or self.norm is None):
            raise ValueError(f"{self.name}: a sample without keypoints needs an explicit box and norm")
        if self.box is None:
            self.box = training_boxes(self.keypoints[None], self.weights[None] > 0, TRAIN_SCALE)[0]
        self.box = np.asarray(self.box, np.float64).reshape(3)
        if self.norm is None:
            self.norm = float(self.box[2] / TRAIN_SCALE)
        if self.test_box is None:
            self.test_box = np.array([self.box[0], self.box[1], TRAIN_SCALE * self.norm])
        self.test_box = np.asarray(self.test_box, np.float64).reshape(3)

    @property
    def name(self) -> str:
        return str(self.image) if not isinstance(self.image, np.ndarray) else self.meta.get("name", "<array>")


def load_singles(folder: str | Path, occluded_weight: float = 1.0) -> list[Sample]:
    """Samples of a synthetic singles folder (`labels.json` + `images/`, docs/conventions.md).

    Every labelled keypoint gets weight 1, occluded ones (`visible` False) `occluded_weight`. The PCK normaliser is
    `hand_size_px`, and the test box is 2.2 × hand_size_px around the centre of the joints' tight box.
    """
    folder = Path(folder)
    labels = folder / "labels.json"
    if not labels.is_file():
        raise FileNotFoundError(f"{labels}: no such file (expected a singles folder with labels.json)")
    try:
        doc = json.loads(labels.read_text())
        items = doc["items"]
    except (json.JSONDecodeError, KeyError, TypeError, UnicodeDecodeError, RecursionError) as exc:
        raise ValueError(f"{labels}: not a singles labels file ({type(exc).__name__}: {str(exc)[:80]})") from None
    samples = []
    for i, it in enumerate(items):
        try:
            kp = np.asarray(it["keypoints"], dtype=np.float64)
            if kp.shape != (NUM_KEYPOINTS, 2):
                raise ValueError(f"keypoints have shape {kp.shape}, expected ({NUM_KEYPOINTS}, 2)")
            vis = np.asarray(it.get("visible", [True] * NUM_KEYPOINTS), bool)
            w = np.where(vis, 1.0, occluded_weight)
            img = folder / it["image"]
            meta = {k: it[k] for k in ("azimuth_deg", "elevation_deg", "hand_size_px", "width", "height") if k in it}
            meta["visible"] = vis
            meta["name"] = str(img)
            hs = it.get("hand_size_px")
            s = Sample(img, kp, w, hand=it.get("hand", "right"), meta=meta,
                       norm=float(hs) if hs is not None and float(hs) > 0 else None)
        except (KeyError, TypeError, ValueError) as exc:
            raise ValueError(f"{labels}: item {i}: {exc}") from None
        samples.append(s)
    return samples


def iter_eval_batches(samples: Sequence[Sample], box: str = "test", batch_size: int = 64
                      ) -> Iterator[tuple[list[np.ndarray], np.ndarray, list[str]]]:
    """(images, boxes (B, 3), hands) batches for detection, with the test-time or the training box."""
    if box not in ("test", "train"):
        raise ValueError(f"box must be 'test' or 'train', not {box!r}")
    for i in range(0, len(samples), batch_size):
        chunk = samples[i:i + batch_size]
        images = [load_image(s.image, s.name) for s in chunk]
        boxes = np.stack([s.test_box if box == "test" else s.box for s in chunk])
        yield images, boxes, [s.hand for s in chunk]
