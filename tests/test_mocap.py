"""Motion capture: smoothing and bone lengths (core.mocap), the mocap command's outputs, GLB, playback."""

import json

import numpy as np
import pytest

from core.mocap import enforce_bone_lengths, jitter, median_bone_lengths, smooth_tracks
from core.skeleton import BONES, FINGERS
from tests.conftest import ring_rig

B = np.array(BONES)


def hand_pose(rng) -> np.ndarray:
    """A hand-like 21-joint pose (cm): five chains fanning out from the wrist."""
    X = np.zeros((21, 3))
    for f, chain in enumerate(FINGERS):
        ang = np.deg2rad(-40 + 20 * f)
        d = np.array([np.cos(ang), np.sin(ang), 0.1 * f])
        d /= np.linalg.norm(d)
        prev = np.zeros(3)
        for s, j in enumerate(chain):
            L = [7.0, 4.0, 2.5, 2.0][s] * (0.8 if f == 0 else 1.0)
            d = d + rng.normal(0, 0.08, 3)
            d /= np.linalg.norm(d)
            prev = prev + L * d
            X[j] = prev
    return X


def rigid_track(F: int, seed: int = 0) -> np.ndarray:
    """(F, 21, 3) a hand moving on a smooth curve and turning (rigid: bone lengths constant)."""
    rng = np.random.default_rng(seed)
    X0 = hand_pose(rng)
    t = np.arange(F)
    out = np.empty((F, 21, 3))
    for i in t:
        a = 0.8 * np.sin(2 * np.pi * i / 70)
        R = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])
        c = np.array([25 * np.sin(2 * np.pi * i / 90), 15 * np.cos(2 * np.pi * i / 60),
                      10 * np.sin(2 * np.pi * i / 45)])
        out[i] = X0 @ R.T + c
    return out


def test_smoothing_reduces_jitter_without_lag():
    rng = np.random.default_rng(1)
    X = rigid_track(240)
    Y = X + rng.normal(0, 0.4, X.shape)
    r = smooth_tracks(Y, 2.0)
    assert jitter(r.points) < 0.2 * jitter(Y)
    e_raw = np.linalg.norm(Y - X, axis=-1).mean()
    e_s = np.linalg.norm(r.points - X, axis=-1).mean()
    assert e_s < 0.6 * e_raw
    # no lag: the error has no component along the velocity (a causal or plain blur would trail the motion)
    v = np.gradient(X, axis=0)
    u = v / np.linalg.norm(v, axis=-1, keepdims=True)
    along = np.sum((r.points - X) * u, axis=-1)[5:-5]
    assert abs(along.mean()) < 0.02
    # and the smoothed track follows the peaks: amplitude kept within 1 %
    amp = lambda Z: np.ptp(Z[:, 0, 0])  # noqa: E731
    assert abs(amp(r.points) - amp(X)) < 0.01 * amp(X) + 0.2


def test_smoothing_is_robust_nan_and_gap_aware():
    rng = np.random.default_rng(2)
    X = rigid_track(120)
    Y = X + rng.normal(0, 0.3, X.shape)
    Y[40, 7] += [30.0, -20.0, 10.0]  # a RANSAC failure
    Y[60:63] = np.nan  # short gap
    Y[80:100, 12] = np.nan  # long gap for one joint
    r = smooth_tracks(Y, 2.0, max_gap=5)
    assert r.outlier[40, 7] and r.outlier.sum() <= 3
    assert np.linalg.norm(r.points[40, 7] - X[40, 7]) < 1.0  # replaced by the fit
    assert np.linalg.norm(r.points[39:42, 6] - X[39:42, 6], axis=-1).max() < 1.0  # neighbours not dragged
    assert np.isnan(r.points[60:63]).all() and np.isnan(r.points[80:100, 12]).all()  # missing stays missing
    assert np.isfinite(r.points[:60]).all()
    assert r.segment[79, 12] != r.segment[100, 12]  # the long gap splits the run
    assert r.segment[59, 0] == r.segment[63, 0]  # the short one does not
    filled = smooth_tracks(Y, 2.0, max_gap=5, fill_gaps=True).points
    assert np.isfinite(filled[60:63]).all() and np.isnan(filled[80:100, 12]).all()
    assert np.linalg.norm(filled[61] - X[61], axis=-1).max() < 1.0


def test_sigma_is_in_frame_numbers():
    rng = np.random.default_rng(5)
    X = rigid_track(270)
    Y = (X + rng.normal(0, 0.3, X.shape))[::9]  # every 9th frame (import --frame-step 9)
    n = np.arange(270)[::9]
    assert np.allclose(smooth_tracks(Y, 1.0, frame_numbers=n).points, Y, atol=1e-6)  # σ ≪ step: untouched
    wide = smooth_tracks(Y, 9.0, frame_numbers=n).points  # same time span as σ = 1 sample
    assert np.allclose(wide, smooth_tracks(Y, 1.0).points, atol=1e-9)


