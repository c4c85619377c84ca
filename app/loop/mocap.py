"""Markerless 3D hand motion capture of a whole capture (paper §7): detect every view of every frame with the chosen
detector (`app.loop.detect`: detections are stored, so a rerun only triangulates), triangulate robustly per finger
(`core.triangulate`), optionally smooth and make bone lengths constant (`core.mocap`), and write (docs/mocap.md):

    DIR/hdHand3d/handRecon3D_hd{frame:08d}.json   Panoptic-style, per frame
    DIR/tracks.npz                                compact arrays (+ the rig and image paths, for playback)
    DIR/tracks.csv                                one row per frame × hand × joint
    DIR/skeleton.glb                              animated skeleton (trimesh + a glTF animation)
    DIR/summary.json                              counts, timings, jitter before/after
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from app.loop.common import PipelineError, pick_capture
from app.loop.detect import detect_capture
from app.loop.detectors import resolve_model
from core.formats.atomic import write_json
from core.formats.glb import write_skeleton_glb
from core.formats.panoptic import write_hand_frames
from core.formats.tracks import save_tracks_csv, save_tracks_npz
from core.mocap import postprocess
from core.params import BootstrapParams
from core.progress import Progress
from core.skeleton import HANDS, NUM_KEYPOINTS
from core.triangulate import triangulate
from db.store import Store


@dataclass(frozen=True)
class MocapOptions:
    """What `run_mocap` captures and how (the `mvboot mocap` flags)."""

    model: str | int | None = None  # model id, name or checkpoint; None: the latest
    capture_id: int | None = None  # None: the store's only multiview capture
    hands: tuple[str, ...] = ("right",)
    smooth: float = 0.0  # temporal Gaussian sigma in frames (0: none)
    bones: bool = False  # constant bone lengths
    max_gap: int = 5  # missing frames a smoothed run may span
    fill_gaps: bool = False
    conf_threshold: float = 0.2
    sigma: float = 4.0  # RANSAC inlier threshold in px
    min_inliers: int = 3
    fps: float | None = None  # for the GLB (default: the capture's, else 30)
    out_dir: str | Path | None = None  # default: <capture root>/mocap
    glb: bool = True

    def check(self) -> None:
        bad = set(self.hands) - set(HANDS)
        if bad or not self.hands:
            raise PipelineError(f"--hands: expected right and/or left, got {','.join(self.hands)}")


@dataclass
class _Tracks:
    """Triangulated hands on the frame axis: points (F, H, P, 3), reprojection error and inlier counts (F, H, P),
    inlier views (F, H, V, P), mean inlier confidence (F, H, P)."""

    raw: np.ndarray
    error: np.ndarray
    n_inliers: np.ndarray
    inliers: np.ndarray
    score: np.ndarray


def run_mocap(store: Store, options: MocapOptions, progress: Progress | None = None, backends=None) -> dict[str, Any]:
    """Detect (as needed), triangulate, post-process and write every output; returns the summary (also written).
    `backends(model_row)`: where detection runs (app.cluster's Ray pools); None: in this process."""
    options.check()
    cid = pick_capture(store, options.capture_id)
    cap = store.get_capture(cid)
    model_row = resolve_model(store, options.model)
    grid = store.image_grid(cid)
    out = Path(options.out_dir) if options.out_dir else Path(cap.root) / "mocap"
    out.mkdir(parents=True, exist_ok=True)
    timing: dict[str, float] = {}
    t0 = time.perf_counter()
    params = BootstrapParams(conf_threshold=options.conf_threshold, sigma=options.sigma,
                             min_inliers=options.min_inliers)
    backend = backends(model_row) if backends is not None else None
    n_detected = sum(detect_capture(store, model_row, cid, params, hand=h, progress=progress, backend=backend)
                     for h in options.hands)
    timing["detect_s"] = time.perf_counter() - t0
    t1 = time.perf_counter()
    tracks = _triangulate_hands(store, model_row.id, cid, options)
    timing["triangulate_s"] = time.perf_counter() - t1
    t2 = time.perf_counter()
    final, report = postprocess(tracks.raw, sigma=options.smooth, bones=options.bones,
                                frame_numbers=grid.frame_numbers, max_gap=options.max_gap,
                                fill_gaps=options.fill_gaps)
    timing["postprocess_s"] = time.perf_counter() - t2
    fps = float(options.fps or (cap.meta or {}).get("fps") or 30.0)
    t3 = time.perf_counter()
    _write_outputs(store, cid, grid, out, final, tracks, options, fps)
    timing["write_s"] = time.perf_counter() - t3
    summary = _summary(cap, model_row, grid, final, tracks, options, report, fps, timing,
                       time.perf_counter() - t0, n_detected, out)
    write_json(out / "summary.json", summary, indent=1, default=float)
    return summary


def _triangulate_hands(store: Store, model_id: int, capture_id: int, options: MocapOptions) -> _Tracks:
    rig = store.rig(capture_id)
    F, V = store.image_grid(capture_id).image_ids.shape
    H = len(options.hands)
    t = _Tracks(np.full((F, H, NUM_KEYPOINTS, 3), np.nan), np.full((F, H, NUM_KEYPOINTS), np.nan),
                np.zeros((F, H, NUM_KEYPOINTS), np.int16), np.zeros((F, H, V, NUM_KEYPOINTS), bool),
                np.zeros((F, H, NUM_KEYPOINTS)))
    for h, hand in enumerate(options.hands):
        det = store.get_detections(capture_id, model_id, hand=hand)
        conf = det.confidence.astype(np.float64)
        tri = triangulate(det.keypoints.astype(np.float64), conf, rig, conf_threshold=options.conf_threshold,
                          sigma=options.sigma, min_inliers=options.min_inliers, groups="fingers")
        t.raw[:, h], t.error[:, h], t.n_inliers[:, h], t.inliers[:, h] = (tri.points3d, tri.reproj_error,
                                                                        tri.n_inliers, tri.inliers)
        with np.errstate(invalid="ignore"):
            t.score[:, h] = np.where(tri.inliers.any(axis=1), (conf * tri.inliers).sum(axis=1)
                                     / np.maximum(tri.inliers.sum(axis=1), 1), 0.0)
    return t


def _write_outputs(store: Store, capture_id: int, grid, out: Path, final: np.ndarray, t: _Tracks,
                   options: MocapOptions, fps: float) -> None:
    cap = store.get_capture(capture_id)
    rig = store.rig(capture_id)
    F, V = grid.image_ids.shape
    hands = list(options.hands)
    write_hand_frames(out / "hdHand3d", grid.frame_numbers, final, t.score, t.error, t.inliers)
    root = Path(cap.root)
    rel = np.array([[(str(Path(p).relative_to(root)) if p and Path(p).is_relative_to(root) else (p or ""))
                     for p in row] for row in grid.paths], dtype=str).reshape(F, V)
    save_tracks_npz(out / "tracks.npz", points=final, frames=grid.frame_numbers, hands=hands, raw=t.raw,
                    reproj_error=t.error, n_inliers=t.n_inliers, unit_m=cap.unit_m, inliers=t.inliers,
                    camera_names=np.array(rig.names), K=rig.K, R=rig.R, t=rig.t, dist=rig.dist,
                    sizes=rig.sizes, image_root=np.array(str(root)), image_paths=rel, fps=np.float64(fps))
    save_tracks_csv(out / "tracks.csv", points=final, frames=grid.frame_numbers, hands=hands, raw=t.raw,
                    reproj_error=t.error, n_inliers=t.n_inliers)
    if options.glb and F:
        write_skeleton_glb(out / "skeleton.glb", final, grid.frame_numbers, fps=fps, unit_m=cap.unit_m,
                           hand_names=hands)


def _summary(cap, model_row, grid, final: np.ndarray, t: _Tracks, options: MocapOptions, report: dict, fps: float,
             timing: dict[str, float], total: float, n_detected: int, out: Path) -> dict[str, Any]:
    F, V = grid.image_ids.shape
    hands = list(options.hands)
    ok = np.isfinite(final).all(-1)
    return {
        "capture": {"id": cap.id, "name": cap.name}, "model": {"id": model_row.id, "name": model_row.name},
        "frames": int(F), "views": int(V), "hands": hands, "detected_now": int(n_detected),
        "triangulated_keypoints": {hand: int(ok[:, h].sum()) for h, hand in enumerate(hands)},
        "frames_with_hand": {hand: int(ok[:, h].any(-1).sum()) for h, hand in enumerate(hands)},
        "median_reproj_px": float(np.nanmedian(t.error)) if np.isfinite(t.error).any() else None,
        "smooth_sigma": options.smooth, "bones": options.bones, "postprocess": report, "fps": fps,
        "timing_s": {k: round(v, 3) for k, v in timing.items()}, "total_s": round(total, 3),
        "frames_per_s": round(F / total, 2) if total > 0 else None,
        "triangulate_frames_per_s": round(F / timing["triangulate_s"], 1) if timing["triangulate_s"] > 0 else None,
        "out": str(out),
    }
