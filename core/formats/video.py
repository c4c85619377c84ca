"""Facts about video files that their containers do not always state."""

from __future__ import annotations

from pathlib import Path

import cv2


def count_frames(path: str | Path) -> int:
    """Frames in a video by grabbing them all (for containers whose header gives no frame count)."""
    cap = cv2.VideoCapture(str(path))
    n = 0
    while cap.grab():
        n += 1
    cap.release()
    return n
