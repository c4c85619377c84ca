"""MediaPipe's hand landmark network (converted to torch) as a detector with the CPM's `detect` interface.

The network takes a 224 × 224 RGB crop in [0, 1] with the hand upright (wrist → middle MCP pointing up, as
MediaPipe's tracking ROI) and about 1.1 × the hand length across, and returns 21 × (x, y, z) in crop pixels, hand
presence (a probability) and handedness. Our boxes are 2.2 × the hand size, so crops take `scale` = 0.5 of the box.

`detect(images, boxes, hands)`, per box:
1. crops at `rotations` (0°, 90°, 180°, 270°: the box says nothing about the hand's orientation); the crop with the
   highest presence wins;
2. (`refine`) a second crop re-centred on those landmarks and rotated so wrist → middle MCP points up, kept when its
   presence is not lower.
Left hands are mirrored into right hands (as for the CPM and as training does). Every keypoint's confidence is the
hand presence: the network predicts no per-keypoint score.

Measured on 136 ground-truth views of a synthetic dome10 capture (test boxes 2.2 × hand length, centred), PCK@0.2
easy / hard: upright crop of the whole box 0.34 / 0.37; 4 rotations 0.60 / 0.54; scale 0.5 + 4 rotations
0.94 / 0.81; + refine 0.93 / 0.82 (boxes shifted by 0.25 hand length: 0.60 / 0.53 without refine, 0.69 / 0.62 with).
"""

from __future__ import annotations

import threading
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from core.crop import check_boxes, crop_images, crop_matrices, crop_to_image
from core.crop_priors import knuckle_direction, upright_angle
from core.detector.detector import as_left
from core.detector.graph_model import GraphModel, make_runner

SIZE = 224
SCALE = 0.5  # landmark ROI side / our 2.2 × hand-size box
LANDMARKS, PRESENCE, HANDEDNESS = "Identity", "Identity_1", "Identity_2"
# Under this hand presence a prior's crop is taken to have missed the hand, and the rotation search runs: the loop's
# confidence threshold λ, under which a view takes no part in triangulation (0.5 searched twice as many views on the
# demo capture at the same PCK: bench/round.py).
PRIOR_MIN_PRESENCE = 0.2
# Landmarks turned further than this from upright in a prior's crop mean the prior pointed the wrong way (measured
# on 60 views: crops turned 135-180° from upright keep a presence of about 0.9, and their landmarks say so).
PRIOR_MAX_TURN_DEG = 45.0


@dataclass
class CropCounts:
    """What a detector has run so far: `views` detected, of them `with_prior` given an angle, `refined` (the prior's
    landmarks turned away from upright: one more crop) and `searched` (no prior, or its crop came back without a
    hand: rotation search and refine), and network `crops` in all."""

    views: int = 0
    with_prior: int = 0
    refined: int = 0
    searched: int = 0
    crops: int = 0
    _lock: threading.Lock = field(default_factory=threading.Lock, repr=False, compare=False)

    def add(self, **kw: int) -> None:
        with self._lock:
            for k, v in kw.items():
                setattr(self, k, getattr(self, k) + int(v))

    def as_dict(self) -> dict[str, float]:
        d = {k: getattr(self, k) for k in ("views", "with_prior", "refined", "searched", "crops")}
        d["crops_per_view"] = self.crops / self.views if self.views else 0.0
        return d


def upright_angles(kp: np.ndarray) -> np.ndarray:
    """Crop angles `(N,)` (degrees, for `crop_matrices`) that turn wrist → middle MCP of keypoints `(N, 21, 2)`
    upright; where either joint is missing, wrist → the mean of the finite MCPs, else 0."""
    a = upright_angle(knuckle_direction(kp))
    return np.where(np.isfinite(a), a, 0.0)


