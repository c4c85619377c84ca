"""`mvboot synth ...`: synthetic multiview captures (Panoptic layout), T0 single-image sets, previews."""

from __future__ import annotations

import argparse
import time

from app.commands.common import COUNT, SEED, THREADS, TqdmProgress, number


def _rate(text: str) -> float:
    v = float(text)
    if not 0.0 <= v <= 1.0:
        raise argparse.ArgumentTypeError(f"{text}: must be a rate within 0..1")
    return v


def _resolution(text: str) -> tuple[int, int]:
    try:
        w, h = (int(x) for x in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r}: expected WIDTHxHEIGHT, e.g. 480x360") from None
    return w, h


def _looks(text: str) -> str:
    """A look spec (core.synth.looks.parse_looks) checked and normalised to NAME[,NAME...]."""
    from core.synth.looks import parse_looks

    try:
        return ",".join(parse_looks(text))
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


_LOOK_HELP = ("appearance preset(s), one drawn per {what}: NAME[,NAME...], 'all', '-NAME' drops one "
              "(e.g. all,-lab-noisy); default 'default' (see docs/synth.md)")


def register(subparsers) -> None:
    from core.synth.rigs import DEFAULT_DISTANCE, DEFAULT_HEIGHT, DEFAULT_WIDTH, RIG_PRESETS

    p = subparsers.add_parser("synth", help="synthetic hand data: captures, single-image sets, previews")
    sub = p.add_subparsers(dest="synth_command", metavar="SUBCOMMAND")

    c = sub.add_parser("capture", help="render a multiview capture in the CMU Panoptic layout (+ gt/, meta.json)")
    c.add_argument("--rig", choices=RIG_PRESETS, default="dome31")
    c.add_argument("--frames", type=number(int, 1, 1_000_000), default=300,
                   help="number of frames at 30 fps (default 300)")
    c.add_argument("--out", required=True, help="output folder")
    c.add_argument("--seed", type=SEED, default=0)
    c.add_argument("--resolution", type=_resolution, default=None, help="WIDTHxHEIGHT (default 480x360)")
    c.add_argument("--width", type=number(int, 16, 16384, unit="px"), default=None)
    c.add_argument("--height", type=number(int, 16, 16384, unit="px"), default=None)
    c.add_argument("--focal", type=float, default=None, help="focal length in pixels (default 900 at 480 px wide, "
                                                             "scaled with the width)")
    c.add_argument("--views", type=number(int, 1, 1000), default=None, help="number of cameras (default: the preset's)")
    c.add_argument("--distance", type=number(float, 0.0, 1e6, lo_open=True, unit="cm"), default=DEFAULT_DISTANCE,
                   help="camera distance from the centre, cm")
    c.add_argument("--distortion", default="mild", help="'none', 'mild' (random small barrel) or k1,k2,p1,p2,k3")
    c.add_argument("--occluders", type=_rate, default=0.0, metavar="RATE",
                   help="fraction of 2-s segments with a held or floating ball/cylinder/box (0..1)")
    c.add_argument("--hands", type=int, choices=(1, 2), default=1, help="1 = right hand; 2 = both hands")
    c.add_argument("--workers", type=THREADS, default=1,
                   help="processes rendering frames (default 1; on a loaded 2-core machine more is slower); "
                        "the output bytes do not depend on it")
    c.add_argument("--look", type=_looks, default="default", metavar="NAME[,NAME...]",
                   help=_LOOK_HELP.format(what="frame"))
    c.add_argument("--force", action="store_true", help="overwrite a different capture in --out")
    c.set_defaults(func=_capture)

    s = sub.add_parser("singles", help="render the T0 'Render' set: labelled crops of random hands")
    s.add_argument("--count", type=number(int, 1, 10_000_000), default=2000)
    s.add_argument("--out", required=True)
    s.add_argument("--seed", type=SEED, default=0)
    s.add_argument("--size", type=number(int, 16, 4096, unit="px"), default=256, help="crop size in pixels (square)")
    s.add_argument("--occluders", type=_rate, default=0.2, metavar="RATE")
    s.add_argument("--look", type=_looks, default="default", metavar="NAME[,NAME...]",
                   help=_LOOK_HELP.format(what="crop"))
    s.add_argument("--force", action="store_true")
    s.set_defaults(func=_singles)

    m = sub.add_parser("mesh-capture", help="a held-out test capture from the second renderer (meshes, its own "
                                            "hand, rig and look; training never sees it)")
    m.add_argument("--out", required=True, help="output folder")
    m.add_argument("--views", type=number(int, 2, 1000), default=12)
    m.add_argument("--frames", type=number(int, 1, 1_000_000), default=30, help="frames at 30 fps (default 30)")
    m.add_argument("--seed", type=SEED, default=0)
    m.add_argument("--resolution", type=_resolution, default=(320, 240), help="WIDTHxHEIGHT (default 320x240)")
    m.add_argument("--force", action="store_true", help="overwrite what --out holds")
    m.set_defaults(func=_mesh_capture)

    v = sub.add_parser("preview", help="sheet of all views of one frame with the ground-truth skeleton")
    v.add_argument("capture", help="capture folder")
    v.add_argument("--frame", type=COUNT, default=0)
    v.add_argument("--out", required=True, help="PNG to write")
    v.add_argument("--tile-width", type=number(int, 16, 4096, unit="px"), default=240)
    v.set_defaults(func=_preview)
    _register_board(sub)
    p.set_defaults(func=lambda args: (p.print_help(), 2)[1])
    _ = (DEFAULT_WIDTH, DEFAULT_HEIGHT)


