"""Hand crops: the paper's box rules (§4) and exact image <-> crop coordinate maps.

A *box* is a square in image pixels, stored as `(cx, cy, side)`; boxes of N hands are `(N, 3)` float arrays.
The square covers `[cx - side/2, cx + side/2] × [cy - side/2, cy + side/2]` in continuous pixel coordinates
(pixel-centre convention: pixel (0, 0) covers [-0.5, 0.5]²).

A crop of `size` pixels is an affine map of that square onto `[-0.5, size - 0.5]²`:

    u = k · Rot(angle) · (x - c) + (size - 1) / 2,     k = size / side

followed, for left hands, by the mirror `u' = size - 1 - u` (so a left hand becomes a right hand, as the detector
expects, and mirroring twice is exact). The maps are `(N, 2, 3)` float64 matrices `M` with `u = M[:, :2] @ x + M[:, 2]`;
`crop_images` samples with `cv2.warpAffine` using the same matrices, so the pixel values and the keypoint maps agree.

Box rules (Simon et al. 2017, §4):
- hand centre from the 2D wrist and elbow: 0.15 × forearm length beyond the wrist along elbow → wrist;
- training: a square of side 2.2·B around the hand joints, B the larger side of their tightest bounding box;
- test: B = 0.7·H with H the head length, or B = the metric hand size projected at the hand's depth.
"""

from __future__ import annotations

from collections.abc import Sequence

import cv2
import numpy as np

TRAIN_SCALE = 2.2  # crop side / B
FOREARM_EXTENSION = 0.15  # hand centre beyond the wrist, as a fraction of the forearm length
HEAD_TO_HAND = 0.7  # B = 0.7 × head length at test time


# -- box rules ------------------------------------------------------------------------------------------------
def hand_center_from_arm(wrist: np.ndarray, elbow: np.ndarray, extension: float = FOREARM_EXTENSION) -> np.ndarray:
    """Hand centres (..., d), in the image (d = 2) or in 3D (d = 3): `extension` × forearm length beyond the wrist,
    along elbow → wrist."""
    wrist = np.asarray(wrist, dtype=np.float64)
    elbow = np.asarray(elbow, dtype=np.float64)
    return wrist + extension * (wrist - elbow)


def tight_boxes(keypoints: np.ndarray, valid: np.ndarray | None = None) -> np.ndarray:
    """Tight axis-aligned boxes `(N, 4)` as (x0, y0, x1, y1) around the valid keypoints `(N, P, 2)`.

    Keypoints that are NaN or have `valid` False are ignored; a hand without any valid keypoint gets NaN.
    """
    kp = np.asarray(keypoints, dtype=np.float64)
    if kp.ndim == 2:
        kp = kp[None]
    ok = np.all(np.isfinite(kp), axis=-1)
    if valid is not None:
        ok &= np.asarray(valid, bool).reshape(ok.shape)
    lo = np.where(ok[..., None], kp, np.inf).min(axis=1)
    hi = np.where(ok[..., None], kp, -np.inf).max(axis=1)
    out = np.concatenate([lo, hi], axis=-1)
    out[~ok.any(axis=1)] = np.nan
    return out


def training_boxes(keypoints: np.ndarray, valid: np.ndarray | None = None, scale: float = TRAIN_SCALE) -> np.ndarray:
    """Training boxes `(N, 3)`: centred on the tight box of the hand joints, side `scale` × its larger side."""
    tb = tight_boxes(keypoints, valid)
    centre = (tb[:, :2] + tb[:, 2:]) / 2.0
    B = np.max(tb[:, 2:] - tb[:, :2], axis=1)
    return np.concatenate([centre, (scale * B)[:, None]], axis=1)


def boxes_from_head(center: np.ndarray, head_length: np.ndarray, ratio: float = HEAD_TO_HAND,
                    scale: float = TRAIN_SCALE) -> np.ndarray:
    """Test-time boxes `(N, 3)` around hand centres `(N, 2)` with B = `ratio` × head length `(N,)` (pixels)."""
    c = np.atleast_2d(np.asarray(center, dtype=np.float64))
    H = np.broadcast_to(np.asarray(head_length, dtype=np.float64), (len(c),))
    return np.concatenate([c, (scale * ratio * H)[:, None]], axis=1)


