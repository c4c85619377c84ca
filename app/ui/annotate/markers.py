"""The Annotate markers above the image: joints, occluded halos and bones, sent as points only."""

from __future__ import annotations

import numpy as np

from app.ui.annotate.geometry import MARKER_SIZE, OUT_OF_VIEW, ROOT, pixel_to_world
from app.ui.reference_hand import PLACED
from core.skeleton import BONES, NUM_KEYPOINTS, bone_colors, keypoint_colors


class MarkerDrawing:
    """The marker nodes of AnnotateView's shown image."""

    def _add_markers(self) -> None:
        """The marker nodes of a new image, each of fixed size: later clicks only update their points (adding
        scene nodes on every click lost more clicks in the browser test)."""
        far = np.full((NUM_KEYPOINTS, 3), OUT_OF_VIEW, np.float32)
        scene = self.client.scene
        self._markers = {
            "occluded": scene.add_point_cloud(f"{ROOT}/occluded", far, np.full((NUM_KEYPOINTS, 3), 255, np.uint8),
                                              point_size=2.0 * MARKER_SIZE, point_shape="circle", precision="float32"),
            "joints": scene.add_point_cloud(f"{ROOT}/joints", far, keypoint_colors(), point_size=MARKER_SIZE,
                                            point_shape="circle", precision="float32"),
            "bones": scene.add_line_segments(f"{ROOT}/bones", np.repeat(far[:len(BONES), None], 2, axis=1),
                                             np.repeat(bone_colors()[:, None], 2, axis=1), thickness=2.0,
                                             thickness_units="screen"),
        }

    def _draw_markers(self) -> None:
        """Placed joints as points just above the image (a white halo behind an occluded one), bones between placed
        joints; everything else is parked out of view. The image itself is not sent again, and markers are not
        clickable, so clicks on them reach the image."""
        H, W = self.image.shape[:2]
        placed = self.state == PLACED
        xyz = pixel_to_world(self.points[:, 0], self.points[:, 1], self.render_wh, (W, H)).astype(np.float32)
        far = np.float32(OUT_OF_VIEW)
        self._markers["joints"].points = np.where(placed[:, None], xyz + (0, 0, -0.6), far)
        self._markers["occluded"].points = np.where((placed & ~self.visible)[:, None], xyz + (0, 0, -0.3), far)
        a, b = np.array(BONES).T
        both = (placed[a] & placed[b])[:, None, None]
        self._markers["bones"].points = np.where(both, np.stack([xyz[a], xyz[b]], 1) + (0, 0, -0.5), far)
