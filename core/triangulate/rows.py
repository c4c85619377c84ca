"""The records the triangulation's steps pass between them: the rows of one group layout (`GroupRows`), what every
chunk is solved with (`SolveSettings`) and one layout's solved rows (`LayoutFit`)."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from core.camera import Rig
from core.triangulate.linear import NormalisedRig


@dataclass(frozen=True)
class GroupRows:
    """N rows of one group layout, a row being one frame's group of G keypoints: ideal pixels `u` and distorted
    detections `obs` (N, V, G, 2), unit world rays `dirs` (N, V, G, 3), candidate views `cand` (N, V, G) per joint
    or (N, V) per group, and the views' confidence `view_conf` (N, V), which ranks them for the hypotheses."""

    u: np.ndarray
    obs: np.ndarray
    dirs: np.ndarray
    cand: np.ndarray
    view_conf: np.ndarray

    def __getitem__(self, rows: slice) -> GroupRows:
        return GroupRows(self.u[rows], self.obs[rows], self.dirs[rows], self.cand[rows], self.view_conf[rows])


@dataclass(frozen=True)
class SolveSettings:
    """What every chunk is solved with: the rig and its normalised frame, the inlier gate `sigma` (px), the fewest
    inliers a point needs, the hypothesis budget and the generator of the random view pairs."""

    rig: Rig
    frame: NormalisedRig
    sigma: float
    min_inliers: int
    max_hypotheses: int
    rng: np.random.Generator


@dataclass
class LayoutFit:
    """One group layout solved over the batch: its keypoint indices `idx` (n_groups, G), its `rows` (N = F ×
    n_groups), the points (N, G, 3), σ inliers (N, V, G), reprojections (N, V, G, 2) and the chunk size (rows)."""

    idx: np.ndarray
    rows: GroupRows
    points: np.ndarray
    inliers: np.ndarray
    reproj: np.ndarray
    chunk: int
