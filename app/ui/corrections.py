"""Corrections in Verify: the joint a click on the enlarged view places, the reviewer's clicks on the shown frame and
the hand re-triangulated with them (core.correction), drawn in every view; Accept stores it with the verdict."""

from __future__ import annotations

from dataclasses import replace

import numpy as np

from app.ui.frames import FrameData, zoom_affine
from app.ui.tiles import from_tile, worst_first
from core.correction import CorrectedHand, correct_hand
from core.skeleton import KEYPOINT_NAMES, finger_of

NO_JOINT = "(none: a click closes the view)"


class CorrectionEdits:
    """The correction actions of VerifyView (its frame, lock, fingers and widgets); each runs under its lock."""

    def next_joint(self, step: int = 1) -> None:
        """Keys J / Shift+J: pick the next / previous joint to correct (from none: the wrist / the last tip); the
        enlarged view opens on the worst view if none is open."""
        with self.lock:
            if self.frame is None:
                return
            k = (0 if step > 0 else len(KEYPOINT_NAMES) - 1) if self.joint is None else \
                (self.joint + step) % len(KEYPOINT_NAMES)
            self._pick_joint(k)
            if self.zoom_view is None:
                self.zoom_view = self._worst_view()
            self._show_zoom()

    def enlarge_worst(self) -> None:
        """Key Z: enlarge the view where the hand's residual is largest."""
        with self.lock:
            if self.frame is not None:
                self.zoom_view = self._worst_view()
                self._show_zoom()

    def _joint_from_dropdown(self) -> None:
        value = self.joint_dd.value
        k = None if value == NO_JOINT else KEYPOINT_NAMES.index(value)
        if k != self.joint:
            with self.lock:
                self._pick_joint(k)
                self._show_zoom()

    def _pick_joint(self, k: int | None) -> None:
        self.joint = k
        label = NO_JOINT if k is None else KEYPOINT_NAMES[k]
        if self.joint_dd.value != label:
            self.joint_dd.value = label

    def _worst_view(self) -> int | None:
        """The view with a crop whose residual is largest (the grid's first tile)."""
        fr = self.frame
        shown = list(np.isfinite(fr.boxes[:, 0]))
        order = [v for v in worst_first(fr.view_residual, shown) if shown[v]]
        return order[0] if order else None

    def _correction_from_field(self) -> None:
        """A click on the enlarged view ('candidate:view:x:y:time', enlarged-image pixels): the picked joint is
        there in that view."""
        text = self.correction_field.value.strip()
        if not text:
            return
        try:
            cand, view, x, y = text.split(":")[:4]
            cand, view, x, y = int(cand), int(view), float(x), float(y)
        except ValueError:
            return
        with self.lock:
            fr = self.frame
            if fr is None or cand != fr.candidate.id or self.joint is None or not 0 <= view < fr.views:
                return  # a click on a frame no longer shown, or with no joint picked
            if not (np.isfinite(x) and np.isfinite(y)):
                return
            px = from_tile(np.array([[x, y]]), zoom_affine(fr, view))[0]
            self.correct(view, self.joint, px)

    def correct(self, view: int, joint: int, xy) -> None:
        """The reviewer says `joint` is at pixel `xy` in `view`: re-triangulate the clicked joints (core.correction)
        and redraw. A corrected finger is no longer ticked for rejection. (Under the view's lock.)"""
        fr = self.frame
        if fr is None:
            return
        if self.clicks is None:
            self.clicks = np.full((fr.views, len(KEYPOINT_NAMES), 2), np.nan)
        self.clicks[view, joint] = np.asarray(xy, np.float64)
        self.n_clicks += 1
        f = finger_of(joint)
        if f >= 0 and self.fingers[f].value:
            self.fingers[f].value = False
        self._apply_corrections(fr)

    def clear_corrections(self) -> None:
        with self.lock:
            fr = self.frame
            if fr is None or self.clicks is None:
                return
            self.clicks = None
            self.n_clicks += 1
            self._apply_corrections(fr)

    def _apply_corrections(self, fr: FrameData) -> None:
        cap = self.app.capture(fr.candidate.capture_id)
        base = replace(fr, correction=None, proj=cap.rig.project(fr.triangulation.tri.points3d[0]), revision=0)
        if self.clicks is None or not np.isfinite(self.clicks).any():
            shown = base
            self.correction_md.content = ""
        else:
            got = self.app.detections_and_confidence(fr, self.round.model_in_id if self.round else None)
            det, conf = got if got is not None else (None, None)
            hand = correct_hand(cap.rig, fr.triangulation.tri.points3d[0], fr.triangulation.tri.inliers[0], det,
                                conf, self.clicks, sigma=fr.sigma)
            shown = base.corrected(hand, cap.rig, self.n_clicks)
            self.correction_md.content = correction_summary(hand)
        self._show(shown, reclaimed=False)

    def _reset_corrections(self, fr: FrameData | None) -> None:
        self.clicks = None
        self._pick_joint(None)
        if self.correction_md.content:
            self.correction_md.content = ""




def correction_summary(hand: CorrectedHand) -> str:
    """What the corrections did, in one markdown line: joints re-triangulated (with their clicked views and worst
    click residual), and joints that need a click in one more view."""
    n = hand.click_views
    worst = np.max(np.where(np.isfinite(hand.clicks[..., 0]), np.nan_to_num(hand.residuals, nan=0.0), 0.0), axis=0)
    done = [f"{KEYPOINT_NAMES[k]} ({int(n[k])} view{'s' if n[k] > 1 else ''}, {worst[k]:.1f} px)"
            for k in np.flatnonzero(hand.changed)]
    todo = [KEYPOINT_NAMES[k] for k in np.flatnonzero(hand.unresolved)]
    text = ("**Corrected:** " + ", ".join(done)) if done else ""
    if todo:
        text += ("  \n" if text else "") + "**Click in one more view:** " + ", ".join(todo)
    return text + "  \nAccept (Y) stores the corrected hand as the label."
