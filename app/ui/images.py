"""Decoded images for the UI: an LRU cache by bytes (thread safe), reduced JPEG decoding for big images, and JPEG
encoding of tiles."""

from __future__ import annotations

import threading
from collections import OrderedDict

import cv2
import numpy as np

_REDUCED = {1: cv2.IMREAD_COLOR, 2: cv2.IMREAD_REDUCED_COLOR_2, 4: cv2.IMREAD_REDUCED_COLOR_4,
            8: cv2.IMREAD_REDUCED_COLOR_8}


def read_rgb(path: str | None, reduce: int = 1) -> np.ndarray | None:
    """RGB uint8 image, optionally decoded at 1/reduce scale (JPEG DCT scaling: much faster for HD images)."""
    if not path:
        return None
    im = cv2.imread(path, _REDUCED[int(reduce)])
    return None if im is None else cv2.cvtColor(im, cv2.COLOR_BGR2RGB)


def reduce_factor(side: float, tile: int) -> int:
    """The largest decode reduction (1, 2, 4, 8) that keeps a crop of `side` pixels at least `tile` pixels wide."""
    f = 1
    while f < 8 and side / (2 * f) >= tile:
        f *= 2
    return f


class ImageCache:
    """Decoded RGB images by path, least recently used dropped past `max_bytes`. Thread safe."""

    def __init__(self, max_bytes: int = 512 << 20):
        self.max_bytes = int(max_bytes)
        self._d: OrderedDict[str, np.ndarray] = OrderedDict()
        self._bytes = 0
        self._lock = threading.Lock()
        self.hits = self.misses = 0

    def get(self, path: str | None, reduce: int = 1) -> np.ndarray | None:
        if not path:
            return None
        key = path if reduce == 1 else f"{path}|{reduce}"
        with self._lock:
            im = self._d.get(key)
            if im is not None:
                self._d.move_to_end(key)
                self.hits += 1
                return im
        self.misses += 1
        im = read_rgb(path, reduce)
        if im is None:
            return None
        with self._lock:
            if key not in self._d:
                self._d[key] = im
                self._bytes += im.nbytes
                while self._bytes > self.max_bytes and len(self._d) > 1:
                    _, old = self._d.popitem(last=False)
                    self._bytes -= old.nbytes
        return im


def encode_jpeg(rgb: np.ndarray, quality: int = 80) -> bytes:
    ok, buf = cv2.imencode(".jpg", rgb[..., ::-1], [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    if not ok:  # pragma: no cover
        raise RuntimeError("JPEG encoding failed")
    return buf.tobytes()
