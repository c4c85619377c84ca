"""`mvboot mocap --model M [--capture ID] [--smooth SIGMA] [--bones] [--out DIR] [--play]` and `mvboot play DIR`:
markerless 3D hand motion capture (app.loop.mocap, outputs in docs/mocap.md) and its playback (app.playback)."""

from __future__ import annotations

import argparse
import sys

from app.cluster.options import add_ray_arguments, ray_detection
from app.commands.common import TqdmProgress, add_db_argument, loop_errors, open_store, parse_hands
from app.ui.access import access_from_args, add_access_arguments


def register(subparsers) -> None:
    p = subparsers.add_parser("mocap", help="3D hand motion capture: triangulate every frame, smooth, export")
    add_db_argument(p)
    p.add_argument("--model", default=None, help="detector: model id, name or checkpoint path (default: latest)")
    p.add_argument("--capture", type=int, default=None, help="capture id (default: the only multiview capture)")
    p.add_argument("--hands", default="right", help="comma-separated: right,left (default right)")
    p.add_argument("--smooth", type=float, default=0.0, metavar="SIGMA",
                   help="temporal smoothing, Gaussian sigma in frames (0: none; 2 is a good start)")
    p.add_argument("--max-gap", type=int, default=5, help="missing frames a smoothed run may span (default 5)")
    p.add_argument("--fill-gaps", action="store_true", help="fill missing frames inside runs from the smoothed fit")
    p.add_argument("--bones", action="store_true",
                   help="bone-length consistency: per-bone median length, joints re-fitted with minimal motion")
    p.add_argument("--conf-threshold", type=float, default=0.2)
    p.add_argument("--sigma", type=float, default=4.0, help="RANSAC inlier threshold in px (default 4)")
    p.add_argument("--min-inliers", type=int, default=3)
    p.add_argument("--fps", type=float, default=None, help="frame rate for the GLB (default: capture's, else 30)")
    p.add_argument("--out", default=None, metavar="DIR", help="output folder (default: <capture root>/mocap)")
    p.add_argument("--no-glb", action="store_true")
    p.add_argument("--play", action="store_true", help="open the viser playback when done")
    p.add_argument("--port", type=int, default=8080)
    p.add_argument("--host", default="127.0.0.1", help="interface the --play viewer binds (default 127.0.0.1)")
    add_access_arguments(p)  # --token/--tokens/--require-token of the --play viewer
    p.add_argument("--no-progress", action="store_true")
    add_ray_arguments(p)
    p.set_defaults(func=cmd_mocap)

    p = subparsers.add_parser("play", help="viser playback of a mocap folder (timeline, play/pause, reprojections)")
    p.add_argument("directory", metavar="DIR", help="a `mvboot mocap` output folder (with tracks.npz)")
    p.add_argument("--port", type=int, default=8080)
    p.add_argument("--host", default="127.0.0.1",
                   help="interface to bind (default 127.0.0.1; any other address requires an access token)")
    add_access_arguments(p)
    p.add_argument("--views", type=int, default=8, help="views with images and reprojections (default 8)")
    p.set_defaults(func=cmd_play)


def mocap_options(args: argparse.Namespace):
    from app.loop.mocap import MocapOptions  # loads torch: only when the command runs

    return MocapOptions(model=args.model, capture_id=args.capture, hands=parse_hands(args.hands), smooth=args.smooth,
                        bones=args.bones, max_gap=args.max_gap, fill_gaps=args.fill_gaps,
                        conf_threshold=args.conf_threshold, sigma=args.sigma, min_inliers=args.min_inliers,
                        fps=args.fps, out_dir=args.out, glb=not args.no_glb)


def cmd_mocap(args: argparse.Namespace) -> int:
    prog = TqdmProgress(enabled=not args.no_progress and sys.stderr.isatty())
    from app.loop.mocap import run_mocap

    with ray_detection(args) as cluster, open_store(args) as store, loop_errors(prog):
        s = run_mocap(store, mocap_options(args), progress=prog,
                      backends=cluster.for_model if cluster is not None else None)
    pp = s["postprocess"]
    print(f"capture {s['capture']['id']} {s['capture']['name']!r}, model {s['model']['name']!r}: {s['frames']} frames "
          f"× {s['views']} views, detected {s['detected_now']} images now")
    for hand in s["hands"]:
        print(f"  {hand}: {s['frames_with_hand'][hand]} frames with a 3D hand, "
              f"{s['triangulated_keypoints'][hand]} keypoints")
    print(f"  median reprojection error {s['median_reproj_px']} px; jitter {pp['jitter_before']:.4g} -> "
          f"{pp['jitter_after']:.4g} (mean |second difference|, world units)"
          + (f", {pp['outliers']} outlier joints replaced" if "outliers" in pp else ""))
    print(f"  {s['frames_per_s']} frames/s overall ({s['triangulate_frames_per_s']} frames/s triangulation); "
          f"timing {s['timing_s']}")
    print(f"wrote {s['out']}/hdHand3d/, tracks.npz, tracks.csv" + ("" if args.no_glb else ", skeleton.glb")
          + ", summary.json")
    if args.play:
        from app.playback import serve_playback

        serve_playback(s["out"], host=args.host, port=args.port, access=access_from_args(args, args.host))
    return 0


def cmd_play(args: argparse.Namespace) -> int:
    from app.playback import serve_playback

    serve_playback(args.directory, host=args.host, port=args.port, max_views=args.views,
                   access=access_from_args(args, args.host))
    return 0
