"""Linear (DLT) triangulation, confidence-weighted, in a normalised world frame."""

from __future__ import annotations

from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np

from core.camera import Camera, Rig


def _world_normalisation(centers: np.ndarray) -> tuple[np.ndarray, float]:
    """Centre and scale of a rig, so homogeneous DLT systems are well conditioned whatever the world units."""
    c = centers.mean(axis=0)
    s = float(np.sqrt(np.mean(np.sum((centers - c) ** 2, axis=1)))) or 1.0
    return c, s


def dlt(points2d: np.ndarray, projections: np.ndarray, weights: np.ndarray | None = None) -> np.ndarray:
    """Confidence-weighted linear (DLT) triangulation.

    points2d (..., V, 2) ideal (undistorted) pixels; projections (V, 3, 4) or (..., V, 3, 4); weights (..., V),
    zero (or a non-finite point) drops a view. Returns (..., 3); NaN where fewer than two views have weight.
    """
    x = np.asarray(points2d, dtype=np.float64)
    Pm = np.asarray(projections, dtype=np.float64)
    if x.shape[-1] != 2:
        raise ValueError(f"dlt: points2d must end in 2 (x, y), got shape {x.shape}")
    V = x.shape[-2]
    if Pm.shape[-3:] != (V, 3, 4):
        raise ValueError(f"dlt: projections must be (..., {V}, 3, 4) for {V} views, got {Pm.shape}")
    w = np.ones(x.shape[:-1]) if weights is None else np.asarray(weights, dtype=np.float64)
    if w.shape != x.shape[:-1]:
        raise ValueError(f"dlt: weights shape {w.shape} does not match points2d {x.shape[:-1]}")
    finite = np.all(np.isfinite(x), axis=-1) & np.isfinite(w) & (w > 0)
    w = np.where(finite, w, 0.0)
    x = np.where(finite[..., None], x, 0.0)
    # Condition: scale pixels by each camera's focal length and the world by a similarity transform.
    rows_x = x[..., 0:1] * Pm[..., 2, :] - Pm[..., 0, :]  # (..., V, 4)
    rows_y = x[..., 1:2] * Pm[..., 2, :] - Pm[..., 1, :]
    # Pixel rows scale with the focal length: divide it out so views weigh by `weights` alone.
    scale = w / np.maximum(np.linalg.norm(Pm[..., 0, :3], axis=-1), 1e-300)
    A = np.concatenate([rows_x * scale[..., None], rows_y * scale[..., None]], axis=-2)  # (..., 2V, 4)
    M = A.swapaxes(-1, -2) @ A
    _, vecs = np.linalg.eigh(M)
    X = vecs[..., :, 0]
    with np.errstate(divide="ignore", invalid="ignore"):
        out = X[..., :3] / X[..., 3:4]
    enough = np.sum(finite, axis=-1) >= 2
    return np.where(enough[..., None], out, np.nan)


@dataclass(frozen=True)
class NormalisedRig:
    """A rig in a normalised world frame (its camera centres about the origin at unit scale), where the DLT is well
    conditioned: projection matrices `P` (V, 3, 4) for ideal pixels, and the frame's `centre` (3,) and `scale`
    (world = normalised × scale + centre)."""

    P: np.ndarray
    centre: np.ndarray
    scale: float
    centers: np.ndarray  # (V, 3) the cameras' centres in the normalised frame


def normalised_rig(rig: Rig) -> NormalisedRig:
    """`rig` in its normalised world frame."""
    c, s = _world_normalisation(rig.centers)
    T_inv = np.eye(4)
    T_inv[:3, :3] *= s
    T_inv[:3, 3] = c
    return NormalisedRig(rig.P @ T_inv, c, s, (rig.centers - c) / s)


def triangulate_dlt(points2d: np.ndarray, rig: Rig | Iterable[Camera], weights: np.ndarray | None = None) -> np.ndarray:
    """Weighted DLT of distorted pixel detections (..., V, P, 2) with weights (..., V, P) → (..., P, 3)."""
    rig = Rig.of(rig)
    u = rig.undistort_pixels(np.asarray(points2d, dtype=np.float64))
    frame = normalised_rig(rig)
    w = None if weights is None else np.moveaxis(np.asarray(weights, dtype=np.float64), -2, -1)
    Xn = dlt(np.moveaxis(u, -3, -2), frame.P, w)
    return Xn * frame.scale + frame.centre