def test_bone_lengths_constant_with_minimal_displacement():
    rng = np.random.default_rng(3)
    X = rigid_track(60)
    Y = X + rng.normal(0, 0.3, X.shape)
    Y[10, 20] = np.nan
    L = median_bone_lengths(Y)
    Z = enforce_bone_lengths(Y, L)
    Lz = np.linalg.norm(Z[:, B[:, 1]] - Z[:, B[:, 0]], axis=-1)
    assert np.nanmax(np.abs(Lz - L)) < 1e-6
    assert np.isnan(Z[10, 20]).all() and np.isfinite(Z[10, 19]).all()
    # closer to the truth than the noisy input, and close to the input (minimal displacement)
    true_L = np.linalg.norm(X[0, B[:, 1]] - X[0, B[:, 0]], axis=-1)
    assert np.abs(L - true_L).max() < 0.3
    d = np.nanmean(np.linalg.norm(Z - Y, axis=-1))
    assert d < 0.4
    # a forward-kinematics rescaling (keep directions, walk from the wrist) moves joints more
    fk = Y.copy()
    for p, c in BONES:
        u = Y[:, c] - Y[:, p]
        fk[:, c] = fk[:, p] + u / np.linalg.norm(u, axis=-1, keepdims=True) * L[BONES.index((p, c))]
    assert d < np.nanmean(np.linalg.norm(fk - Y, axis=-1))


# -- the command on a tiny store -----------------------------------------------------------------------------------
@pytest.fixture
def mocap_store(tmp_path):
    from db.store import Store

    F, V = 40, 6
    rig = ring_rig(V, radius=250.0, width=320, height=240, focal=260.0)
    X = rigid_track(F)
    rng = np.random.default_rng(4)
    uv = rig.project(X[:, None].repeat(1, axis=1)[:, 0])  # (F, V, 21, 2)
    kp = uv + rng.normal(0, 0.7, uv.shape)
    kp[5, 2, :5] += 60  # a wrong detection in one view
    root = tmp_path / "cap"
    root.mkdir()
    store = Store(tmp_path / "m.db")
    cap = store.add_capture("cap", root, "panoptic")
    cams = store.set_cameras(cap.id, rig)
    frames = store.add_frames(cap.id, range(F))
    paths, fids, cids = [], [], []
    for n in range(F):
        for v in range(V):
            paths.append(f"hdImgs/{rig[v].name}/{rig[v].name}_{n:08d}.jpg")
            fids.append(frames[n])
            cids.append(cams[v])
    ids = store.add_images(cap.id, paths, frame_ids=fids, camera_ids=cids, widths=[320] * len(paths),
                           heights=[240] * len(paths), statuses=["ok"] * len(paths))
    (tmp_path / "gt.pt").write_bytes(b"")
    model = store.add_model("gt", path=str(tmp_path / "gt.pt"))
    store.bulk_add_detections(model.id, np.array(ids), kp.reshape(-1, 21, 2), np.full((F * V, 21), 0.9))
    yield store, cap, X, rig
    store.close()


def test_mocap_outputs_round_trip(mocap_store, tmp_path):
    import trimesh

    from app.loop.mocap import MocapOptions, run_mocap
    from core.formats.glb import read_glb_animation
    from core.formats.tracks import load_tracks_csv, load_tracks_npz
    from db.panoptic import read_hand_file

    store, cap, X, rig = mocap_store
    out = tmp_path / "out"
    s = run_mocap(store, MocapOptions(model="gt", smooth=2.0, bones=True, out_dir=out))
    assert s["frames"] == 40 and s["detected_now"] == 0 and s["frames_with_hand"]["right"] == 40
    z = load_tracks_npz(out / "tracks.npz")
    P = z["points"][:, 0].astype(np.float64)
    raw = z["raw"][:, 0].astype(np.float64)
    assert np.nanmedian(np.linalg.norm(raw - X, axis=-1)) < 1.0  # cm
    assert np.linalg.norm(P - X, axis=-1).mean() < np.nanmean(np.linalg.norm(raw - X, axis=-1))
    Lb = np.linalg.norm(P[:, B[:, 1]] - P[:, B[:, 0]], axis=-1)
    assert np.ptp(Lb, axis=0).max() < 1e-3  # constant bone lengths
    assert s["postprocess"]["jitter_after"] < 0.5 * s["postprocess"]["jitter_before"]
    # Panoptic hdHand3d per frame, read back by the importer's reader
    files = sorted((out / "hdHand3d").glob("handRecon3D_hd*.json"))
    assert len(files) == 40 and files[7].name == "handRecon3D_hd00000007.json"
    rec = read_hand_file(files[7])
    assert rec[0]["person"] == 0 and rec[0]["hand"] == 0
    assert np.allclose(rec[0]["points"], P[7], atol=1e-3)
    vis = json.loads(files[5].read_text())["people"][0]["right_hand"]["visibility"]
    assert len(vis) == 21 and 2 not in vis[1] and set(vis[0]) <= set(range(6)) and len(vis[0]) >= 5
    # CSV
    Xc, frames, hands = load_tracks_csv(out / "tracks.csv")
    assert hands == ["right"] and list(frames) == list(range(40))
    assert np.allclose(Xc[:, 0], P, atol=1e-3)
    # GLB: loads in trimesh, the animation carries the tracks (metres)
    scene = trimesh.load(out / "skeleton.glb")
    assert len(scene.geometry) == 41
    times, ch = read_glb_animation(out / "skeleton.glb")
    assert len(times) == 40 and np.isclose(times[1], 1 / 30, atol=1e-6)
    assert np.allclose(ch["right_wrist"]["translation"], P[:, 0] * 0.01, atol=1e-6)
    bone = ch["right_bone_wrist_index_mcp"]
    assert np.allclose(bone["scale"][:, 2], Lb[:, 4] * 0.01, atol=1e-6)


