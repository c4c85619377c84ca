"""Multiview bootstrapping (Algorithm 1 of Simon et al. 2017) as pure steps: arrays in, arrays out.

    parameters of a round: core.params (BootstrapParams, its bounds and flags);
    a. hand boxes from the body or the previous frame's 3D hand, detection in every view: core.detect (with
       core.tracking for boxes from 3D);
    b. robust triangulation per finger: core.triangulate;
    c. filters, each with its outcome and reason: core.filters (body occlusion: core.body; per finger:
       core.fingers.checks);
    d. Eq. 7 scores, the best frame per window of W frames, sorted, the N best as the review queue: core.selection;
    review: the UI (app/ui/) and the store;
    e. labels, the accepted 3D points reprojected into every view where they were triangulated and not occluded:
       core.relabel;
    training: core.training. Shadow mode's measures against ground truth: core.shadow_metrics.

This module composes steps b–d for one capture and hand. The loop over the store (app/loop/) and the UI call these
steps; nothing here touches files or the store.
Shapes: F frames, V views, P = 21 keypoints; world units are the capture's (`unit_m` metres per unit).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from core.body import occlusion_by_body
from core.camera import Rig
from core.filters import FrameFilters, filter_frames
from core.params import BootstrapParams
from core.selection import frame_scores, select_candidates
from core.triangulate import Triangulation, triangulate_round


@dataclass
class RoundResult:
    """Everything steps b–d produce for one capture and one hand."""

    tri: Triangulation
    scores: np.ndarray  # (F,)
    filters: FrameFilters
    occluded: np.ndarray  # (F, V, P)
    queue: np.ndarray  # indices into F, best first


def triangulate_and_rank(keypoints: np.ndarray, confidence: np.ndarray, rig: Rig, frame_numbers: np.ndarray,
                         params: BootstrapParams, unit_m: float, body: np.ndarray | None = None) -> RoundResult:
    """Steps b–d on detections (F, V, 21, 2), (F, V, 21) of one hand (either: the body capsules leave out both
    forearms)."""
    tri = triangulate_round(keypoints, confidence, rig, params)
    occluded = occlusion_by_body(rig, tri.points3d, body, unit_m, params)
    filters = filter_frames(tri, frame_numbers, params, unit_m, occluded)
    scores = frame_scores(tri, confidence)
    queue = select_candidates(scores, filters.passed, frame_numbers, params.window,
                              params.n_best_for(len(frame_numbers)))
    return RoundResult(tri=tri, scores=scores, filters=filters, occluded=occluded, queue=queue)