def boxes_from_hand_size(center: np.ndarray, hand_size_px: np.ndarray, scale: float = TRAIN_SCALE) -> np.ndarray:
    """Test-time boxes `(N, 3)` with B given directly in pixels (e.g. `hand_size_px` of the synthetic singles)."""
    c = np.atleast_2d(np.asarray(center, dtype=np.float64))
    B = np.broadcast_to(np.asarray(hand_size_px, dtype=np.float64), (len(c),))
    return np.concatenate([c, (scale * B)[:, None]], axis=1)


def metric_boxes(rig, centers3d: np.ndarray, hand_size: float, scale: float = TRAIN_SCALE) -> np.ndarray:
    """Boxes `(..., V, 3)` for a calibrated rig: hand centres `(..., 3)` (world units) projected into every view,
    B = the metric hand size `hand_size` (same units) projected at the centre's depth, f·size/z.

    `rig` is a `core.camera.Rig`; the focal length used is the mean of fx and fy of each view. A centre behind a
    camera gets NaN.
    """
    X = np.asarray(centers3d, dtype=np.float64)[..., None, :]  # (..., 1, 3)
    uv = rig.project(X)[..., 0, :]  # (..., V, 2)
    z = rig.depth(X)[..., 0]  # (..., V)
    f = (rig.K[:, 0, 0] + rig.K[:, 1, 1]) / 2.0
    with np.errstate(divide="ignore", invalid="ignore"):
        B = np.where(z > 0, f * hand_size / z, np.nan)
    return np.concatenate([uv, (scale * B)[..., None]], axis=-1)


def check_boxes(boxes: np.ndarray, image_sizes: np.ndarray | Sequence[tuple[int, int]], what: str = "box") -> None:
    """Raise ValueError for boxes `(N, 3)` that are not finite, have side <= 0, or do not overlap their image.

    `image_sizes` is `(N, 2)` as (width, height), or one (width, height) for all. Boxes partly outside the image
    are fine (the crop is padded with black).
    """
    b = np.atleast_2d(np.asarray(boxes, dtype=np.float64))
    if b.shape[-1] != 3:
        raise ValueError(f"{what}: boxes must be (N, 3) as (cx, cy, side), got shape {b.shape}")
    sz = np.broadcast_to(np.asarray(image_sizes, dtype=np.float64), (len(b), 2))
    for i, (cx, cy, s) in enumerate(b):
        if not (np.isfinite(cx) and np.isfinite(cy) and np.isfinite(s)) or s <= 0:
            raise ValueError(f"{what} {i}: invalid box (cx={cx}, cy={cy}, side={s})")
        w, h = sz[i]
        if cx + s / 2 <= -0.5 or cx - s / 2 >= w - 0.5 or cy + s / 2 <= -0.5 or cy - s / 2 >= h - 0.5:
            raise ValueError(f"{what} {i}: box (cx={cx:.1f}, cy={cy:.1f}, side={s:.1f}) lies outside the "
                             f"{int(w)}x{int(h)} image")


# -- affine maps ----------------------------------------------------------------------------------------------
def crop_matrices(boxes: np.ndarray, size: int, mirror: np.ndarray | bool | None = None,
                  angle_deg: np.ndarray | float | None = None) -> np.ndarray:
    """Image → crop affine maps `(N, 2, 3)` for boxes `(N, 3)`.

    `angle_deg` (N,) rotates the crop content counter-clockwise on screen about the box centre; `mirror` (N,) bool
    flips the crop left-right (left hands → right hands).
    """
    b = np.atleast_2d(np.asarray(boxes, dtype=np.float64))
    n = len(b)
    k = size / b[:, 2]
    a = np.zeros(n) if angle_deg is None else np.broadcast_to(np.radians(np.asarray(angle_deg, float)), (n,))
    # y points down, so a counter-clockwise rotation on screen is the matrix [[c, s], [-s, c]].
    c, s = np.cos(a), np.sin(a)
    A = np.empty((n, 2, 2))
    A[:, 0, 0], A[:, 0, 1], A[:, 1, 0], A[:, 1, 1] = c, s, -s, c
    A *= k[:, None, None]
    half = (size - 1) / 2.0
    t = half - np.einsum("nij,nj->ni", A, b[:, :2])
    M = np.concatenate([A, t[:, :, None]], axis=2)
    if mirror is not None:
        m = np.broadcast_to(np.asarray(mirror, bool), (n,))
        M[m, 0, :] *= -1.0
        M[m, 0, 2] += size - 1.0
    return M


