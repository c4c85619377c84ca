"""Inference: crops around hands → CPM → keypoints in image pixels with confidences."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch

from core.crop import check_boxes, crop_images, crop_matrices, crop_to_image
from core.detector.checkpoint import check_compatible, load_checkpoint, model_from_checkpoint
from core.detector.config import DetectorConfig, make_config
from core.detector.maps import decode_maps
from core.detector.model import CPM


def as_left(hands, n: int) -> np.ndarray:
    """(N,) bool from None (all right), bools, or "left"/"right" strings."""
    if hands is None:
        return np.zeros(n, bool)
    if isinstance(hands, str):
        hands = [hands] * n
    arr = np.asarray(hands)
    if arr.dtype.kind in "UO":
        bad = set(arr.tolist()) - {"left", "right"}
        if bad:
            raise ValueError(f"hands must be 'left' or 'right', got {sorted(bad)}")
        arr = arr == "left"
    return np.broadcast_to(arr.astype(bool), (n,)).copy()


class Detector:
    """A hand keypoint detector d(·): image crops around right hands → P keypoints with confidences.

    `detect(images, boxes, hands)` is the entry point for callers (bootstrapping, the UI, video): it crops,
    mirrors left hands, runs the network in batches under `torch.inference_mode`, decodes the maps and maps the
    keypoints back into image pixels.
    """

    def __init__(self, model: CPM, *, threads: int | None = None, batch_size: int = 32, source: str = ""):
        self.model = model.eval().to(memory_format=torch.channels_last)
        self.config: DetectorConfig = model.config
        self.threads = threads
        self.batch_size = int(batch_size)
        self.source = source
        c = self.config
        self._mean = torch.tensor(c.mean, dtype=torch.float32).view(1, 3, 1, 1) * 255.0
        self._scale = 1.0 / (torch.tensor(c.std, dtype=torch.float32).view(1, 3, 1, 1) * 255.0)

    # -- construction ------------------------------------------------------------------------------------------
    @classmethod
    def load(cls, path: str | Path, *, threads: int | None = None, batch_size: int = 32,
             arch: str | None = None, num_keypoints: int | None = 21) -> Detector:
        """Load a checkpoint written by `core.training` (full or exported); ValueError naming the file if it is not
        a detector checkpoint or does not match `arch` / `num_keypoints`."""
        ckpt = load_checkpoint(path)
        check_compatible(ckpt, path, arch=arch, num_keypoints=num_keypoints)
        return cls(model_from_checkpoint(ckpt, path), threads=threads, batch_size=batch_size, source=str(path))

    @classmethod
    def random(cls, arch: str = "cpu", seed: int = 0, threads: int | None = None, **overrides) -> Detector:
        """An untrained detector (for tests and benchmarks)."""
        torch.manual_seed(seed)
        return cls(CPM(make_config(arch, **overrides)), threads=threads)

    @property
    def input_size(self) -> int:
        return self.config.input_size

    @property
    def num_keypoints(self) -> int:
        return self.config.num_keypoints

    # -- inference -------------------------------------------------------------------------------------------
    def _threads(self):
        if self.threads is not None and torch.get_num_threads() != self.threads:
            torch.set_num_threads(int(self.threads))

    def preprocess(self, crops: np.ndarray) -> torch.Tensor:
        """uint8 RGB crops `(N, S, S, 3)` → normalised float tensor `(N, 3, S, S)` (channels-last memory)."""
        x = torch.from_numpy(np.ascontiguousarray(crops)).permute(0, 3, 1, 2).float()
        return ((x - self._mean) * self._scale).contiguous(memory_format=torch.channels_last)

    def detect_crops(self, crops: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Keypoints `(N, P, 2)` in crop pixels and confidences `(N, P)` for right-hand crops `(N, S, S, 3)` uint8."""
        crops = np.asarray(crops)
        S = self.config.input_size
        if crops.ndim != 4 or crops.shape[1:] != (S, S, 3):
            raise ValueError(f"crops must be (N, {S}, {S}, 3) uint8, got {crops.shape}")
        P = self.config.num_keypoints
        kps, confs = [], []
        self._threads()
        with torch.inference_mode():
            for i in range(0, len(crops), self.batch_size):
                maps = self.model(self.preprocess(crops[i:i + self.batch_size]))[-1][:, :P]
                kp, cf = decode_maps(maps, self.config.map_stride, S)
                kps.append(kp)
                confs.append(cf)
        if not kps:
            return np.zeros((0, P, 2)), np.zeros((0, P))
        return np.concatenate(kps), np.concatenate(confs)

    def crop(self, images: Sequence[np.ndarray] | np.ndarray, boxes: np.ndarray, hands=None
             ) -> tuple[np.ndarray, np.ndarray]:
        """Network-input crops `(N, S, S, 3)` and their image → crop maps `(N, 2, 3)` (left hands mirrored)."""
        b = np.atleast_2d(np.asarray(boxes, dtype=np.float64))
        n = len(b)
        single = isinstance(images, np.ndarray) and images.ndim == 3
        imgs = [images] * n if single else list(images)
        if len(imgs) != n:
            raise ValueError(f"detect: {len(imgs)} images for {n} boxes")
        for i, im in enumerate(imgs):
            if not (isinstance(im, np.ndarray) and im.ndim == 3 and im.shape[2] == 3 and im.dtype == np.uint8):
                raise ValueError(f"image {i}: expected an RGB uint8 array (H, W, 3), got "
                                 f"{getattr(im, 'shape', type(im))} {getattr(im, 'dtype', '')}")
        check_boxes(b, [(im.shape[1], im.shape[0]) for im in imgs] if n else np.zeros((0, 2)))
        M = crop_matrices(b, self.config.input_size, mirror=as_left(hands, n))
        crops = crop_images(imgs, M, self.config.input_size) if n else np.zeros((0, self.input_size,
                                                                                  self.input_size, 3), np.uint8)
        return crops, M

    def detect(self, images: Sequence[np.ndarray] | np.ndarray, boxes: np.ndarray, hands=None
               ) -> tuple[np.ndarray, np.ndarray]:
        """Detect the keypoints of N hands.

        images: one RGB uint8 image `(H, W, 3)` for all boxes, or a sequence of N of them (one per box).
        boxes: `(N, 3)` squares `(cx, cy, side)` in image pixels (see `core.crop`), e.g. `training_boxes`,
            `boxes_from_head` or `metric_boxes`.
        hands: None (all right hands), "left"/"right", or per box strings or bools (True = left).
        Returns keypoints `(N, P, 2)` in image pixels and confidences `(N, P)` in [0, 1].
        """
        crops, M = self.crop(images, boxes, hands)
        kp, conf = self.detect_crops(crops)
        return crop_to_image(kp, M) if len(kp) else kp, conf
