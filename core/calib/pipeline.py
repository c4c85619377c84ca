"""Board detections -> calibrated rig: checks, per-camera intrinsics, board poses, spanning-tree extrinsics,
bundle adjustment, world frame. Every refusal is a `CalibrationInputError` naming the camera and the problem."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from core.calib import CalibrationInputError
from core.calib.bundle import BundleResult, Observations, RigState, bundle_adjust
from core.calib.charuco import BoardDetections, BoardSpec
from core.calib.extrinsics import board_poses, boards_in_world, chain_cameras, components, pair_graph, spanning_tree
from core.calib.intrinsics import Intrinsics, calibrate_intrinsics
from core.camera import Camera, Rig

WRONG_BOARD_FRACTION = 0.25   # median corners per board view below this share of the board's corners: wrong board


@dataclass
class CalibrationOptions:
    refine_intrinsics: bool = True
    fix_k3: bool = True
    world: str = "camera"              # 'camera': the first camera; 'board': the board at `world_frame`
    world_frame: int | None = None     # source frame index for world='board' (default: the best-seen frame)
    drop_disconnected: bool = False    # calibrate the largest connected group of cameras instead of refusing


@dataclass
class CalibrationResult:
    rig: Rig
    detections: BoardDetections        # of the calibrated cameras
    intrinsics: list[Intrinsics]
    bundle: BundleResult
    observations: Observations
    initial: RigState
    dropped_cameras: dict[str, str] = field(default_factory=dict)
    world: str = "camera"


def check_detections(det: BoardDetections, spec: BoardSpec) -> None:
    """Refuse footage where a camera never saw the board, or the board given does not match the one filmed."""
    counts = det.counts
    foreign = sorted(set().union(*det.foreign_ids)) if det.foreign_ids else []
    with_markers = det.markers >= 4
    if with_markers.any():
        median = float(np.median(counts[with_markers]))
        if median < WRONG_BOARD_FRACTION * spec.n_corners or (foreign and median < 0.5 * spec.n_corners):
            extra = f"; markers {foreign[:5]} are not on that board" if foreign else ""
            raise CalibrationInputError(
                f"few corners found: a median of {median:.0f} of a {spec.squares[0]}x{spec.squares[1]} board's "
                f"{spec.n_corners} corners where markers were seen{extra}; check --squares and --dictionary")
    for v, name in enumerate(det.names):
        if counts[:, v].sum() == 0:
            where = det.sources[v] if det.sources else name
            raise CalibrationInputError(f"camera {name} ({where}): no board found in {len(det.frames)} frames tried")


def _connected_views(det: BoardDetections, graph_weights: np.ndarray, drop: bool) -> tuple[list[int], dict[str, str]]:
    """The cameras to calibrate (the largest connected group) and the ones left out with why; refuses a split rig
    unless `drop`."""
    comps = components(graph_weights)
    if len(comps) == 1:
        return comps[0], {}
    main = comps[0]
    others = [v for c in comps[1:] for v in c]
    names = ", ".join(det.names[v] for v in others)
    if not drop:
        raise CalibrationInputError(
            f"cameras {names} share no board views with the others ({', '.join(det.names[v] for v in main)}); "
            "film the board where they overlap, or calibrate the connected cameras alone with --drop-disconnected")
    return main, {det.names[v]: "not connected to the other cameras through shared board views" for v in others}


def calibrate(det: BoardDetections, spec: BoardSpec, options: CalibrationOptions | None = None) -> CalibrationResult:
    opts = options or CalibrationOptions()
    check_detections(det, spec)
    obj = spec.object_points()
    intr = [calibrate_intrinsics(det.corners[:, v], obj, tuple(det.sizes[v]), det.names[v], opts.fix_k3)
            for v in range(len(det.names))]
    K = np.stack([i.K for i in intr])
    dist = np.stack([i.dist for i in intr])
    Rb, tb, valid, rms = board_poses(det.corners, obj, K, dist)
    graph = pair_graph(Rb, tb, valid)
    keep, dropped = _connected_views(det, graph.weights, opts.drop_disconnected)
    if len(keep) < 2:
        raise CalibrationInputError(f"camera {det.names[keep[0]]}: no other camera saw the board at the same time")
    if dropped:
        det, intr = det.subset(keep), [intr[v] for v in keep]
        K, dist, Rb, tb, valid, rms = K[keep], dist[keep], Rb[:, keep], tb[:, keep], valid[:, keep], rms[:, keep]
        graph = pair_graph(Rb, tb, valid)
    V = len(det.names)
    parent = spanning_tree(graph.weights, 0)
    Rc, tc = chain_cameras(graph, parent, 0)
    Rw, tw, posed = boards_in_world(Rc, tc, Rb, tb, valid, rms, range(V))
    init = RigState(K, dist, Rc, tc, Rw, tw)
    obs = Observations.from_corners(det.corners, posed)
    result = bundle_adjust(init, obs, obj, opts.refine_intrinsics, opts.fix_k3)
    state = result.state
    if opts.world == "board":
        state = board_world(state, det, obs, result.inliers, opts.world_frame)
    rig = Rig([Camera(state.K[v], state.R[v], state.t[v], state.dist[v], int(det.sizes[v][0]),
                      int(det.sizes[v][1]), det.names[v]) for v in range(V)])
    rig.validate()
    return CalibrationResult(rig, det, intr, result, obs, init, dropped, opts.world)


def board_world(state: RigState, det: BoardDetections, obs: Observations, inliers: np.ndarray,
                frame: int | None) -> RigState:
    """The same rig with the world moved to the board's frame at source frame `frame` (default: the frame whose
    board the most cameras saw)."""
    seen = np.zeros((len(det.frames), len(det.names)), bool)
    seen[obs.frame[inliers], obs.cam[inliers]] = True
    cams_per_frame = seen.sum(1)
    if frame is None:
        k = int(np.argmax(cams_per_frame))
    else:
        hits = np.flatnonzero(det.frames == int(frame))
        if not len(hits) or cams_per_frame[hits[0]] == 0:
            posed = det.frames[cams_per_frame > 0][:8].tolist()
            raise CalibrationInputError(f"--world-frame {frame}: the board was not posed in that sampled frame "
                                        f"(frames with a board include {posed})")
        k = int(hits[0])
    out = state.copy()
    Rb, tb = state.Rb[k], state.tb[k]
    out.R = np.einsum("vij,jk->vik", state.R, Rb)
    out.t = state.R @ tb + state.t
    out.Rb = np.einsum("ji,fjk->fik", Rb, state.Rb)
    out.tb = (state.tb - tb) @ Rb
    return out
