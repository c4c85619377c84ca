"""Per-camera intrinsics from board corners: `cv2.calibrateCamera` with the 5-term distortion (k1 k2 p1 p2 k3),
on frames that see enough of the board; frames with poor coverage or a high error are dropped with a reason."""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

from core.calib import CalibrationInputError

MIN_CORNERS = 6          # per frame, for a pose
MIN_AREA = 0.003         # corner hull / image area below which a view says little about the lens
MIN_FRAMES = 4           # calibrateCamera needs several orientations
MAX_VIEWS = 60           # frames given to calibrateCamera (its cost grows with them; more add little)


@dataclass
class Intrinsics:
    K: np.ndarray                       # (3, 3)
    dist: np.ndarray                    # (5,)
    rms: float                          # px, over the frames used
    frames: np.ndarray                  # indices (into the F sampled frames) used
    dropped: dict[int, str] = field(default_factory=dict)  # frame index -> reason


def frame_quality(corners: np.ndarray, obj: np.ndarray, size: tuple[int, int]) -> tuple[np.ndarray, list[str]]:
    """(usable (F,) bool, reason per frame ('' when usable)) of one camera's corners (F, N, 2)."""
    seen = np.isfinite(corners[..., 0])
    reasons = []
    area_img = float(size[0] * size[1])
    for f in range(len(corners)):
        n = int(seen[f].sum())
        if n == 0:
            reasons.append("no board")
            continue
        if n < MIN_CORNERS:
            reasons.append(f"{n} corners (< {MIN_CORNERS})")
            continue
        b = obj[seen[f], :2]
        if np.linalg.matrix_rank(b - b.mean(0), tol=1e-6 * float(np.ptp(obj[:, :2]) or 1.0)) < 2:
            reasons.append("corners on one line")
            continue
        hull = cv2.convexHull(corners[f, seen[f]].astype(np.float32))
        if cv2.contourArea(hull) < MIN_AREA * area_img:
            reasons.append(f"board covers {cv2.contourArea(hull) / area_img:.2%} of the image")
            continue
        reasons.append("")
    return np.array([r == "" for r in reasons]), reasons


def _spread(indices: np.ndarray, k: int) -> np.ndarray:
    if len(indices) <= k:
        return indices
    return indices[np.unique(np.round(np.linspace(0, len(indices) - 1, k)).astype(int))]


def calibrate_intrinsics(corners: np.ndarray, obj: np.ndarray, size: tuple[int, int], name: str = "",
                         fix_k3: bool = True, max_views: int = MAX_VIEWS, max_error: float = 1.0) -> Intrinsics:
    """Intrinsics of one camera from its corners (F, N, 2) of a board with corners `obj` (N, 3).

    Frames with a per-view RMS above max(3 × median, `max_error`) px are dropped and the camera recalibrated.
    """
    usable, reasons = frame_quality(corners, obj, size)
    dropped = {f: r for f, r in enumerate(reasons) if r and r != "no board"}
    good = np.flatnonzero(usable)
    if len(good) < MIN_FRAMES:
        raise CalibrationInputError(f"camera {name}: only {len(good)} frames show enough of the board for its "
                                    f"intrinsics (need {MIN_FRAMES})")
    chosen = _spread(good, max_views)
    flags = cv2.CALIB_FIX_K3 if fix_k3 else 0
    for attempt in range(2):
        K, dist, errs = _calibrate(corners, obj, chosen, size, flags)
        limit = max(3.0 * float(np.median(errs)), max_error)
        bad = errs > limit
        if attempt == 1 or not bad.any() or len(chosen) - bad.sum() < MIN_FRAMES:
            break
        for f, e in zip(chosen[bad], errs[bad], strict=True):
            dropped[int(f)] = f"reprojection error {e:.2f} px (> {limit:.2f})"
        chosen = chosen[~bad]
    rms = float(np.sqrt(np.mean(errs ** 2)))
    return Intrinsics(K, np.pad(dist.ravel()[:5], (0, max(0, 5 - dist.size))), rms, chosen, dropped)


PINHOLE = cv2.CALIB_FIX_K1 | cv2.CALIB_FIX_K2 | cv2.CALIB_FIX_K3 | cv2.CALIB_ZERO_TANGENT_DIST


def _calibrate(corners, obj, frames, size, flags) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """calibrateCamera in two steps from a closed-form focal length: a pinhole fit with the principal point at the
    centre first, then everything from there. Started from nothing with all terms free, it can fall into a
    degenerate solution (a focal length of a few dozen pixels, the principal point off the image) on an otherwise
    ordinary camera. If the second step still lands far from the first, the pinhole fit is kept (the bundle
    adjustment refines the lens)."""
    seen = np.isfinite(corners[..., 0])
    objs = [obj[seen[f]].astype(np.float32) for f in frames]
    imgs = [corners[f, seen[f]].astype(np.float32).reshape(-1, 1, 2) for f in frames]
    criteria = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 100, 1e-10)
    wh = tuple(int(v) for v in size)
    guess = cv2.initCameraMatrix2D(objs, imgs, wh, 1.0)
    if not (np.isfinite(guess[0, 0]) and 0.1 * wh[0] < guess[0, 0] < 20 * wh[0]):
        guess = np.array([[wh[0], 0, (wh[0] - 1) / 2], [0, wh[0], (wh[1] - 1) / 2], [0, 0, 1]], np.float64)
    first = PINHOLE | cv2.CALIB_FIX_PRINCIPAL_POINT | cv2.CALIB_FIX_ASPECT_RATIO | cv2.CALIB_USE_INTRINSIC_GUESS
    _, K0, _, _, _, _, _, e0 = cv2.calibrateCameraExtended(objs, imgs, wh, guess, np.zeros(5), None, None,
                                                           flags=first, criteria=criteria)
    try:
        _, K, dist, _, _, _, _, errs = cv2.calibrateCameraExtended(
            objs, imgs, wh, K0.copy(), np.zeros(5), None, None, flags=flags | cv2.CALIB_USE_INTRINSIC_GUESS,
            criteria=criteria)
    except cv2.error:  # e.g. the principal point left the image
        return K0, np.zeros(5), np.asarray(e0).ravel()
    ratio = K[0, 0] / K0[0, 0]
    if not (0.8 < ratio < 1.25) or not np.all(np.isfinite(errs)) or np.median(errs) > np.median(e0):
        return K0, np.zeros(5), np.asarray(e0).ravel()
    return K, dist.ravel(), np.asarray(errs).ravel()
