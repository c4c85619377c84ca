"""Triangulation benchmark: mvboot's robust triangulator against aniposelib and an oracle, in one process.

Scene: V = 5, 10, 31 cameras (1920×1080, f ≈ 1400 px) 2–3 m around the origin, F = 200 frames of 21 points
in a 20 cm cube, 1.5 px noise, 30 % of (view, point) detections replaced by uniform random pixels; true detections
have confidence U(0.3, 1), fake ones U(0, 0.6); λ = 0.2 for every method.

    .venv-bench/bin/python bench/triangulate.py            # with aniposelib (pip install -e '.[bench]')
    .venv/bin/python bench/triangulate.py                  # mvboot and the oracle only

Timing is the best of `--repeats` runs (wall clock). Prints a Markdown table.

The hand tables (`--tables hands`, run first) put the finger modes side by side on sampled hand skeletons, with
lens distortion: independent joint outliers (35 %: half anywhere, half 12–80 px off), finger-correlated errors
(35 % of the fingers in a view shifted by 5–40 px or bent about their base by 10–45°), and strong distortion with
2 px noise, each with 31 and 8 views; every pair of views is also tried where V ≤ --exhaustive-max-views.

    OMP_NUM_THREADS=1 .venv/bin/python bench/triangulate.py --tables hands
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from core.camera import Camera, Rig, intrinsics, look_at  # noqa: E402
from core.triangulate import triangulate, triangulate_dlt  # noqa: E402

W, H, FOCAL = 1920, 1080, 1400.0


def make_rig(V: int, rng: np.random.Generator) -> Rig:
    """V cameras on a sphere band of radius 2–3 m, looking near the origin, with mild lens distortion."""
    cams = []
    golden = np.pi * (3.0 - np.sqrt(5.0))
    for i in range(V):
        el = np.arcsin(np.interp(i, [0, max(V - 1, 1)], [-0.35, 0.85]))
        az = i * golden
        r = rng.uniform(2.0, 3.0)
        eye = r * np.array([np.cos(az) * np.cos(el), np.sin(az) * np.cos(el), np.sin(el)])
        R, t = look_at(eye, rng.normal(size=3) * 0.03)
        f = FOCAL * rng.uniform(0.95, 1.05)
        dist = [rng.uniform(-0.15, 0.0), rng.uniform(0.0, 0.05), 0.0, 0.0, 0.0]
        cams.append(Camera(intrinsics(f, W, H), R, t, dist, W, H, f"{i:02d}"))
    return Rig(cams)


def make_data(rig: Rig, F: int, rng: np.random.Generator):
    V, P = len(rig), 21
    X = rng.uniform(-0.1, 0.1, (F, P, 3))
    x = rig.project(X) + rng.normal(0.0, 1.5, (F, V, P, 2))
    fake = rng.random((F, V, P)) < 0.3
    x[fake] = rng.uniform([0, 0], [W, H], (int(fake.sum()), 2))
    conf = np.where(fake, rng.uniform(0.0, 0.6, (F, V, P)), rng.uniform(0.3, 1.0, (F, V, P)))
    return X, x, conf, fake


def timed(fn, repeats: int):
    best, out = np.inf, None
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = fn()
        best = min(best, time.perf_counter() - t0)
    return out, best


def errors_mm(est: np.ndarray, truth: np.ndarray) -> dict:
    e = np.linalg.norm(est - truth, axis=-1) * 1000.0
    return {"mean": float(np.nanmean(e)), "median": float(np.nanmedian(e)), "bad": float(np.mean(~(e <= 10.0)))}


def aniposelib_fast(rig: Rig, x: np.ndarray, conf: np.ndarray, lam: float):
    from aniposelib.cameras import Camera as ACam
    from aniposelib.cameras import CameraGroup

    group = CameraGroup([ACam(name=c.name, size=(c.width, c.height), matrix=c.K, dist=c.dist, rvec=c.rvec,
                              tvec=c.t) for c in rig])
    F, V, P, _ = x.shape
    pts = np.where((conf > lam)[..., None], x, np.nan).transpose(1, 0, 2, 3).reshape(V, F * P, 2)

    def run():
        return group.triangulate(pts, undistort=True, fast=True, progress=False).reshape(F, P, 3)

    return run


# -- hands: per-finger consensus with per-joint re-gating --------------------------------------------------------------
HAND_CASES = {
    # name: (views, corruption, noise px, strong distortion)
    "independent joint outliers 35 %, 31 views": (31, "joints", 1.5, False),
    "independent joint outliers 35 %, 8 views": (8, "joints", 1.5, False),
    "finger-correlated errors 35 %, 31 views": (31, "fingers", 1.5, False),
    "finger-correlated errors 35 %, 8 views": (8, "fingers", 1.5, False),
    "distortion + 2 px noise + 35 % joint outliers, 31 views": (31, "joints", 2.0, True),
    "distortion + 2 px noise + 35 % joint outliers, 8 views": (8, "joints", 2.0, True),
}
STRONG_DISTORTION = (-0.3, 0.1, 0.002, -0.001, 0.0)


def hand_skeletons(F: int, rng: np.random.Generator, spread_m: float) -> np.ndarray:
    """F random hands (F, 21, 3) in metres: sampled proportions and poses, random orientation, centres within
    ±spread_m of the origin."""
    from core.synth.hand import HandShape, forward_kinematics, sample_pose

    out = np.empty((F, 21, 3))
    for f in range(F):
        shape = HandShape.sample(rng)
        joints = forward_kinematics(shape, sample_pose(rng, shape=shape)).joints / 100.0
        q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
        out[f] = (joints - joints.mean(0)) @ q.T + rng.uniform(-spread_m, spread_m, 3)
    return out


def corrupt_joints(x: np.ndarray, rng: np.random.Generator, share: float) -> np.ndarray:
    """Independent joint outliers in place: each (frame, view, joint) with probability `share`, half anywhere in
    the image, half 12–80 px from the true joint (a joint on the wrong finger). Returns the mask (F, V, 21)."""
    bad = rng.random(x.shape[:-1]) < share
    n = int(bad.sum())
    far = rng.random(n) < 0.5
    ang, r = rng.uniform(0, 2 * np.pi, n), rng.uniform(12.0, 80.0, n)
    near = x[bad] + np.stack([np.cos(ang), np.sin(ang)], -1) * r[:, None]
    x[bad] = np.where(far[:, None], rng.uniform([0, 0], [W, H], (n, 2)), near)
    return bad


def corrupt_fingers(x: np.ndarray, rng: np.random.Generator, share: float) -> np.ndarray:
    """Finger-correlated errors in place: each (frame, view, finger) with probability `share` is wrong as a whole,
    half shifted rigidly by 5–40 px, half bent about its base joint by 10–45° (the base stays right).
    Returns the mask (F, V, 21) of the joints that moved."""
    from core.skeleton import FINGERS

    F, V = x.shape[:2]
    bad = np.zeros(x.shape[:-1], bool)
    fingers = np.array(FINGERS)  # (5, 4)
    hit = rng.random((F, V, 5)) < share
    shift = rng.random((F, V, 5)) < 0.5
    ang = rng.uniform(0, 2 * np.pi, (F, V, 5))
    off = np.stack([np.cos(ang), np.sin(ang)], -1) * rng.uniform(5.0, 40.0, (F, V, 5, 1))
    bend = np.radians(rng.uniform(10.0, 45.0, (F, V, 5)) * rng.choice([-1.0, 1.0], (F, V, 5)))
    c, s = np.cos(bend), np.sin(bend)
    pts = x[:, :, fingers]  # (F, V, 5, 4, 2)
    rel = pts - pts[:, :, :, :1]
    bent = pts[:, :, :, :1] + np.stack([c[..., None] * rel[..., 0] - s[..., None] * rel[..., 1],
                                        s[..., None] * rel[..., 0] + c[..., None] * rel[..., 1]], -1)
    moved = np.where(shift[..., None, None], pts + off[:, :, :, None], bent)
    x[:, :, fingers] = np.where(hit[..., None, None], moved, pts)
    moved_joint = hit[..., None] & (shift[..., None] | (np.arange(4) > 0))
    bad[:, :, fingers] = moved_joint
    return bad


def hand_case(V: int, corruption: str, noise: float, strong: bool, F: int, seed: int):
    """(rig, truth (F, 21, 3), detections (F, V, 21, 2), confidences, corrupted mask) of one benchmark case."""
    rng = np.random.default_rng(seed)
    rig = make_rig(V, rng)
    if strong:
        rig = Rig([Camera(c.K, c.R, c.t, STRONG_DISTORTION, c.width, c.height, c.name) for c in rig])
    X = hand_skeletons(F, rng, 0.4 if strong else 0.1)  # off-centre hands where distortion is strong
    clean = rig.project(X)
    x = clean + rng.normal(0.0, noise, clean.shape)
    x_right = x.copy()
    bad = (corrupt_joints if corruption == "joints" else corrupt_fingers)(x, rng, 0.35)
    conf = np.where(bad, rng.uniform(0.0, 0.6, bad.shape), rng.uniform(0.3, 1.0, bad.shape))
    if corruption == "fingers":  # a detector is as sure of a finger it put in the wrong place
        conf = rng.uniform(0.3, 1.0, bad.shape)
    outside = ~np.all((clean >= 0) & (clean <= [W - 1, H - 1]), axis=-1)
    x[outside] = np.nan
    bad &= ~(np.linalg.norm(x - x_right, axis=-1) <= 4.0)  # an error that moved a joint within σ: noise-sized
    return rig, X, x, conf, bad


def hand_metrics(tri, oracle, points, X, bad, cand) -> dict:
    """Untriangulated share where points mode triangulates, median error ratio vs the true-inlier fit (on joints
    both triangulate), true-inlier recall of the σ inliers and of the refit's views, the share of the inliers that
    an error moved more than σ."""
    valid, ov, pv = tri.valid, oracle.valid, points.valid
    err = np.linalg.norm(tri.points3d - X, axis=-1)
    oerr = np.linalg.norm(oracle.points3d - X, axis=-1)
    both = valid & ov
    true_inl = cand & ~bad
    fit = tri.inliers if tri.fit_views is None else tri.fit_views
    return {"untri": float(np.mean(~valid[pv])), "ratio": float(np.median(err[both]) / np.median(oerr[both])),
            "median_mm": float(np.median(err[both]) * 1000), "recall": float(np.mean(tri.inliers[true_inl])),
            "fit_recall": float(np.mean(fit[true_inl])), "false": float(np.mean(bad[tri.inliers]))}


def hand_tables(F: int, seed: int, exhaustive_max_views: int) -> None:
    print("\n## Hands: per-finger consensus, then per-joint re-gating\n")
    print(f"F = {F} hands per case (sampled skeletons, core.synth.hand), λ = 0.2, σ = 4 px, ≥ 3 inliers; true "
          "inliers: detections no error moved more than σ; the oracle is the same refinement on them alone\n")
    for i, (name, (V, corruption, noise, strong)) in enumerate(HAND_CASES.items()):
        rig, X, x, conf, bad = hand_case(V, corruption, noise, strong, F, seed + i)
        cand = np.all(np.isfinite(x), axis=-1) & (conf > 0.2)
        oracle = triangulate(np.where(bad[..., None], np.nan, x), np.ones(bad.shape), rig, groups="points",
                             sigma=1e6)
        t0 = time.process_time()  # CPU time: steady on a shared machine (run with OMP_NUM_THREADS=1)
        points = triangulate(x, conf, rig, groups="points")
        t_points = time.process_time() - t0
        runs = [("points", points, t_points)]
        methods = [("fingers, whole-finger gate (before)", dict(regate_joints=False)),
                   ("fingers, per-joint re-gating (default)", {})]
        if V <= exhaustive_max_views:
            methods.append(("fingers, per-joint re-gating, every pair", dict(max_hypotheses=4 * V * (V - 1) // 2)))
        for label, kw in methods:
            t0 = time.process_time()
            tri = triangulate(x, conf, rig, groups="fingers", **kw)
            runs.append((label, tri, time.process_time() - t0))
        print(f"### {name}\n")
        print("| method | untriangulated where points triangulates | median error / true-inlier fit | median mm | "
              "true-inlier recall (σ inliers / refit views) | inliers an error moved > σ | refit gate px | "
              "CPU ms/hand |")
        print("|--|--|--|--|--|--|--|--|")
        for label, tri, t in runs:
            m = hand_metrics(tri, oracle, points, X, bad, cand)
            gate = "" if tri.fit_gate is None else f"{tri.fit_gate:.2f}"
            print(f"| {label} | {m['untri'] * 100:.2f} % | {m['ratio']:.3f} | {m['median_mm']:.2f} | "
                  f"{m['recall'] * 100:.1f} / {m['fit_recall'] * 100:.1f} % | {m['false'] * 100:.2f} % | {gate} | "
                  f"{t / F * 1000:.2f} |")
        print()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--views", type=int, nargs="+", default=[5, 10, 31])
    ap.add_argument("--frames", type=int, default=200)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--tables", choices=["all", "speed", "hands"], default="all",
                    help="speed: points in a cube against aniposelib; hands: the finger cases (default: both)")
    ap.add_argument("--hand-frames", type=int, default=200, help="hands per finger case")
    ap.add_argument("--exhaustive-max-views", type=int, default=10,
                    help="also run every-pair hypotheses for the finger cases with at most this many views")
    args = ap.parse_args()
    if args.tables != "speed":
        hand_tables(args.hand_frames, args.seed, args.exhaustive_max_views)
    if args.tables == "hands":
        return
    try:
        import aniposelib  # noqa: F401
        have_anipose = True
    except ImportError:
        have_anipose = False
        print("aniposelib not installed: install the bench extra (pip install -e '.[bench]') to compare.\n")
    print(f"machine: {os.cpu_count()} cores; F = {args.frames} frames × 21 points; best of {args.repeats} runs\n")
    print("| V | method | ms/frame | mean mm | median mm | >1 cm or NaN | speed vs aniposelib fast |")
    print("|--|--|--|--|--|--|--|")
    for V in args.views:
        rng = np.random.default_rng(args.seed + V)
        rig = make_rig(V, rng)
        X, x, conf, fake = make_data(rig, args.frames, rng)
        rows = []
        oracle, t_or = timed(lambda: triangulate_dlt(x, rig, weights=(~fake).astype(float)), args.repeats)  # noqa: B023
        rows.append(("oracle DLT (true inliers)", t_or, errors_mm(oracle, X)))
        ours, t_ours = timed(lambda: triangulate(x, conf, rig, groups="points").points3d, args.repeats)  # noqa: B023
        rows.append(("mvboot triangulate (points)", t_ours, errors_mm(ours, X)))
        t_ap = None
        if have_anipose:
            run = aniposelib_fast(rig, x[:2], conf[:2], 0.2)
            run()  # warm up (numba compilation)
            run = aniposelib_fast(rig, x, conf, 0.2)
            ap_out, t_ap = timed(run, args.repeats)
            rows.append(("aniposelib triangulate(fast=True)", t_ap, errors_mm(ap_out, X)))
        for name, t, e in rows:
            ratio = f"{t_ap / t:.1f}×" if t_ap and name.startswith("mvboot") else ""
            print(f"| {V} | {name} | {t / args.frames * 1000:.2f} | {e['mean']:.2f} | {e['median']:.2f} | "
                  f"{e['bad'] * 100:.2f} % | {ratio} |")
        med_ratio = rows[1][2]["median"] / rows[0][2]["median"]
        print(f"|   | mvboot median / oracle median = {med_ratio:.3f} | | | | | |")


if __name__ == "__main__":
    main()
