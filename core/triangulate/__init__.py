"""Robust multiview triangulation (paper §3.1): RANSAC over views, per keypoint or per finger, then refinement.

Pipeline for a batch of frames (F, V, P, 2):
1. undistort every detection once; a view is a *candidate* for a group (a keypoint, or the 4 keypoints of a finger)
   when all of the group's detections are finite and have confidence > λ;
2. hypotheses come from view pairs (all pairs for small rigs; for large rigs the pairs among the most confident
   views plus seeded random pairs), each triangulated in closed form from the two rays (midpoint);
3. a view is an inlier of a hypothesis when its (group-mean) reprojection error is below σ; the hypothesis with the
   most inliers wins (ties: lower mean error);
4. the winner's inliers are refined by Gauss–Newton on the summed squared reprojection error, distortion included,
   inliers are re-evaluated once at the refined point and refined again; fewer than `min_inliers` gives NaN.

groups="fingers" with `regate_joints` (the default) keeps good joints: a view is a candidate per joint; every pair
of views (while C(V,2) ≤ max_hypotheses; else as in 2.) gives each joint a midpoint; the finger's consensus (the
hypothesis with the most joint inliers) picks the views, dropping those where the finger is off as a whole; each
joint then takes, among the finger's hypotheses, the one with most of its own inliers within those views (a joint
the consensus pair got wrong is not lost), and every joint is refined and re-gated on its own residual: a bad joint
leaves the finger's other joints in that view. A joint is an inlier of a view when its residual is below σ and its
finger is not off there, or when the finger's mean residual is below σ (the paper's rule, so every view the paper
counts still counts). A finger is off in a view when at least two of the joints that are not gross outliers there
(below 3 σ) are beyond 1.25 σ and their mean residual is at least σ: one joint far off is that joint's outlier, a
shifted or bent finger drops the finger's view as in the paper. Last, where σ cuts true inliers (the spread of the
inliers' residuals, measured over the batch, puts more than ~1 % of them beyond σ), the final refit widens the gate
to 3 spreads (at most 2 σ); `inliers` are still the views within σ of the refitted point (Eq. 7, the filters), and
the views the refit used are `fit_views`. regate_joints=False is the paper's whole-finger gate.
Everything is vectorised over frames, groups, hypotheses and views; only fixed-size chunks are looped over.

Modules: `record` (the `Triangulation` result), `rows` (the records the steps pass between them), `linear`
(DLT), `ransac` (hypotheses from view pairs, scored per group or per joint), `gates` (the per-joint inlier gate of
a finger), `refine` (Gauss–Newton on the reprojection error), `solve` (one chunk of groups: RANSAC, refinement,
re-gating), `widen` (the widened final refit) and `robust` (`triangulate`: checks, grouping, chunking;
`triangulate_round`: with a round's settings).
"""

from core.triangulate.linear import dlt, triangulate_dlt
from core.triangulate.record import Triangulation
from core.triangulate.robust import triangulate, triangulate_round

__all__ = ["Triangulation", "dlt", "triangulate", "triangulate_dlt", "triangulate_round"]
