"""Validation of d_{i+1} against d_i on labels a real capture has: accepted frames held out of training, each view's
reference triangulated from the *other* views (so a model's own detection in a view never makes the label it is
scored against), and a share of T0. PCK by view class with a bootstrap interval over the held-out frames, and the
verdict `better` / `worse` / `same`.

Shapes: F held-out frames, V views, P = 21 keypoints; one "example" is one view of a frame (or one T0 image).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from core.camera import Rig
from core.params import BootstrapParams
from core.skeleton import FINGERS, NUM_KEYPOINTS
from core.triangulate import triangulate_round

EASY_ELEVATION_DEG = 45.0  # as core.evaluate: palm or back within 45° of facing the camera
# What the verdict compares. The references are d_i's other views' consensus, which carries d_i's systematic error
# (a few px: 2-3 px median on the easy views of bench/validation_agreement.py), so PCK@0.1 favours d_i over a
# d_{i+1} that moved towards the truth; at 0.2 that error is well inside the tolerance.
METRIC = "pck@0.2"
MIN_EXAMPLES = 20  # a class with fewer examples (views, images) is reported, not judged
MIN_CLUSTERS = 6  # nor one from fewer frames: the bootstrap over frames needs several to mean anything
# A difference is called only where its whole interval lies beyond ±1 point of PCK: smaller ones are no verdict.
# Chosen on the 16 rounds of bench/validation_agreement.py seeds 1-2 (agreement with the truth 12 → 15 of 16) and
# checked on seeds 3-4 (docs/bootstrap.md).
MARGIN = 0.01
# A systematic offset: d_{i+1}'s mean residual vector against the references (each view's median over its joints, in
# hand lengths), |after| - |before|. Labels triangulated from d_i's consensus give no reason to move away from it
# in one image direction; a broken label path (a shift, a crop or half-pixel convention) does, and under PCK@0.2's
# tolerance. Called where the growth's whole interval lies above 1 % of the hand's length: on the 32 rounds of
# bench/validation_agreement.py seeds 1-4 no round without a shift had a lower bound above 0.006.
OFFSET_MARGIN = 0.01
OFFSET_GROUPS = ("easy", "side")  # views of multiview frames; T0 images have another normaliser
BOOTSTRAP = 1000


def holdout(keys: np.ndarray, share: float, seed: int, min_keep: int = 1, min_held: int = 0) -> np.ndarray:
    """(N,) bool: a `share` of the distinct `keys` (N,) (frames, images), at least `min_held` where `min_keep` are
    left, held out, drawn with `seed`; none when that would leave fewer than `min_keep` keys to train on or hold
    out under one."""
    keys = np.asarray(keys)
    uniq = np.unique(keys)
    n = int(round(share * len(uniq))) if share > 0 else 0
    if n:
        n = max(n, min(int(min_held), len(uniq) - min_keep))
    if n < 1 or len(uniq) - n < min_keep:
        return np.zeros(len(keys), bool)
    held = np.random.default_rng(seed).choice(uniq, n, replace=False)
    return np.isin(keys, held)


def leave_one_view_out(keypoints: np.ndarray, confidence: np.ndarray, rig: Rig, params: BootstrapParams) -> np.ndarray:
    """References `(F, V, P, 2)`: each view's joints triangulated (the round's RANSAC) from every *other* view's
    detections `(F, V, P, 2)` / `(F, V, P)`, projected into that view; NaN where they do not triangulate."""
    kp = np.asarray(keypoints, np.float64)
    F, V = kp.shape[:2]
    big_kp = np.repeat(kp, V, axis=0)  # (F*V, V, P, 2): row (f, v) is frame f with view v left out
    big_cf = np.repeat(np.asarray(confidence, np.float64), V, axis=0)
    v_out = np.tile(np.arange(V), F)
    big_cf[np.arange(F * V), v_out] = 0.0
    tri = triangulate_round(big_kp, big_cf, rig, params)
    uv = rig.project(tri.points3d)  # (F*V, V, P, 2)
    return uv[np.arange(F * V), v_out].reshape(F, V, NUM_KEYPOINTS, 2)


def view_geometry(rig: Rig, hands3d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """For 3D hands `(F, P, 3)`: easy views `(F, V)` bool (the palm's normal within 45° of the line to the camera,
    front or back) and the hand length (wrist → middle tip along the bones) in pixels at the hand's depth `(F, V)`,
    the PCK normaliser. NaN-safe: a hand missing the palm's joints is not easy; one missing the chain has NaN."""
    X = np.asarray(hands3d, np.float64)
    n = np.cross(X[:, 5] - X[:, 0], X[:, 17] - X[:, 0])  # (F, 3)
    centre = np.nanmean(np.where(np.isfinite(X), X, np.nan), axis=1)
    to_cam = rig.centers[None] - centre[:, None]  # (F, V, 3)
    with np.errstate(invalid="ignore", divide="ignore"):
        cosang = np.abs(np.einsum("fk,fvk->fv", n, to_cam)) / (np.linalg.norm(n, axis=-1)[:, None]
                                                               * np.linalg.norm(to_cam, axis=-1))
    easy = np.nan_to_num(cosang, nan=0.0) >= np.sin(np.radians(EASY_ELEVATION_DEG))
    chain = [0, *FINGERS[2]]
    length = np.sum(np.linalg.norm(np.diff(X[:, chain], axis=1), axis=-1), axis=1)
    depth = rig.depth(centre[:, None, :])[..., 0]
    f = (rig.K[:, 0, 0] + rig.K[:, 1, 1]) / 2
    with np.errstate(invalid="ignore", divide="ignore"):
        norm = np.where(depth > 0, f[None] * length[:, None] / depth, np.nan)
    return easy, norm