def test_glb_hides_missing_joints(tmp_path):
    from core.formats.glb import read_glb_animation, write_skeleton_glb

    X = rigid_track(5)[:, None].repeat(2, axis=1)
    X[2, 1, 8] = np.nan
    write_skeleton_glb(tmp_path / "s.glb", X, np.array([0, 2, 4, 6, 8]), fps=10)
    times, ch = read_glb_animation(tmp_path / "s.glb")
    assert np.allclose(times, [0, 0.2, 0.4, 0.6, 0.8])
    assert (ch["left_index_tip"]["scale"][2] == 0).all() and (ch["left_index_tip"]["scale"][1] == 1).all()
    assert ch["left_bone_index_dip_index_tip"]["scale"][2, 2] == 0


def test_mocap_cli_and_playback(mocap_store, tmp_path, capsys):
    import viser

    from app.cli import main
    from app.playback import Playback

    store, cap, X, rig = mocap_store
    out = tmp_path / "o"
    assert main(["mocap", "--db", str(store.url).replace("sqlite:///", ""), "--model", "gt", "--smooth", "1.5",
                 "--out", str(out), "--no-glb"]) == 0
    text = capsys.readouterr().out
    assert "frames/s" in text and "jitter" in text
    assert not (out / "skeleton.glb").exists() and (out / "tracks.npz").is_file()
    server = viser.ViserServer(host="127.0.0.1", port=int(np.random.default_rng().integers(20000, 40000)),
                               verbose=False)
    try:
        pb = Playback(server, out, max_views=3)
        assert len(pb.frustums) == 6 and len(pb.views) == 3
        pb.set_frame(7)
        assert pb.current == 7 and int(pb.slider.value) == 7
        pts = np.asarray(pb.joint_handles[0].points)
        assert np.allclose(pts, np.load(out / "tracks.npz")["points"][7, 0] * 0.01, atol=1e-4)
        im = pb.reprojection(7, 1, 160)
        assert im.shape == (120, 160, 3) and (im != 40).any()  # missing image: grey with the hand drawn
        pb.toggle()
        import time

        time.sleep(0.3)
        pb.toggle()
        assert pb.current != 7
        pb.close()
    finally:
        server.stop()


def test_playback_binds_loopback_unless_told():
    from app.cli import build_parser

    parser = build_parser()
    assert parser.parse_args(["play", "DIR"]).host == "127.0.0.1"
    assert parser.parse_args(["mocap", "--db", "x.db"]).host == "127.0.0.1"
    assert parser.parse_args(["play", "DIR", "--host", "0.0.0.0"]).host == "0.0.0.0"


def test_mocap_bad_options_are_one_line(mocap_store, tmp_path, capsys):
    from app.cli import main
    from app.loop.common import PipelineError
    from app.loop.mocap import MocapOptions, run_mocap

    store, cap, X, rig = mocap_store
    with pytest.raises(PipelineError, match="--hands: expected right and/or left, got middle"):
        run_mocap(store, MocapOptions(model="gt", hands=("middle",), out_dir=tmp_path / "o"))
    with pytest.raises(PipelineError, match=r"no multiview capture with id 99 \(have \[1\]\)"):
        run_mocap(store, MocapOptions(model="gt", capture_id=99, out_dir=tmp_path / "o"))
    assert not (tmp_path / "o").exists()
    for argv, why in ((["--hands", "middle"], "--hands 'middle': use right, left or right,left"),
                      (["--model", "nope"], "nope: neither a registered model nor a checkpoint file")):
        assert main(["mocap", "--db", str(tmp_path / "m.db"), "--out", str(tmp_path / "o"), *argv]) == 1
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and why in err[0], err
