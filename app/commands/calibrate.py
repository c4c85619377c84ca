"""`mvboot calibrate --board charuco --squares 7x5 --square-size S --marker-size M VIDEO_OR_FOLDER... --out F`:
calibrate a rig from synchronised ChArUco board videos (or image folders), one per camera, named by file stem.

Writes the calibration (Panoptic JSON by default; `--format anipose|opencv`), a report folder (report.json,
report.html, a coverage heat map per camera) and, with `--import CAPTURE`, the report into that capture's meta in
the store. Nothing is written when the input is refused. See docs/calibration.md.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

from app.commands.common import TqdmProgress, add_db_argument, open_store


def register(subparsers) -> None:
    from core.calib.charuco import DEFAULT_DICTIONARY

    p = subparsers.add_parser("calibrate", help="calibrate a rig from ChArUco board videos or image folders")
    p.add_argument("inputs", nargs="+", metavar="VIDEO_OR_FOLDER",
                   help="one video or image folder per camera (its stem names the camera), or one folder of them")
    p.add_argument("--board", choices=("charuco",), default="charuco")
    p.add_argument("--squares", default="7x5", help="squares across x down, COLUMNSxROWS (default 7x5)")
    p.add_argument("--square-size", type=float, required=True,
                   help="side of a square in the world unit of the calibration (e.g. 4.0 for 4 cm: Panoptic "
                        "captures use cm); fixes the metric scale")
    p.add_argument("--marker-size", type=float, required=True, help="side of a marker, same unit")
    p.add_argument("--dictionary", default=DEFAULT_DICTIONARY, help=f"ArUco dictionary (default {DEFAULT_DICTIONARY})")
    p.add_argument("--out", required=True, help="calibration file to write")
    p.add_argument("--format", choices=("panoptic", "anipose", "opencv"), default=None,
                   help="default: by suffix (.toml anipose, .yml/.yaml opencv), else panoptic")
    p.add_argument("--report", default=None, metavar="DIR", help="report folder (default <out>_report next to it)")
    p.add_argument("--max-frames", type=int, default=300, help="frames sampled evenly over the videos (default 300)")
    p.add_argument("--frame-step", type=int, default=1, help="sample no closer than this many frames")
    p.add_argument("--fix-intrinsics", action="store_true",
                   help="keep each camera's calibrateCamera intrinsics in the bundle adjustment")
    p.add_argument("--k3", action="store_true", help="also estimate the third radial coefficient k3 (default 0)")
    p.add_argument("--world", choices=("camera", "board"), default="camera",
                   help="world frame: the first camera (default), or the board at --world-frame (a board lying on "
                        "the floor gives a floor-aligned world, z pointing into the floor)")
    p.add_argument("--world-frame", type=int, default=None, help="source frame of the board for --world board "
                                                                 "(default: the frame most cameras saw it in)")
    p.add_argument("--drop-disconnected", action="store_true",
                   help="calibrate the largest group of connected cameras when some share no board views")
    p.add_argument("--import", dest="capture", default=None, metavar="CAPTURE",
                   help="store the report in this capture's meta (id, name or root) in the --db store")
    p.add_argument("--no-progress", action="store_true")
    add_db_argument(p)
    p.set_defaults(func=cmd_calibrate)


def _check_args(args) -> None:
    if args.max_frames < 4:
        raise ValueError(f"--max-frames {args.max_frames}: need at least 4")
    if args.frame_step < 1:
        raise ValueError(f"--frame-step {args.frame_step}: must be at least 1")
    if args.world_frame is not None and args.world != "board":
        raise ValueError("--world-frame needs --world board")
    out = Path(args.out)
    if out.is_dir():
        raise ValueError(f"--out {out}: is a folder; give a calibration file name")


def cmd_calibrate(args) -> int:
    from core.calib.charuco import BoardSpec, detect_sources, open_sources, parse_squares
    from core.calib.pipeline import CalibrationOptions, calibrate
    from core.calib.report import write_report
    from core.formats.calibration import save_calibration

    _check_args(args)
    spec = BoardSpec(parse_squares(args.squares), args.square_size, args.marker_size, args.dictionary)
    store = open_store(args) if args.capture is not None else None
    capture = _find_capture(store, args.capture) if store is not None else None
    t0 = time.perf_counter()
    sources = open_sources(args.inputs)
    progress = TqdmProgress(not args.no_progress)
    det = detect_sources(sources, spec, args.max_frames, args.frame_step, progress)
    progress.close()
    t_detect = time.perf_counter() - t0
    opts = CalibrationOptions(refine_intrinsics=not args.fix_intrinsics, fix_k3=not args.k3, world=args.world,
                              world_frame=args.world_frame, drop_disconnected=args.drop_disconnected)
    result = calibrate(det, spec, opts)
    out = Path(args.out)
    report_dir = Path(args.report) if args.report else out.with_name(out.stem + "_report")
    rep = write_report(result, report_dir, {"board": spec.to_dict(), "calibration": str(out),
                                            "detect_seconds": round(t_detect, 3)})
    save_calibration(out, result.rig, args.format)
    if capture is not None:
        _store_report(store, capture, rep)
    for name, why in result.dropped_cameras.items():
        print(f"left out {name}: {why}", file=sys.stderr)
    for w in rep["warnings"]:
        print(f"warning: {w}", file=sys.stderr)
    print(f"wrote {out} ({len(result.rig)} cameras, RMS {rep['rms_px']:.3f} px over {rep['observations']} corners, "
          f"{rep['outliers']} outliers) and {report_dir}/ in {time.perf_counter() - t0:.1f} s")
    return 0


def _find_capture(store, key: str):
    cap = store.get_capture(int(key)) if key.isdigit() else store.get_capture(key)
    if cap is None and not key.isdigit():
        cap = store.get_capture(str(Path(key).resolve()))
    if cap is None:
        raise ValueError(f"--import {key}: no such capture in {store.url}")
    return cap


def _store_report(store, capture, rep: dict) -> None:
    """The report in the capture's meta under 'calibration_report' (the capture's cameras are left as they are)."""
    meta = dict(capture.meta or {})
    meta["calibration_report"] = rep
    store.add_capture(capture.name, capture.root, capture.kind, unit=capture.unit, unit_m=capture.unit_m,
                      calibration_file=capture.calibration_file, meta=meta)