@dataclass(frozen=True)
class HeldOut:
    """Held-out examples (N): predictions of d_i `before` and d_{i+1} `after` `(N, P, 2)`, the reference `(N, P, 2)`
    (NaN: not scored), the PCK normaliser `norm (N,)` px, `group (N,)` ('easy' / 'side' / 't0') and `cluster (N,)`
    (the frame or image an example belongs to: what the bootstrap resamples)."""

    before: np.ndarray
    after: np.ndarray
    reference: np.ndarray
    norm: np.ndarray
    group: np.ndarray
    cluster: np.ndarray

    @staticmethod
    def from_views(before: np.ndarray, after: np.ndarray, reference: np.ndarray, easy: np.ndarray,
                   norm: np.ndarray, frame_keys: np.ndarray) -> HeldOut:
        """The views of multiview frames with anything to score: predictions and references `(F, V, P, 2)`, easy
        and the normaliser `(F, V)`, each frame's cluster key `(F,)`."""
        f, v = np.nonzero(np.isfinite(reference).all(-1).any(-1))
        return HeldOut(np.asarray(before, np.float64)[f, v], np.asarray(after, np.float64)[f, v], reference[f, v],
                       norm[f, v], np.where(easy[f, v], "easy", "side"), np.asarray(frame_keys, np.int64)[f])

    @staticmethod
    def concat(parts: list[HeldOut]) -> HeldOut:
        parts = [p for p in parts if len(p.norm)]
        if not parts:
            z = np.zeros((0, NUM_KEYPOINTS, 2))
            return HeldOut(z, z, z, np.zeros(0), np.zeros(0, "<U4"), np.zeros(0, np.int64))
        return HeldOut(*(np.concatenate([getattr(p, k) for p in parts]) for k in
                         ("before", "after", "reference", "norm", "group", "cluster")))


