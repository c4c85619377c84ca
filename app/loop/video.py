"""Single-view hand keypoints on every frame of a video (`mvboot detect-video`), with the box tracked from frame to
frame (core.tracking.next_box), and the detector lookup the single-view commands share.

The hand box of the first frame is the whole image (or `first_box`); after that it is the training-box rule around the
previous frame's confident keypoints; when too few are confident the previous box is kept, and after `lost` such
frames in a row the box goes back to the first one. Outputs: the video with the hands drawn (core.draw), OpenPose JSON
(one file for every frame, or OpenPose's own per-frame layout in a folder), and frames per second.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from pathlib import Path

import cv2
import numpy as np

from app.loop.detectors import load_detector, resolve_model
from app.models import MEDIAPIPE, open_model
from core.draw import draw_hand
from core.formats.openpose import frame_filename, person_record, write_frame_json, write_sequence_json
from core.tracking import next_box, parse_box
from db.store import Store

FOURCC = {".mp4": "mp4v", ".m4v": "mp4v", ".mov": "mp4v", ".avi": "MJPG", ".mkv": "MJPG"}


def load_any_detector(spec: str, open_store: Callable[[], Store] | None = None):
    """A detector with `detect(images, boxes, hands)`: a pretrained name (mediapipe, mediapipe-lite), a checkpoint
    file, or a model of the store that `open_store()` opens (only called when `spec` is neither)."""
    if spec in MEDIAPIPE or Path(spec).expanduser().is_file():
        return open_model(spec)
    if open_store is None:
        raise ValueError(f"{spec}: neither a pretrained detector (mediapipe, mediapipe-lite) nor a checkpoint file")
    return load_detector(resolve_model(open_store(), spec))


def detect_video(video: str | Path, detector, *, hands=("right",), first_box: str | None = None,
                 out_video: str | Path | None = None, json_file: str | Path | None = None,
                 json_dir: str | Path | None = None, track_conf: float = 0.2, min_track: int = 6, lost: int = 15,
                 draw_conf: float = 0.1, start: int = 0, end: int | None = None) -> dict:
    """Run the tracker-detector over a video; returns {'frames', 'seconds', 'fps', 'detect_fps', 'keypoints'...}."""
    video = Path(video)
    if not video.is_file():
        raise FileNotFoundError(f"{video}: no such video")
    cap = cv2.VideoCapture(str(video))
    if not cap.isOpened():
        raise ValueError(f"{video}: OpenCV cannot open this video")
    fps_in = cap.get(cv2.CAP_PROP_FPS) or 30.0
    n_total = int(cap.get(cv2.CAP_PROP_FRAME_COUNT) or 0)
    W, H = int(cap.get(cv2.CAP_PROP_FRAME_WIDTH)), int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT))
    if start:
        cap.set(cv2.CAP_PROP_POS_FRAMES, start)
    box0 = parse_box(first_box, W, H)
    boxes = {h: box0.copy() for h in hands}
    misses = {h: 0 for h in hands}
    writer = None
    if out_video:
        out_video = Path(out_video)
        out_video.parent.mkdir(parents=True, exist_ok=True)
        cc = FOURCC.get(out_video.suffix.lower())
        if cc is None:
            raise ValueError(f"{out_video}: use .mp4 (mp4v) or .avi (MJPG)")
        writer = cv2.VideoWriter(str(out_video), cv2.VideoWriter_fourcc(*cc), fps_in, (W, H))
        if not writer.isOpened():
            raise ValueError(f"{out_video}: OpenCV cannot write {cc} here")
    if json_dir:
        Path(json_dir).mkdir(parents=True, exist_ok=True)
    frames, people, all_kp, all_cf = [], [], [], []
    t_det = 0.0
    t0 = time.perf_counter()
    n = start
    warnings = []
    try:
        while end is None or n < end:
            ok, bgr = cap.read()
            if not ok:
                if n_total and n < n_total - 1 and (end is None or n < min(end, n_total)):
                    warnings.append(f"{video}: frame {n} of {n_total} could not be decoded; stopped there")
                break
            rgb = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
            t1 = time.perf_counter()
            b = np.stack([boxes[h] for h in hands])
            kp, cf = detector.detect([rgb] * len(hands), b, list(hands))
            t_det += time.perf_counter() - t1
            rec = {}
            for i, h in enumerate(hands):
                rec[h] = (kp[i], cf[i])
                nb = next_box(kp[i], cf[i], boxes[h], conf_threshold=track_conf, min_keypoints=min_track)
                if nb is None:
                    misses[h] += 1
                    if misses[h] >= lost:
                        boxes[h], misses[h] = box0.copy(), 0
                else:
                    boxes[h], misses[h] = nb, 0
            found = {h: rec[h] if (rec[h][1] >= track_conf).sum() >= min_track else None for h in hands}
            person = person_record(right=found.get("right"), left=found.get("left"))
            if json_dir:
                write_frame_json(Path(json_dir) / frame_filename(video.stem, n), [person])
            frames.append(n)
            people.append([person])
            all_kp.append(kp)
            all_cf.append(cf)
            if writer is not None:
                for i, _h in enumerate(hands):
                    draw_hand(rgb, np.where((cf[i] >= draw_conf)[:, None], kp[i], np.nan))
                writer.write(cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
            n += 1
    finally:
        cap.release()
        if writer is not None:
            writer.release()
    secs = time.perf_counter() - t0
    if not frames:
        raise ValueError(f"{video}: no frame could be read" + (f" from frame {start}" if start else ""))
    if json_file:
        Path(json_file).parent.mkdir(parents=True, exist_ok=True)
        write_sequence_json(json_file, frames, people, video=str(video), fps=fps_in, width=W, height=H,
                            hands=list(hands))
    return {"frames": len(frames), "seconds": secs, "fps": len(frames) / secs if secs else None,
            "detect_fps": len(frames) / t_det if t_det else None, "video_fps": fps_in, "size": (W, H),
            "keypoints": np.stack(all_kp), "confidence": np.stack(all_cf), "frame_numbers": np.array(frames),
            "warnings": warnings}
