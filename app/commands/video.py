"""`mvboot detect-video in.mp4 --model M --out out.mp4 --json out.json [--json-dir DIR] [--box cx,cy,side]`
(app.loop.video: the box tracked from frame to frame; where a box gives a hand with low confidence, MediaPipe's
palm detector proposes one inside it) and the importer `mvboot import videos --calib FILE cam1.mp4 cam2.mp4 ...`
(added to the `import` group by app/cli.py through `register_import`).

Outputs: the video with the hands drawn, OpenPose JSON (one file with every frame: `--json`; or OpenPose's own
per-frame layout `<name>_{frame:012d}_keypoints.json` in a folder: `--json-dir`), and frames per second on stdout.
"""

from __future__ import annotations

import argparse
import sys

from app.commands.common import COUNT, FRACTION, POSITIVE_INT, add_db_argument, loop_errors, number, open_store
from core.skeleton import HANDS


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
    """`mvboot import videos` (added to the `import` group by app/cli.py)."""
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


def cmd_detect_video(args: argparse.Namespace) -> int:
    if not (args.out or args.json or args.json_dir):
        raise ValueError("nothing to write: give --out, --json and/or --json-dir")
    from app.loop.video import detect_video, load_any_detector
    from app.models import open_palm
    from core.detector.palm_boxes import PalmAssisted

    # The palm detector finds the hand where the tracked (or first) box has lost it (low hand presence).
    with loop_errors():
        det = load_any_detector(args.model, lambda: open_store(args, create=False))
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