class LandmarkDetector:
    """`detect(images, boxes, hands)` → keypoints `(N, 21, 2)` in image pixels and confidences `(N, 21)`."""

    num_keypoints = 21
    input_size = SIZE
    confidence_is_presence = True  # one hand-presence score: low means "no hand in this box" (palm retry uses it)
    uses_angles = True  # `detect` takes crop priors' angles

    def __init__(self, model: GraphModel, *, runtime: str = "auto", threads: int | None = None,
                 rotations: Sequence[float] = (0.0, 90.0, 180.0, 270.0), scale: float = SCALE, refine: bool = True,
                 prior_min_presence: float = PRIOR_MIN_PRESENCE, source: str = ""):
        if model.task != "hand_landmark":
            raise ValueError(f"{model.path}: a {model.task} network, not a hand landmark network")
        g = model.graph
        try:
            self._idx = [g.output_index(n) for n in (LANDMARKS, PRESENCE, HANDEDNESS)]
        except KeyError as exc:
            raise ValueError(str(exc).strip("'\"")) from None
        if g.shapes[g.inputs[0]][1:] != [SIZE, SIZE, 3]:
            raise ValueError(f"{model.path}: input {g.shapes[g.inputs[0]]}, expected (1, {SIZE}, {SIZE}, 3)")
        self.model = model
        self.runner = make_runner(model, runtime, threads)
        self.rotations = tuple(float(r) for r in rotations)
        self.scale = float(scale)
        self.refine = bool(refine)
        self.prior_min_presence = float(prior_min_presence)
        self.counts = CropCounts()
        self.source = source or model.path
        self.arch = model.arch

    @classmethod
    def load(cls, path: str | Path, **kw) -> LandmarkDetector:
        return cls(GraphModel.load(path), source=str(path), **kw)

    def run_crops(self, crops: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Landmarks `(N, 21, 2)` in crop pixels, presence `(N,)`, handedness `(N,)` for uint8 crops `(N, S, S, 3)`."""
        n = len(crops)
        if n == 0:
            return np.zeros((0, 21, 2)), np.zeros(0), np.zeros(0)
        self.counts.add(crops=n)
        outs = self.runner(np.asarray(crops, np.float32) / 255.0)
        lm, pres, hand = (outs[i] for i in self._idx)
        return (lm.reshape(n, 21, 3)[..., :2].astype(np.float64), pres.reshape(n).astype(np.float64),
                hand.reshape(n).astype(np.float64))

    def detect(self, images, boxes, hands=None, angles=None) -> tuple[np.ndarray, np.ndarray]:
        """Keypoints `(N, 21, 2)` in image pixels and confidences `(N, 21)` (the hand presence) for N boxes `(N, 3)`;
        `images` one RGB uint8 image or N of them, `hands` as for `Detector.detect`. `angles` `(N,)` (degrees, NaN:
        none) are crop priors (`core.crop_priors`): such a box is cropped once, turned by its angle; only where its
        presence comes back under `prior_min_presence` does it run the rotation search and refine pass too."""
        b = np.atleast_2d(np.asarray(boxes, dtype=np.float64))
        n = len(b)
        imgs = [images] * n if isinstance(images, np.ndarray) and images.ndim == 3 else list(images)
        if len(imgs) != n:
            raise ValueError(f"detect: {len(imgs)} images for {n} boxes")
        if n == 0:
            return np.zeros((0, 21, 2)), np.zeros((0, 21))
        for i, im in enumerate(imgs):
            if not (isinstance(im, np.ndarray) and im.ndim == 3 and im.shape[2] == 3 and im.dtype == np.uint8):
                raise ValueError(f"image {i}: expected an RGB uint8 array (H, W, 3), got "
                                 f"{getattr(im, 'shape', type(im))} {getattr(im, 'dtype', '')}")
        check_boxes(b, [(im.shape[1], im.shape[0]) for im in imgs])
        a = np.full(n, np.nan) if angles is None else np.asarray(angles, np.float64).reshape(-1)
        if a.shape != (n,):
            raise ValueError(f"detect: {a.size} angles for {n} boxes")
        left = as_left(hands, n)
        kp, p = np.full((n, 21, 2), np.nan), np.full(n, -np.inf)
        prior = np.flatnonzero(np.isfinite(a))
        turned = np.zeros(0, np.int64)
        if len(prior):
            side = b[prior, 2] * self.scale
            M = crop_matrices(np.column_stack([b[prior, :2], side]), SIZE, mirror=left[prior], angle_deg=a[prior])
            lm, pres, _ = self.run_crops(crop_images([imgs[i] for i in prior], M, SIZE))
            kp[prior], p[prior] = crop_to_image(lm, M), pres
            # The network finds a hand turned well away from upright, and says so in its landmarks: where they
            # disagree with the prior, one more crop turned by the landmarks themselves (the refine pass).
            turned = prior[np.abs(upright_angles(lm)) > PRIOR_MAX_TURN_DEG]
            if len(turned):
                kp[turned], p[turned] = self._refine([imgs[i] for i in turned], kp[turned], p[turned], b[turned, 2]
                                                     * self.scale, left[turned])
        search = np.flatnonzero(p < self.prior_min_presence)  # no prior, or the prior's crop shows no hand
        if len(search):
            kp_s, p_s = self._search([imgs[i] for i in search], b[search], left[search])
            better = p_s > p[search]
            kp[search[better]], p[search[better]] = kp_s[better], p_s[better]
        self.counts.add(views=n, with_prior=len(prior), refined=len(turned), searched=len(search))
        return kp, np.repeat(p[:, None], 21, axis=1)

    def _search(self, imgs, b, left) -> tuple[np.ndarray, np.ndarray]:
        """Without a prior: crops at every rotation, the one of highest presence kept, then (`refine`) the pass."""
        n, R = len(b), len(self.rotations)
        bb = np.repeat(b, R, axis=0)
        bb[:, 2] *= self.scale
        M = crop_matrices(bb, SIZE, mirror=np.repeat(left, R), angle_deg=np.tile(self.rotations, n))
        lm, pres, _ = self.run_crops(crop_images([im for im in imgs for _ in range(R)], M, SIZE))
        kp_all = crop_to_image(lm, M).reshape(n, R, 21, 2)
        pres = pres.reshape(n, R)
        best = np.argmax(pres, axis=1)
        kp = kp_all[np.arange(n), best]
        p = pres[np.arange(n), best]
        if self.refine:
            kp, p = self._refine(imgs, kp, p, bb[:, 2].reshape(n, R)[:, 0], left)
        return kp, p
    def _refine(self, imgs, kp, p, side, left):
        """Re-crop on the first pass's landmarks, upright; keep where presence does not drop."""
        lo, hi = kp.min(axis=1), kp.max(axis=1)
        b2 = np.concatenate([(lo + hi) / 2, side[:, None]], axis=1)
        ok = np.all(np.isfinite(b2), axis=1)
        if not ok.any():
            return kp, p
        idx = np.flatnonzero(ok)
        M2 = crop_matrices(b2[idx], SIZE, mirror=left[idx], angle_deg=upright_angles(kp[idx]))
        lm2, p2, _ = self.run_crops(crop_images([imgs[i] for i in idx], M2, SIZE))
        kp2 = crop_to_image(lm2, M2)
        better = p2 >= p[idx]
        kp, p = kp.copy(), p.copy()
        kp[idx[better]] = kp2[better]
        p[idx[better]] = p2[better]
        return kp, p
