"""The per-joint inlier gate of a finger: which views count for each joint, and when a finger is off in a view as a
whole rather than one of its joints."""

from __future__ import annotations

import numpy as np

from core.reprojection import pixel_distance

_GROSS_GATES = 3.0  # a joint this many gates off in a view is its own outlier, not evidence against its finger
_OFF_GATES = 1.25  # a finger is off in a view when two of its joints are this many gates off (and its mean is)


def finger_gate(err: np.ndarray, gate: float) -> np.ndarray:
    """Joint inliers (..., V, G) from residuals err (..., V, G) (inf where a joint has no candidate or no point).

    A joint is an inlier of a view when its own residual is below `gate` and the finger is not off as a whole
    there (`finger_disagrees`), or when the finger's mean residual over all its joints is below the gate (the
    paper's per-finger rule: every view it counts still counts, noisy joints of a good finger included).
    """
    own = ~finger_disagrees(err, gate)[..., None] & (err < gate)
    return own | (err.mean(axis=-1) < gate)[..., None]


def finger_disagrees(err: np.ndarray, gate: float) -> np.ndarray:
    """(..., V) views where the finger is off as a whole: the joints that are not gross outliers there (below
    `_GROSS_GATES` gates) have a mean residual of at least `gate`, and at least two of them are beyond
    `_OFF_GATES` gates (one joint off is that joint's error, or its estimate's; two just beyond the gate are
    often noise where the gate is tight). A view whose joints are all gross outliers (or missing) says nothing
    against the finger."""
    near = err < _GROSS_GATES * gate
    n_near = near.sum(axis=-1)
    mean_near = np.sum(np.where(near, err, 0.0), axis=-1) / np.maximum(n_near, 1)
    n_off = np.sum(near & (err >= _OFF_GATES * gate), axis=-1)
    return (n_off >= 2) & (mean_near >= gate)


def joint_residuals(uv: np.ndarray, obs: np.ndarray, cand: np.ndarray) -> np.ndarray:
    """Reprojection errors (N, V, G) of reprojections uv against detections obs (N, V, G, 2); inf off candidates."""
    e = pixel_distance(uv, obs)
    return np.where(cand & np.isfinite(e), e, np.inf)
