"""Detector evaluation (paper §6): PCK curves, PCK per joint type, pixel errors, outliers by view angle.

PCK (eq. 9): the fraction of keypoints whose prediction lies within σ·n of the truth, where n is a per-example
normalising length. The paper uses n = 0.7 × head size ("about an outstretched hand"); on synthetic data we use
the label `hand_size_px` (wrist → middle-fingertip length of the straightened hand, projected at the hand's
depth; docs/conventions.md), which measures the same thing without a head. Distances are strict: d < σ·n.

Views (Fig. 9): examples are binned by the camera's azimuth and elevation in the hand frame; "easy" views are
palm- or back-facing (|elevation| >= 45°), "hard" ones the side and fingertip views.

Everything here is numpy in, JSON-able dicts out; `plot_summary` writes a PNG with matplotlib's Agg backend.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from core.formats.jsonable import jsonable as _jsonable
from core.samples import iter_eval_batches
from core.skeleton import JOINT_TYPE_OF, JOINT_TYPES

SIGMAS = np.round(np.linspace(0.0, 0.5, 51), 4)
EASY_ELEVATION_DEG = 45.0
AZIMUTH_EDGES = np.arange(-180, 181, 30)
ELEVATION_EDGES = np.arange(-90, 91, 30)


def keypoint_mask(gt: np.ndarray, weights: np.ndarray | None = None) -> np.ndarray:
    """(N, P) bool: keypoints with a finite ground truth (and weight > 0)."""
    m = np.all(np.isfinite(np.asarray(gt, dtype=np.float64)), axis=-1)
    if weights is not None:
        m &= np.asarray(weights) > 0
    return m


def pixel_errors(pred: np.ndarray, gt: np.ndarray) -> np.ndarray:
    """(N, P) Euclidean pixel distances (NaN where either is missing)."""
    return np.linalg.norm(np.asarray(pred, np.float64) - np.asarray(gt, np.float64), axis=-1)


def normalized_errors(pred: np.ndarray, gt: np.ndarray, norm: np.ndarray) -> np.ndarray:
    """(N, P) pixel distances divided by each example's normalising length `norm (N,)`."""
    return pixel_errors(pred, gt) / np.asarray(norm, np.float64)[:, None]


def _correct(err_n: np.ndarray, sigma: float) -> np.ndarray:
    # A missing prediction (NaN) counts as wrong.
    return np.where(np.isfinite(err_n), err_n < sigma, False)


def pck(err_n: np.ndarray, sigma: float, mask: np.ndarray | None = None) -> float:
    """PCK_σ over all keypoints in `mask` of normalised errors `(N, P)`; NaN if there are none."""
    m = np.ones(err_n.shape, bool) if mask is None else np.asarray(mask, bool)
    n = int(m.sum())
    return float(_correct(err_n, sigma)[m].sum() / n) if n else float("nan")


def pck_curve(err_n: np.ndarray, sigmas=SIGMAS, mask: np.ndarray | None = None) -> np.ndarray:
    return np.array([pck(err_n, s, mask) for s in sigmas])


def pck_per_keypoint(err_n: np.ndarray, sigma: float, mask: np.ndarray | None = None) -> np.ndarray:
    """(P,) PCK_σ of each keypoint (eq. 9 as written, per p)."""
    m = np.ones(err_n.shape, bool) if mask is None else np.asarray(mask, bool)
    c = (_correct(err_n, sigma) & m).sum(axis=0)
    n = m.sum(axis=0)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(n > 0, c / np.maximum(n, 1), np.nan)


def pck_per_joint_type(err_n: np.ndarray, sigma: float, mask: np.ndarray | None = None) -> dict[str, float]:
    """PCK_σ per joint type (wrist, CMC/MCP, PIP/IP, DIP, tip — Fig. 7d), pooled over the keypoints of a type."""
    m = np.ones(err_n.shape, bool) if mask is None else np.asarray(mask, bool)
    types = np.array(JOINT_TYPE_OF[: err_n.shape[1]])
    out = {}
    for jt in JOINT_TYPES:
        sel = types == jt
        out[jt] = pck(err_n[:, sel], sigma, m[:, sel]) if sel.any() else float("nan")
    return out


def mean_pixel_error(pred: np.ndarray, gt: np.ndarray, mask: np.ndarray | None = None, average=np.mean) -> float:
    """Average pixel error over the keypoints in `mask` (Table 1; `average` np.median for the median); NaN
    predictions are skipped."""
    e = pixel_errors(pred, gt)
    m = np.isfinite(e) if mask is None else (np.asarray(mask, bool) & np.isfinite(e))
    return float(average(e[m])) if m.any() else float("nan")