def _capture(args) -> int:
    from core.synth.capture import write_capture
    from core.synth.rigs import DEFAULT_HEIGHT, DEFAULT_WIDTH

    w, h = args.resolution or (DEFAULT_WIDTH, DEFAULT_HEIGHT)
    w = args.width or w
    h = args.height or h
    t0 = time.perf_counter()
    out = write_capture(args.out, rig=args.rig, frames=args.frames, seed=args.seed, width=w, height=h,
                        focal=args.focal, views=args.views, distortion=args.distortion, occluders=args.occluders,
                        hands=args.hands, distance=args.distance, force=args.force, progress=TqdmProgress(leave=True),
                        workers=args.workers, look=args.look)
    print(f"wrote {out} ({args.frames} frames) in {time.perf_counter() - t0:.1f} s")
    return 0


def _mesh_capture(args) -> int:
    from core.meshrender.capture import write_mesh_capture

    t0 = time.perf_counter()
    w, h = args.resolution
    out = write_mesh_capture(args.out, views=args.views, frames=args.frames, seed=args.seed, width=w, height=h,
                             force=args.force, progress=TqdmProgress(leave=True))
    print(f"wrote {out} ({args.frames} frames × {args.views} views, mesh renderer) in {time.perf_counter() - t0:.1f} s")
    return 0


def _singles(args) -> int:
    from core.synth.capture import write_singles

    t0 = time.perf_counter()
    out = write_singles(args.out, count=args.count, seed=args.seed, size=args.size, occluders=args.occluders,
                        force=args.force, progress=TqdmProgress(leave=True), look=args.look)
    print(f"wrote {out} ({args.count} crops) in {time.perf_counter() - t0:.1f} s")
    return 0


def _preview(args) -> int:
    from core.synth.capture import write_preview

    out = write_preview(args.capture, args.frame, args.out, tile_width=args.tile_width)
    print(f"wrote {out}")
    return 0


def _register_board(sub) -> None:
    from core.synth.rigs import RIG_PRESETS

    b = sub.add_parser("board", help="ChArUco calibration footage through a rig with known cameras (+ the truth)")
    b.add_argument("--rig", choices=RIG_PRESETS, default="dome10")
    b.add_argument("--views", type=int, default=None, help="number of cameras (default: the preset's)")
    b.add_argument("--frames", type=int, default=200, help="frames per camera (default 200)")
    b.add_argument("--out", required=True, help="output folder")
    b.add_argument("--seed", type=int, default=0)
    b.add_argument("--resolution", type=_resolution, default=(640, 480), help="WIDTHxHEIGHT (default 640x480)")
    b.add_argument("--focal", type=float, default=None, help="focal length in pixels (default 900 at 480 px wide)")
    b.add_argument("--distance", type=float, default=110.0, help="camera distance from the centre, cm")
    b.add_argument("--distortion", default="mild", help="'none', 'mild' (random small barrel) or k1,k2,p1,p2,k3")
    b.add_argument("--squares", default="7x5", help="board squares COLUMNSxROWS (default 7x5)")
    b.add_argument("--square-size", type=float, default=4.0, help="cm (default 4)")
    b.add_argument("--marker-size", type=float, default=3.0, help="cm (default 3)")
    b.add_argument("--dictionary", default="DICT_4X4_50")
    b.add_argument("--format", choices=("mp4", "mkv", "avi", "png", "jpg"), default="mp4",
                   help="per-camera videos (mp4: mp4v, mkv: lossless FFV1, avi: MJPG) or image folders")
    b.add_argument("--force", action="store_true", help="overwrite a different output in --out")
    b.set_defaults(func=_board)


def _board(args) -> int:
    from core.calib.charuco import BoardSpec, parse_squares
    from core.synth.board import write_board_capture

    spec = BoardSpec(parse_squares(args.squares), args.square_size, args.marker_size, args.dictionary)
    w, h = args.resolution
    t0 = time.perf_counter()
    out = write_board_capture(args.out, rig=args.rig, frames=args.frames, seed=args.seed, width=w, height=h,
                              views=args.views, focal=args.focal, distance=args.distance,
                              distortion=args.distortion, spec=spec, fmt=args.format, force=args.force,
                              progress=TqdmProgress(leave=True))
    print(f"wrote {out} ({args.frames} frames per camera) in {time.perf_counter() - t0:.1f} s")
    return 0
