"""`mvboot mocap --model M [--capture ID] [--smooth SIGMA] [--bones] [--out DIR] [--play]` and `mvboot play DIR`.

Markerless 3D hand motion capture (paper §7): detect every view of every frame with the chosen detector
(`app.pipeline.detect_capture`: body boxes, else tracked from the previous frame's 3D hand; detections are stored,
so a rerun only triangulates), triangulate robustly per finger (`core.triangulate`), optionally smooth and make bone
lengths constant (`core.mocap`), and write (docs/mocap.md):

    DIR/hdHand3d/handRecon3D_hd{frame:08d}.json   Panoptic-style, per frame
    DIR/tracks.npz                                compact arrays (+ the rig and image paths, for playback)
    DIR/tracks.csv                                one row per frame × hand × joint
    DIR/skeleton.glb                              animated skeleton (trimesh + a glTF animation)
    DIR/summary.json                              counts, timings, jitter before/after
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from app.commands.store import add_db_argument, open_store
from core.skeleton import HANDS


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
    p.add_argument("--no-progress", action="store_true")
    p.set_defaults(func=cmd_mocap)

    p = subparsers.add_parser("play", help="viser playback of a mocap folder (timeline, play/pause, reprojections)")
    p.add_argument("directory", metavar="DIR", help="a `mvboot mocap` output folder (with tracks.npz)")
    p.add_argument("--port", type=int, default=8080)
    p.add_argument("--host", default="127.0.0.1",
                   help="interface to bind (default 127.0.0.1; 0.0.0.0 exposes the playback to the network)")
    p.add_argument("--views", type=int, default=8, help="views with images and reprojections (default 8)")
    p.set_defaults(func=cmd_play)


def _pick_capture(store, capture_id: int | None) -> int:
    caps = [c for c in store.captures() if c.kind in ("panoptic", "synthetic", "videos")]
    if capture_id is not None:
        if not any(c.id == capture_id for c in caps):
            raise ValueError(f"no multiview capture with id {capture_id} (have {[c.id for c in caps]})")
        return int(capture_id)
    if len(caps) != 1:
        raise ValueError(f"{len(caps)} multiview captures in the store: pick one with --capture "
                         f"({', '.join(f'{c.id} {c.name}' for c in caps) or 'none: import one first'})")
    return int(caps[0].id)


def run_mocap(store, model: str | int | None, capture_id: int | None = None, *, hands=("right",),
              smooth: float = 0.0, bones: bool = False, max_gap: int = 5, fill_gaps: bool = False,
              conf_threshold: float = 0.2, sigma: float = 4.0, min_inliers: int = 3, fps: float | None = None,
              out_dir: str | Path | None = None, glb: bool = True, progress=None) -> dict[str, Any]:
    """Detect (as needed), triangulate, post-process and write every output; returns the summary dict."""
    from app import pipeline
    from core.bootstrap import BootstrapParams
    from core.formats.atomic import write_json
    from core.formats.glb import write_skeleton_glb
    from core.formats.panoptic import write_hand_frames
    from core.formats.tracks import save_tracks_csv, save_tracks_npz
    from core.mocap import postprocess
    from core.triangulate import triangulate

    cid = _pick_capture(store, capture_id)
    cap = store.get_capture(cid)
    hands = [h for h in hands]
    bad = set(hands) - set(HANDS)
    if bad or not hands:
        raise ValueError(f"--hands: expected right and/or left, got {','.join(hands)}")
    model_row = pipeline.resolve_model(store, model)
    params = BootstrapParams(conf_threshold=conf_threshold, sigma=sigma, min_inliers=min_inliers)
    rig = store.rig(cid)
    grid = store.image_grid(cid)
    F, V = grid.image_ids.shape
    out = Path(out_dir) if out_dir else Path(cap.root) / "mocap"
    out.mkdir(parents=True, exist_ok=True)
    timing: dict[str, float] = {}
    t0 = time.perf_counter()
    n_detected = 0
    for hand in hands:
        n_detected += pipeline.detect_capture(store, model_row, cid, params, hand=hand, progress=progress)
    timing["detect_s"] = time.perf_counter() - t0
    H = len(hands)
    raw = np.full((F, H, 21, 3), np.nan)
    err = np.full((F, H, 21), np.nan)
    n_in = np.zeros((F, H, 21), np.int16)
    inl = np.zeros((F, H, V, 21), bool)
    score = np.zeros((F, H, 21))
    t1 = time.perf_counter()
    for h, hand in enumerate(hands):
        det = store.get_detections(cid, model_row.id, hand=HANDS.index(hand))
        tri = triangulate(det.keypoints.astype(np.float64), det.confidence.astype(np.float64), rig,
                          conf_threshold=conf_threshold, sigma=sigma, min_inliers=min_inliers, groups="fingers")
        raw[:, h], err[:, h], n_in[:, h] = tri.points3d, tri.reproj_error, tri.n_inliers
        inl[:, h] = tri.inliers
        conf = det.confidence.astype(np.float64)
        with np.errstate(invalid="ignore"):
            score[:, h] = np.where(tri.inliers.any(axis=1), (conf * tri.inliers).sum(axis=1)
                                   / np.maximum(tri.inliers.sum(axis=1), 1), 0.0)
    timing["triangulate_s"] = time.perf_counter() - t1
    t2 = time.perf_counter()
    final, report = postprocess(raw, sigma=smooth, bones=bones, frame_numbers=grid.frame_numbers,
                                max_gap=max_gap, fill_gaps=fill_gaps)
    timing["postprocess_s"] = time.perf_counter() - t2
    fps = float(fps or (cap.meta or {}).get("fps") or 30.0)
    t3 = time.perf_counter()
    write_hand_frames(out / "hdHand3d", grid.frame_numbers, final, score, err, inl)
    root = Path(cap.root)
    rel = np.array([[(str(Path(p).relative_to(root)) if p and Path(p).is_relative_to(root) else (p or ""))
                     for p in row] for row in grid.paths], dtype=str).reshape(F, V)
    save_tracks_npz(out / "tracks.npz", points=final, frames=grid.frame_numbers, hands=hands, raw=raw,
                    reproj_error=err, n_inliers=n_in, unit_m=cap.metres_per_unit, inliers=inl,
                    camera_names=np.array(rig.names), K=rig.K, R=rig.R, t=rig.t, dist=rig.dist,
                    sizes=rig.sizes, image_root=np.array(str(root)), image_paths=rel, fps=np.float64(fps))
    save_tracks_csv(out / "tracks.csv", points=final, frames=grid.frame_numbers, hands=hands, raw=raw,
                    reproj_error=err, n_inliers=n_in)
    if glb and F:
        write_skeleton_glb(out / "skeleton.glb", final, grid.frame_numbers, fps=fps,
                           unit_m=cap.metres_per_unit, hand_names=hands)
    timing["write_s"] = time.perf_counter() - t3
    total = time.perf_counter() - t0
    ok = np.isfinite(final).all(-1)
    summary = {
        "capture": {"id": cid, "name": cap.name}, "model": {"id": model_row.id, "name": model_row.name},
        "frames": int(F), "views": int(V), "hands": hands, "detected_now": int(n_detected),
        "triangulated_keypoints": {hand: int(ok[:, h].sum()) for h, hand in enumerate(hands)},
        "frames_with_hand": {hand: int(ok[:, h].any(-1).sum()) for h, hand in enumerate(hands)},
        "median_reproj_px": float(np.nanmedian(err)) if np.isfinite(err).any() else None,
        "smooth_sigma": smooth, "bones": bones, "postprocess": report, "fps": fps,
        "timing_s": {k: round(v, 3) for k, v in timing.items()}, "total_s": round(total, 3),
        "frames_per_s": round(F / total, 2) if total > 0 else None,
        "triangulate_frames_per_s": round(F / timing["triangulate_s"], 1) if timing["triangulate_s"] > 0 else None,
        "out": str(out),
    }
    write_json(out / "summary.json", summary, indent=1, default=float)
    return summary


def cmd_mocap(args: argparse.Namespace) -> int:
    from app.commands.bootstrap import TqdmProgress
    from app.pipeline import PipelineError

    store = open_store(args)
    prog = TqdmProgress(enabled=not args.no_progress and sys.stderr.isatty())
    try:
        s = run_mocap(store, args.model, args.capture, hands=[h.strip() for h in args.hands.split(",") if h.strip()],
                      smooth=args.smooth, bones=args.bones, max_gap=args.max_gap, fill_gaps=args.fill_gaps,
                      conf_threshold=args.conf_threshold, sigma=args.sigma, min_inliers=args.min_inliers,
                      fps=args.fps, out_dir=args.out, glb=not args.no_glb, progress=prog)
    except PipelineError as exc:  # e.g. --model names nothing: one line, like bad input
        raise ValueError(str(exc)) from None
    finally:
        prog.close()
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

        serve_playback(s["out"], host=args.host, port=args.port)
    return 0


def cmd_play(args: argparse.Namespace) -> int:
    from app.playback import serve_playback

    serve_playback(args.directory, host=args.host, port=args.port, max_views=args.views)
    return 0