def easy_views(elevation_deg: np.ndarray, limit: float = EASY_ELEVATION_DEG) -> np.ndarray:
    """(N,) bool: palm- or back-facing views, |elevation| >= `limit`."""
    return np.abs(np.asarray(elevation_deg, np.float64)) >= limit


def outliers_by_view(err_n: np.ndarray, azimuth_deg: np.ndarray, elevation_deg: np.ndarray, threshold: float = 0.2,
                     mask: np.ndarray | None = None, az_edges=AZIMUTH_EDGES, el_edges=ELEVATION_EDGES) -> dict:
    """Outlier rate (normalised error >= `threshold`) of keypoints binned by view azimuth × elevation (Fig. 9).

    Returns `rate (n_el, n_az)` (NaN for empty bins), `count (n_el, n_az)` keypoints per bin, and the bin edges.
    """
    m = np.ones(err_n.shape, bool) if mask is None else np.asarray(mask, bool)
    az = np.asarray(azimuth_deg, np.float64)
    el = np.asarray(elevation_deg, np.float64)
    ia = np.clip(np.searchsorted(az_edges, az, side="right") - 1, 0, len(az_edges) - 2)
    ie = np.clip(np.searchsorted(el_edges, el, side="right") - 1, 0, len(el_edges) - 2)
    bad = (~_correct(err_n, threshold) & m).sum(axis=1)
    tot = m.sum(axis=1)
    ok = np.isfinite(az) & np.isfinite(el)
    shape = (len(el_edges) - 1, len(az_edges) - 1)
    nbad = np.zeros(shape)
    ntot = np.zeros(shape)
    np.add.at(nbad, (ie[ok], ia[ok]), bad[ok])
    np.add.at(ntot, (ie[ok], ia[ok]), tot[ok])
    with np.errstate(invalid="ignore", divide="ignore"):
        rate = np.where(ntot > 0, nbad / np.maximum(ntot, 1), np.nan)
    return {"threshold": threshold, "rate": rate, "count": ntot.astype(int),
            "azimuth_edges": np.asarray(az_edges), "elevation_edges": np.asarray(el_edges)}


def _group(pred, gt, err_n, mask, sigmas) -> dict:
    curve = pck_curve(err_n, sigmas, mask)
    return {
        "examples": int(mask.any(axis=1).sum()),
        "keypoints": int(mask.sum()),
        "pck@0.1": pck(err_n, 0.1, mask),
        "pck@0.2": pck(err_n, 0.2, mask),
        "pck_curve": curve.tolist(),
        "auc": float(np.trapezoid(curve, sigmas) / (sigmas[-1] - sigmas[0])) if len(sigmas) > 1 else float("nan"),
        "mean_px_error": mean_pixel_error(pred, gt, mask),
        "median_px_error": mean_pixel_error(pred, gt, mask, np.median),
        "mean_normalized_error": float(np.nanmean(np.where(mask, err_n, np.nan))) if mask.any() else float("nan"),
        "pck@0.1_per_joint_type": pck_per_joint_type(err_n, 0.1, mask),
        "pck@0.2_per_joint_type": pck_per_joint_type(err_n, 0.2, mask),
        "pck@0.2_per_keypoint": pck_per_keypoint(err_n, 0.2, mask).tolist(),
    }


def summarize(pred: np.ndarray, gt: np.ndarray, norm: np.ndarray, mask: np.ndarray | None = None,
              azimuth_deg: np.ndarray | None = None, elevation_deg: np.ndarray | None = None,
              sigmas=SIGMAS, outlier_threshold: float = 0.2) -> dict:
    """All metrics as a JSON-able dict: groups `all` and, with view angles, `easy` and `hard`; `outliers_by_view`."""
    pred = np.asarray(pred, np.float64)
    gt = np.asarray(gt, np.float64)
    m = keypoint_mask(gt) if mask is None else (np.asarray(mask, bool) & keypoint_mask(gt))
    err_n = normalized_errors(pred, gt, norm)
    sigmas = np.asarray(sigmas, np.float64)
    out = {"sigmas": sigmas.tolist(), "normaliser": "per-example length (hand_size_px for synthetic singles)",
           "groups": {"all": _group(pred, gt, err_n, m, sigmas)}}
    if elevation_deg is not None:
        easy = easy_views(elevation_deg)
        out["groups"]["easy"] = _group(pred, gt, err_n, m & easy[:, None], sigmas)
        out["groups"]["hard"] = _group(pred, gt, err_n, m & ~easy[:, None], sigmas)
        out["easy_definition"] = f"|elevation| >= {EASY_ELEVATION_DEG:g} deg (palm or back faces the camera)"
        if azimuth_deg is not None:
            ob = outliers_by_view(err_n, azimuth_deg, elevation_deg, outlier_threshold, m)
            out["outliers_by_view"] = {k: (v.tolist() if isinstance(v, np.ndarray) else v) for k, v in ob.items()}
    return _jsonable(out)


