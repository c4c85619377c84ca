"""`mvboot detect-video in.mp4 --model M --out out.mp4 --json out.json [--json-dir DIR] [--box cx,cy,side]`
and the importer subcommand `mvboot import videos --calib FILE cam1.mp4 cam2.mp4 ...` (registered by
app/commands/store.py through `register_import`).

detect-video: single-view hand keypoints on every frame of a video. The hand box of the first frame is the whole
image (or `--box`); after that it is tracked: the training-box rule (2.2 × the larger side of the tight box) around
the previous frame's keypoints with confidence ≥ `--track-conf`; when fewer than `--min-track` keypoints are that
confident, the previous box is kept, and after `--lost` such frames in a row the box goes back to the first one.
Where a box gives a hand with low confidence, MediaPipe's palm detector proposes a box inside it.
Outputs: the video with the hands drawn (core.draw), OpenPose JSON (one file with every frame: `--json`; or
OpenPose's own per-frame layout `<name>_{frame:012d}_keypoints.json` in a folder: `--json-dir`), and frames per
second on stdout.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import cv2
import numpy as np

from app.commands.store import COUNT, FRACTION, POSITIVE_INT, add_db_argument, number, open_store
from core.skeleton import HANDS

FOURCC = {".mp4": "mp4v", ".m4v": "mp4v", ".mov": "mp4v", ".avi": "MJPG", ".mkv": "MJPG"}


def register(subparsers) -> None:
    p = subparsers.add_parser("detect-video", help="detect hand keypoints in every frame of one video")
    p.add_argument("video", metavar="IN", help="input video file (anything OpenCV's FFmpeg backend reads)")
    p.add_argument("--model", required=True,
                   help="checkpoint path, a registered model name/id (with --db), or mediapipe / mediapipe-lite")
    add_db_argument(p)
    p.add_argument("--out", default=None, metavar="OUT", help="annotated video (.mp4: mp4v, .avi: MJPG)")
    p.add_argument("--json", default=None, metavar="FILE", help="OpenPose JSON of every frame in one file")
    p.add_argument("--json-dir", default=None, metavar="DIR",
                   help="OpenPose's own layout: DIR/<name>_{frame:012d}_keypoints.json per frame")
    p.add_argument("--hand", choices=("right", "left", "both"), default="right")
    p.add_argument("--box", default=None, metavar="CX,CY,SIDE", help="first frame's hand box (default: whole image)")
    p.add_argument("--track-conf", type=FRACTION, default=0.2)
    p.add_argument("--min-track", type=number(int, 0, 21), default=6, help="confident keypoints needed to move the box")
    p.add_argument("--lost", type=COUNT, default=15, help="frames without a confident hand before resetting the box")
    p.add_argument("--draw-conf", type=FRACTION, default=0.1, help="keypoints below this confidence are not drawn")
    p.add_argument("--start", type=COUNT, default=0)
    p.add_argument("--end", type=COUNT, default=None, help="stop before this frame")
    p.set_defaults(func=cmd_detect_video)


def register_import(sub) -> None:
    """`mvboot import videos` (added to the `import` group by app/commands/store.py)."""
    q = sub.add_parser("videos", help="synchronized per-camera videos (or image folders) + a calibration file")
    q.add_argument("inputs", nargs="+", metavar="VIDEO_OR_FOLDER",
                   help="one per camera; its file stem (or folder name) is the camera name in the calibration")
    q.add_argument("--calib", required=True, help="Panoptic JSON, anipose TOML or OpenCV JSON/YAML calibration")
    q.add_argument("--out", default=None, metavar="DIR",
                   help="capture folder to write (Panoptic layout; default ./<name>)")
    q.add_argument("--name", default=None, help="capture name (default: the --out folder's name)")
    q.add_argument("--frame-step", type=POSITIVE_INT, default=1)
    q.add_argument("--start", type=COUNT, default=0, help="first frame (after offsets)")
    q.add_argument("--end", type=COUNT, default=None, help="stop before this frame")
    q.add_argument("--offset", action="append", default=[], metavar="CAM=K",
                   help="camera CAM's frame K is frame 0 of the others (repeat)")
    q.add_argument("--quality", type=number(int, 1, 100), default=92, help="JPEG quality")
    q.add_argument("--allow-fps-mismatch", action="store_true")
    q.add_argument("--unit", choices=("cm", "mm", "m"), default=None,
                   help="world unit of the calibration (default: guessed from the camera spacing)")
    q.add_argument("--bodies", default=None, metavar="DIR",
                   help="optional Panoptic coco19 body files body3DScene_{frame:08d}.json (hand boxes from the arm)")
    add_db_argument(q)
    q.set_defaults(func=cmd_import_videos)


# -- detectors ------------------------------------------------------------------------------------------------------
def load_any_detector(spec: str, args: argparse.Namespace | None = None):
    """A detector with `detect(images, boxes, hands)`: a pretrained name (mediapipe, mediapipe-lite), a checkpoint
    file, or a store model (with --db)."""
    from app.models import MEDIAPIPE, open_model

    if spec in MEDIAPIPE or Path(spec).expanduser().is_file():
        return open_model(spec)
    from app import pipeline

    store = open_store(args, create=False) if args is not None else None
    if store is None:
        raise ValueError(f"{spec}: neither a pretrained detector (mediapipe, mediapipe-lite) nor a checkpoint file")
    return pipeline.load_detector(pipeline.resolve_model(store, spec))


# -- tracking -------------------------------------------------------------------------------------------------------
def parse_box(text: str | None, width: int, height: int) -> np.ndarray:
    from core.crop import square_box_of_image

    if not text:
        return square_box_of_image(width, height)
    try:
        b = np.array([float(x) for x in text.split(",")])
    except ValueError:
        b = np.zeros(0)
    if b.shape != (3,) or b[2] <= 0:
        raise ValueError(f"--box {text!r}: expected CX,CY,SIDE in pixels with SIDE > 0")
    return b


def next_box(kp: np.ndarray, conf: np.ndarray, prev: np.ndarray, *, conf_threshold: float = 0.2,
             min_keypoints: int = 6) -> np.ndarray | None:
    """The training-box rule around the confident keypoints (21, 2), or None when too few are confident."""
    from core.crop import training_boxes

    ok = np.isfinite(kp).all(-1) & (conf >= conf_threshold)
    if ok.sum() < min_keypoints:
        return None
    b = training_boxes(kp[None], ok[None])[0]
    if not np.isfinite(b).all():
        return None
    b[2] = max(b[2], 0.25 * prev[2], 24.0)  # a few keypoints bunched together must not collapse the box
    return b


def detect_video(video: str | Path, detector, *, hands=("right",), first_box: str | None = None,
                 out_video: str | Path | None = None, json_file: str | Path | None = None,
                 json_dir: str | Path | None = None, track_conf: float = 0.2, min_track: int = 6, lost: int = 15,
                 draw_conf: float = 0.1, start: int = 0, end: int | None = None) -> dict:
    """Run the tracker-detector over a video; returns {'frames', 'seconds', 'fps', 'detect_fps', 'keypoints'...}."""
    from core.draw import draw_hand
    from core.formats.openpose import frame_filename, person_record, write_frame_json, write_sequence_json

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


def cmd_detect_video(args: argparse.Namespace) -> int:
    if not (args.out or args.json or args.json_dir):
        raise ValueError("nothing to write: give --out, --json and/or --json-dir")
    from app.models import open_palm
    from core.detector.palm_boxes import PalmAssisted

    # The palm detector finds the hand where the tracked (or first) box has lost it (low hand presence).
    det = load_any_detector(args.model, args)
    if getattr(det, "confidence_is_presence", False):
        det = PalmAssisted(det, open_palm(log=lambda m: print(f"warning: {m}", file=sys.stderr)))
    hands = HANDS if args.hand == "both" else (args.hand,)
    r = detect_video(args.video, det, hands=hands, first_box=args.box, out_video=args.out, json_file=args.json,
                     json_dir=args.json_dir, track_conf=args.track_conf, min_track=args.min_track, lost=args.lost,
                     draw_conf=args.draw_conf, start=args.start, end=args.end)
    for w in r["warnings"]:
        print(f"warning: {w}", file=sys.stderr)
    conf = r["confidence"]
    print(f"{args.video}: {r['frames']} frames {r['size'][0]}x{r['size'][1]} in {r['seconds']:.2f} s: "
          f"{r['fps']:.1f} frames/s overall, {r['detect_fps']:.1f} frames/s detection "
          f"(video {r['video_fps']:.2f} fps); mean confidence {conf.mean():.3f}")
    for what, path in (("video", args.out), ("OpenPose JSON", args.json), ("OpenPose JSON folder", args.json_dir)):
        if path:
            print(f"wrote {what} {path}")
    return 0


def _parse_offsets(items: list[str]) -> dict[str, int]:
    out = {}
    for it in items:
        name, sep, k = it.partition("=")
        try:
            if not sep:
                raise ValueError
            out[name] = int(k)
        except ValueError:
            raise ValueError(f"--offset {it!r}: expected CAM=K (an integer frame offset)") from None
    return out


def cmd_import_videos(args: argparse.Namespace) -> int:
    from db.videos import import_videos

    store = open_store(args, create=True)
    report = import_videos(store, args.calib, args.inputs, out_dir=args.out, name=args.name,
                           frame_step=args.frame_step, start=args.start, end=args.end,
                           offsets=_parse_offsets(args.offset), quality=args.quality,
                           allow_fps_mismatch=args.allow_fps_mismatch, unit=args.unit, bodies_dir=args.bodies,
                           warn=lambda m: print(f"warning: {m}", file=sys.stderr))
    print(report.summary())
    return 0
