"""Annotate on a frame of a multiview capture: every view of the frame labelled from clicks in a few of them.

The shown image is one view of the frame; V / Shift+V go to the next / previous view and keep the frame's clicks. A
joint clicked in two views is triangulated (core.frame_labels) and proposed in every other view, drawn as placed;
a click on a proposal's view refines it, X there drops it (hidden in that view: kept as not visible). Save stores
the labels of every view and the frame_label row (clicks, drops, 3D joints) in one transaction.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from app.ui.reference_hand import ABSENT, PLACED, UNSET
from core.camera import Rig
from core.frame_labels import FrameLabels, frame_labels
from core.skeleton import KEYPOINT_NAMES, NUM_KEYPOINTS


@dataclass
class FrameContext:
    """The frame being labelled: its views' images (V,) in the rig's order (-1 where none), the shown view, the
    clicks (V, 21, 2) and drops (V, 21) so far, and what they give."""

    capture_id: int
    frame_id: int
    frame_number: int | None
    rig: Rig
    image_ids: np.ndarray
    view: int
    clicks: np.ndarray
    dropped: np.ndarray
    labels: FrameLabels | None = None
    history: list = field(default_factory=list)  # (view, joint, click (2,), dropped) before each change

    def relabel(self, sigma: float = 4.0) -> None:
        self.labels = frame_labels(self.rig, self.clicks, self.dropped, sigma=sigma)

    def views_with_images(self) -> list[int]:
        return [int(v) for v in np.flatnonzero(self.image_ids >= 0)]


class FrameAnnotation:
    """The multiview-frame part of AnnotateView; each method runs on its worker under its lock."""

    def _frame_context_for(self, row) -> FrameContext | None:
        """The frame context of image `row`: the current one when it shows the same frame, else a new one; None for
        an image that is not a view of a multiview frame."""
        if row.frame_id is None or row.camera_index is None:
            return None
        ctx = self.frame_ctx
        if ctx is not None and ctx.frame_id == row.frame_id:
            ctx.view = int(row.camera_index)
            return ctx
        rig = self.app.capture(row.capture_id).rig
        if len(rig) < 2:
            return None
        grid = self.app.store.image_grid(row.capture_id)
        f = int(np.flatnonzero(np.asarray(grid.frame_ids) == row.frame_id)[0])
        V = len(rig)
        return FrameContext(row.capture_id, row.frame_id, row.frame_number, rig, np.asarray(grid.image_ids[f]),
                            int(row.camera_index), np.full((V, NUM_KEYPOINTS, 2), np.nan),
                            np.zeros((V, NUM_KEYPOINTS), bool))

    def _view_state(self) -> None:
        """The shown view's joints from the frame context: clicked or proposed (a triangulated joint's projection)
        as placed, a drop as not visible (or absent without a position), the rest unset."""
        ctx = self.frame_ctx
        v = ctx.view
        lab = ctx.labels
        clicked = np.isfinite(ctx.clicks[v]).all(axis=-1)
        has = clicked if lab is None else clicked | (lab.weight[v] > 0)
        pts = ctx.clicks[v] if lab is None else lab.keypoints[v]
        self.points = np.where(has[:, None], pts, np.nan)
        self.visible = ~ctx.dropped[v] & (clicked | (lab is not None and lab.visible[v]))
        self.state = np.where(has, PLACED, np.where(ctx.dropped[v], ABSENT, UNSET)).astype(np.int8)
        self.proposed = has & ~clicked

    def _frame_place(self, k: int, x: float, y: float) -> None:
        ctx = self.frame_ctx
        v = ctx.view
        ctx.history.append((v, k, ctx.clicks[v, k].copy(), bool(ctx.dropped[v, k])))
        ctx.clicks[v, k] = (x, y)
        ctx.dropped[v, k] = False
        ctx.relabel()
        self._view_state()
        self.pointer = self._first_unset()

    def _frame_drop(self, k: int) -> None:
        """X on joint k in the shown view: hidden here (a proposal kept as not visible; a click taken back)."""
        ctx = self.frame_ctx
        v = ctx.view
        ctx.history.append((v, k, ctx.clicks[v, k].copy(), bool(ctx.dropped[v, k])))
        ctx.clicks[v, k] = np.nan
        ctx.dropped[v, k] = True
        ctx.relabel()
        self._view_state()
        self.pointer = self._first_unset()

    def _frame_undo(self) -> None:
        ctx = self.frame_ctx
        if not ctx.history:
            return
        v, k, click, dropped = ctx.history.pop()
        ctx.clicks[v, k], ctx.dropped[v, k] = click, dropped
        ctx.relabel()
        if v != ctx.view:
            self._load(int(ctx.image_ids[v]))  # back to the view the undone click was made in
        self._view_state()
        self.pointer = k

    def next_view(self, step: int = 1) -> None:
        """Keys V / Shift+V: the frame's next / previous view that has an image (its clicks kept)."""
        self._run(self._next_view, int(step))

    def _next_view(self, step: int) -> None:
        with self.lock:
            ctx = self.frame_ctx
            if ctx is None:
                return
            views = ctx.views_with_images()
            at = views.index(ctx.view) if ctx.view in views else 0
            target = views[(at + step) % len(views)]
        self._load(int(ctx.image_ids[target]))

    def _frame_status(self) -> str:
        ctx = self.frame_ctx
        v = ctx.view
        clicked = int(np.isfinite(ctx.clicks[v]).all(axis=-1).sum())
        n3d = int(ctx.labels.triangulated.sum()) if ctx.labels is not None else 0
        res = ctx.labels.residuals[v] if ctx.labels is not None else np.full(NUM_KEYPOINTS, np.nan)
        worst = f" · click residual ≤ {np.nanmax(res):.1f} px" if np.isfinite(res).any() else ""
        views = ctx.views_with_images()
        return (f"Frame {ctx.frame_number} · view {ctx.rig.names[v]} ({views.index(v) + 1} of {len(views)}; "
                f"V / Shift+V) · here {clicked} clicked, {int(self.proposed.sum())} proposed, "
                f"{int(ctx.dropped[v].sum())} dropped · {n3d} of {NUM_KEYPOINTS} joints in 3D{worst}")

    def _frame_save(self) -> int | None:
        ctx = self.frame_ctx
        lab = ctx.labels
        if lab is None or not (lab.weight > 0).any():
            self.note = "Nothing to save: click some joints first."
            return None
        unset = [KEYPOINT_NAMES[k] for k in range(NUM_KEYPOINTS) if not lab.triangulated[k]
                 and not ctx.dropped[:, k].any()]
        if unset:
            self.note = (f"Not saved: {len(unset)} joint(s) are clicked in fewer than two views (next: "
                         f"**{unset[0]}**; click them in another view, or press X where one is hidden).")
            return None
        ids = self.app.store.add_frame_labels(ctx.frame_id, ctx.image_ids, lab, ctx.clicks, ctx.dropped,
                                              hand=self.hand_dd.value, created_by=self.reviewer)
        self.note = f"Saved {len(ids)} labels (every view of frame {ctx.frame_number})."
        return ids[0] if ids else None
