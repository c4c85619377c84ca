"""The Annotate label edits (place, occluded, absent, undo, pick), run on the view's worker."""

from __future__ import annotations

import numpy as np

from app.ui.reference_hand import ABSENT, PLACED, UNSET


class JointEdits:
    """The label-state changes of AnnotateView; each runs on its worker under its lock."""

    def _pick(self, k: int) -> None:
        with self.lock:
            self.pointer = int(k)
            self.note = ""

    def _place(self, image_id, x: float, y: float, joint: int | None) -> None:
        with self.lock:
            if self.image is None or image_id != self.image_id:
                return  # a click on an image no longer shown
            k = self.pointer if joint is None else int(joint)
            H, W = self.image.shape[:2]
            if k is None or not (-0.5 <= x <= W - 0.5 and -0.5 <= y <= H - 0.5):
                return  # every joint decided (pick one to move it), or off the image
            if self.frame_ctx is not None:
                self.note = ""
                self._frame_place(k, x, y)
                return
            self._remember(k)
            self.note = ""
            self.points[k] = (x, y)
            self.visible[k] = not self.occluded_next
            self.state[k] = PLACED
            self.occluded_next = False
            self.pointer = self._first_unset()

    def _occluded(self) -> None:
        with self.lock:
            self.occluded_next = not self.occluded_next if self.image is not None else False

    def _absent(self) -> None:
        """The pointer's joint is not visible and its position unknown: stored without a position, weight 0."""
        with self.lock:
            k = self.pointer
            if self.image is None or k is None:
                return
            if self.frame_ctx is not None:
                self.note = ""
                self._frame_drop(k)
                return
            self._remember(k)
            self.note = ""
            self.points[k] = np.nan
            self.visible[k] = False
            self.state[k] = ABSENT
            self.occluded_next = False
            self.pointer = self._first_unset()

    def _undo(self) -> None:
        with self.lock:
            if self.frame_ctx is not None:
                self.note = ""
                self._frame_undo()
                return
            if not self.history:
                return
            k, p, vis, st = self.history.pop()
            self.note = ""
            self.points[k], self.visible[k], self.state[k] = p, vis, st
            self.pointer = k

    def _remember(self, k: int) -> None:
        self.history.append((k, self.points[k].copy(), bool(self.visible[k]), int(self.state[k])))

    def _first_unset(self) -> int | None:
        unset = np.flatnonzero(self.state == UNSET)
        return int(unset[0]) if len(unset) else None