def _scores(pred: np.ndarray, ref: np.ndarray, norm: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per example: joints scored (N,), joints within 0.1 and 0.2 of the normaliser (N,) each; a missed prediction
    counts as wrong."""
    scored = np.isfinite(ref).all(-1) & np.isfinite(norm)[:, None]
    with np.errstate(invalid="ignore"):
        e = np.linalg.norm(pred - ref, axis=-1) / norm[:, None]
    e = np.where(np.isfinite(e), e, np.inf)
    return scored.sum(1), ((e < 0.1) & scored).sum(1), ((e < 0.2) & scored).sum(1)


def _summary(pred: np.ndarray, ref: np.ndarray, scores: tuple[np.ndarray, np.ndarray, np.ndarray]) -> dict:
    """Counts, PCK@0.1 / @0.2 and median px of one model from its `_scores`."""
    n, h1, h2 = scores
    scored = np.isfinite(ref).all(-1)
    px = np.linalg.norm(pred - ref, axis=-1)[scored]
    tot = int(n.sum())
    return {"examples": int((n > 0).sum()), "keypoints": tot, "pck@0.1": h1.sum() / tot if tot else None,
            "pck@0.2": h2.sum() / tot if tot else None,
            "median_px_error": float(np.nanmedian(px)) if np.isfinite(px).any() else None}


def _resample_counts(rng: np.random.Generator, n_clusters: int, n_boot: int) -> np.ndarray:
    """(B, C): how often each of C clusters is drawn in each of B resamples with replacement."""
    pick = rng.integers(0, n_clusters, (n_boot, n_clusters))
    counts = np.zeros((n_boot, n_clusters))
    np.add.at(counts, (np.arange(n_boot)[:, None], pick), 1.0)
    return counts


def _view_offsets(pred: np.ndarray, ref: np.ndarray, norm: np.ndarray) -> np.ndarray:
    """(N, 2): each example's median residual vector `pred - ref` over its scored joints, in normaliser units;
    NaN where nothing is scored or predicted."""
    with np.errstate(invalid="ignore", divide="ignore"):
        e = (pred - ref) / norm[:, None, None]
    e = np.where(np.isfinite(e).all(-1, keepdims=True), e, np.nan)
    out = np.full((len(e), 2), np.nan)
    ok = np.isfinite(e).all(-1).any(-1)
    out[ok] = np.nanmedian(e[ok], axis=1)
    return out


def offset_growth(data: HeldOut, rng: np.random.Generator, n_boot: int = BOOTSTRAP,
                  min_examples: int = MIN_EXAMPLES, min_clusters: int = MIN_CLUSTERS,
                  margin: float = OFFSET_MARGIN) -> dict:
    """Each model's systematic offset from the references on the multiview views (`OFFSET_GROUPS`): the length of
    the mean of the views' median residual vectors, in hand lengths; the growth |after| - |before| with its 95 %
    bootstrap interval over the frames, and the verdict `worse` where the interval lies wholly above `margin`
    (else `same`; `too few` as compare)."""
    m = np.isin(data.group, OFFSET_GROUPS)
    ob = _view_offsets(data.before[m], data.reference[m], data.norm[m])
    oa = _view_offsets(data.after[m], data.reference[m], data.norm[m])
    ok = np.isfinite(ob).all(1) & np.isfinite(oa).all(1)  # views both models predicted
    ob, oa = ob[ok], oa[ok]
    cl = np.unique(data.cluster[m][ok], return_inverse=True)[1]
    C = int(cl.max()) + 1 if len(cl) else 0
    out = {"examples": int(ok.sum()), "frames": C, "margin": margin}
    if len(ob) < min_examples or C < min_clusters:
        return {**out, "before": None, "after": None, "growth": None, "interval_95": [None, None],
                "verdict": "too few"}
    w = _resample_counts(rng, C, n_boot)[:, cl]  # (B, N): each view's weight in each resample
    size = w.sum(1, keepdims=True)
    grow = np.linalg.norm(w @ oa / size, axis=1) - np.linalg.norm(w @ ob / size, axis=1)
    lo, hi = np.percentile(grow, [2.5, 97.5])
    before, after = float(np.linalg.norm(ob.mean(0))), float(np.linalg.norm(oa.mean(0)))
    return {**out, "before": before, "after": after, "growth": after - before, "interval_95": [float(lo), float(hi)],
            "verdict": "worse" if lo > margin else "same"}


def compare(data: HeldOut, seed: int = 0, n_boot: int = BOOTSTRAP, metric: str = METRIC,
            min_examples: int = MIN_EXAMPLES, min_clusters: int = MIN_CLUSTERS, margin: float = MARGIN) -> dict:
    """d_i against d_{i+1} on held-out examples, by group and in all: PCK@0.1 / @0.2, median px and counts for
    each model; the difference in `metric` with its 95 % bootstrap interval over the clusters; each group's verdict
    (`better` / `worse` where the interval lies wholly above `margin` / below `-margin`, else `same`; `too few` under
    `min_examples` examples or `min_clusters` clusters); the systematic offset (`offset_growth`), and the round's:
    `worse` where any judged group is worse or the offset grew, else `better` where any group is better, else
    `same` (`too few` where none could be judged)."""
    k = 1 if metric == "pck@0.1" else 2
    groups: dict[str, dict] = {}
    rng = np.random.default_rng(seed)
    for g in [*sorted(set(data.group.tolist())), "all"]:
        m = np.ones(len(data.norm), bool) if g == "all" else data.group == g
        sb, sa = (_scores(p[m], data.reference[m], data.norm[m]) for p in (data.before, data.after))
        out = {"before": _summary(data.before[m], data.reference[m], sb),
               "after": _summary(data.after[m], data.reference[m], sa)}
        cl = np.unique(data.cluster[m], return_inverse=True)[1]
        C = cl.max() + 1 if len(cl) else 0
        tot = np.bincount(cl, sb[0], C)
        hb, ha = np.bincount(cl, sb[k], C), np.bincount(cl, sa[k], C)
        if C and tot.sum():
            counts = _resample_counts(rng, C, n_boot)
            denom = counts @ tot
            with np.errstate(invalid="ignore", divide="ignore"):
                diffs = (counts @ ha - counts @ hb) / denom
            diffs = diffs[np.isfinite(diffs)]
            lo, hi = np.percentile(diffs, [2.5, 97.5]) if len(diffs) else (np.nan, np.nan)
            diff = (ha.sum() - hb.sum()) / tot.sum()
        else:
            lo = hi = diff = np.nan
        n_ex = out["before"]["examples"]
        verdict = ("too few" if n_ex < min_examples or C < min_clusters or not np.isfinite(lo)
                   else "worse" if hi < -margin else "better" if lo > margin else "same")
        out.update({"difference": float(diff), "interval_95": [float(lo), float(hi)], "verdict": verdict,
                    "frames_or_images": int(C)})
        groups[g] = out
    offset = offset_growth(data, rng, n_boot, min_examples, min_clusters)
    judged = [v["verdict"] for g, v in groups.items() if g != "all" and v["verdict"] != "too few"]
    verdict = ("worse" if offset["verdict"] == "worse" else "too few" if not judged else "worse" if "worse" in judged
               else "better" if "better" in judged else "same")
    return {"metric": metric, "bootstrap": n_boot, "margin": margin, "groups": groups, "offset": offset,
            "verdict": verdict}