def write_json(summary: dict, path: str | Path) -> None:
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    Path(path).write_text(json.dumps(_jsonable(summary), indent=1))


def plot_summary(summary: dict, path: str | Path, title: str = "") -> None:
    """PNG: PCK curves (all / easy / hard), PCK per joint type, and the outlier heatmap when view angles exist."""
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt

    sig = np.asarray(summary["sigmas"])
    groups = summary["groups"]
    has_views = "outliers_by_view" in summary
    fig, axes = plt.subplots(1, 3 if has_views else 2, figsize=(15 if has_views else 10, 4.2))

    def arr(v):
        return np.array([np.nan if x is None else x for x in v], dtype=float)

    ax = axes[0]
    for name, style in (("all", "-"), ("easy", "--"), ("hard", ":")):
        if name in groups and groups[name]["keypoints"]:
            g = groups[name]
            ax.plot(sig, arr(g["pck_curve"]), style, lw=2,
                    label=f"{name} (n={g['examples']}, @0.2={_fmt(g['pck@0.2'])})")
    ax.set(xlabel="σ (normalised distance)", ylabel="PCK", ylim=(0, 1.01), xlim=(sig[0], sig[-1]), title="PCK")
    ax.grid(alpha=0.3)
    ax.legend(loc="lower right", fontsize=8)

    ax = axes[1]
    g = groups["all"]
    x = np.arange(len(JOINT_TYPES))
    for k, (sigma, col) in enumerate(((0.1, "tab:orange"), (0.2, "tab:blue"))):
        vals = [g[f"pck@{sigma}_per_joint_type"][jt] for jt in JOINT_TYPES]
        ax.bar(x + (k - 0.5) * 0.38, arr(vals), 0.38, color=col, label=f"PCK@{sigma}")
    ax.set_xticks(x, ["wrist", "CMC/MCP", "PIP/IP", "DIP", "tip"])
    ax.set(ylim=(0, 1.01), title="PCK per joint type (all views)")
    ax.grid(alpha=0.3, axis="y")
    ax.legend(fontsize=8)

    if has_views:
        ob = summary["outliers_by_view"]
        ax = axes[2]
        rate = arr(np.asarray(ob["rate"], dtype=object).ravel()).reshape(len(ob["rate"]), -1)
        az, el = ob["azimuth_edges"], ob["elevation_edges"]
        im = ax.imshow(rate * 100, origin="lower", extent=(az[0], az[-1], el[0], el[-1]), aspect="auto",
                       cmap="magma_r", vmin=0, vmax=100)
        fig.colorbar(im, ax=ax, label="% outliers")
        ax.set(xlabel="azimuth φ (deg)", ylabel="elevation θ (deg)",
               title=f"outliers (error ≥ {ob['threshold']:g}) by view")
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=100)
    plt.close(fig)


def _fmt(v) -> str:
    return "–" if v is None or (isinstance(v, float) and not np.isfinite(v)) else f"{v:.3f}"


def evaluate_detector(detector, samples, box: str = "test", batch_size: int = 64) -> tuple[np.ndarray, dict]:
    """Run `detector` on `samples` (core.samples.Sample) and summarise; returns predictions `(N, P, 2)` and metrics.

    `box` "test" uses each sample's test-time box (2.2 × its normaliser, e.g. hand_size_px), "train" its training
    box (2.2 × the tight box of the joints).
    """
    preds, confs = [], []
    for images, boxes, hands in iter_eval_batches(samples, box=box, batch_size=batch_size):
        kp, cf = detector.detect(images, boxes, hands)
        preds.append(kp)
        confs.append(cf)
    P = detector.num_keypoints
    pred = np.concatenate(preds) if preds else np.zeros((0, P, 2))
    gt = np.stack([s.keypoints for s in samples]) if samples else np.zeros((0, P, 2))
    w = np.stack([s.weights for s in samples]) if samples else np.zeros((0, P))
    norm = np.array([s.norm for s in samples], np.float64)
    az = np.array([s.meta.get("azimuth_deg", np.nan) for s in samples], np.float64)
    el = np.array([s.meta.get("elevation_deg", np.nan) for s in samples], np.float64)
    views = bool(len(samples)) and np.isfinite(el).all()
    summary = summarize(pred, gt, norm, keypoint_mask(gt, w), az if views else None, el if views else None)
    summary["box"] = box
    summary["mean_confidence"] = float(np.mean(np.concatenate(confs))) if confs else None
    return pred, summary