def invert_affine(M: np.ndarray) -> np.ndarray:
    """Inverse maps `(..., 2, 3)` of affine maps `(..., 2, 3)`."""
    M = np.asarray(M, dtype=np.float64)
    A, t = M[..., :2], M[..., 2]
    Ai = np.linalg.inv(A)
    return np.concatenate([Ai, -np.einsum("...ij,...j->...i", Ai, t)[..., None]], axis=-1)


def apply_affine(M: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Map points `(N, ..., 2)` by per-item affine maps `(N, 2, 3)`; NaN stays NaN."""
    M = np.asarray(M, dtype=np.float64)
    p = np.asarray(points, dtype=np.float64)
    shape = p.shape
    q = p.reshape(len(M), -1, 2)
    out = np.einsum("nij,npj->npi", M[:, :, :2], q) + M[:, None, :, 2]
    return out.reshape(shape)


def image_to_crop(points: np.ndarray, M: np.ndarray) -> np.ndarray:
    """Image pixels `(N, P, 2)` → crop pixels, for the maps `M (N, 2, 3)` from `crop_matrices`."""
    return apply_affine(M, points)


def crop_to_image(points: np.ndarray, M: np.ndarray) -> np.ndarray:
    """Crop pixels `(N, P, 2)` → image pixels (exact inverse of `image_to_crop`)."""
    return apply_affine(invert_affine(M), points)


def crop_images(images: Sequence[np.ndarray] | np.ndarray, M: np.ndarray, size: int,
                antialias: bool = True, border_value: int = 0) -> np.ndarray:
    """Crops `(N, size, size, C)` sampled from `images` (one per map, or a single image for all) by maps `M`.

    Bilinear sampling; when a crop shrinks its box by more than 2× and `antialias` is on, the box is first sampled
    at an intermediate resolution and shrunk with area averaging — the composite is the same affine map exactly.
    """
    M = np.asarray(M, dtype=np.float64)
    n = len(M)
    single = isinstance(images, np.ndarray) and images.ndim in (2, 3)
    if not single and len(images) != n:
        raise ValueError(f"crop_images: {len(images)} images for {n} boxes")
    first = images if single else images[0]
    out = np.empty((n, size, size) + first.shape[2:], dtype=first.dtype)
    for i in range(n):
        img = images if single else images[i]
        k = float(np.sqrt(abs(np.linalg.det(M[i, :, :2]))))
        if antialias and k < 0.5:
            big = int(min(np.ceil(size / k), 4 * size))
            r = big / size
            # crop pixel u = (u2 + 0.5) / r - 0.5  <=>  u2 = r (u + 0.5) - 0.5
            M2 = M[i] * r
            M2[:, 2] += (r - 1.0) / 2.0
            tmp = cv2.warpAffine(img, M2, (big, big), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT,
                                 borderValue=border_value)
            crop = cv2.resize(tmp, (size, size), interpolation=cv2.INTER_AREA)
        else:
            crop = cv2.warpAffine(img, M[i], (size, size), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT,
                                  borderValue=border_value)
        out[i] = crop.reshape(out.shape[1:])
    return out


def square_box_of_image(width: int, height: int) -> np.ndarray:
    """The box `(3,)` of a whole image: centred, side = the larger image side."""
    return np.array([(width - 1) / 2.0, (height - 1) / 2.0, float(max(width, height))])
