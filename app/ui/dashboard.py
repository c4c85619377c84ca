"""The Dashboard: rounds, label counts by source, PCK per round (a plot), median residual per camera with a
calibration-fault flag (only where the residuals point one way) or a high-detector-residual note, the paper's
Section 5 prediction for this rig and detector (core.theory.predict), and beside its FDR the rates the reviewers
observed in the round (their verdicts are the only truth a real capture has)."""

from __future__ import annotations

import base64
import html
import io
from typing import Any

import numpy as np

from app.loop.validate import validation_summary
from app.ui.retrain import pck_of
from core.reprojection import median_per_view

_RED = "color:#ff6b6b;font-weight:bold"
_AMBER = "color:#f0a020"
FAULT_FACTOR = 2.5  # a camera whose median residual is this many times the rig's median stands out
# Calibration evidence: a calibration error moves every joint of a view the same way (a hand is small in the
# image), a detector's errors point every which way. A camera that stands out is called a calibration fault when
# its mean residual vector is at least this share of its mean residual length, over at least MIN_EVIDENCE joints
# in MIN_FRAMES frames; otherwise "high detector residual".
CONSISTENCY = 0.6
MIN_EVIDENCE, MIN_FRAMES = 30, 5


def camera_residuals(store, round_index: int, capture_id: int) -> dict[str, Any]:
    """Per camera over the round's triangulated keypoints: the median residual (px); the consistency of the signed
    residuals (|mean vector| / mean length, detections of the round's model against the reprojected points);
    the cameras that stand out, split into `flagged` (calibration evidence) and `detector` (high detector
    residual)."""
    tris = store.get_triangulations(round_index, capture_id=capture_id)
    if len(tris) == 0:
        return {"names": [], "median": np.zeros(0), "flagged": [], "detector": []}
    med = median_per_view(tris.tri.residuals)  # (N, V, 21) -> (V,)
    names = store.rig(capture_id).names
    overall = float(np.nanmedian(med)) if np.isfinite(med).any() else float("nan")
    high = [v for v in range(len(med))
            if np.isfinite(med[v]) and np.isfinite(overall) and med[v] > FAULT_FACTOR * overall and med[v] > 4.0]
    consistency, evidence = signed_consistency(store, round_index, capture_id, tris)
    calib = [v for v in high if evidence[v] and consistency[v] >= CONSISTENCY]
    return {"names": names, "median": med, "overall": overall, "consistency": consistency,
            "flagged": [names[v] for v in calib], "detector": [names[v] for v in high if v not in calib]}


def round_residuals(store, model_id: int | None, capture_id: int, rig, tris
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The round model's detections against the triangulated hands `tris` reprojected: signed residuals
    (n, V, 21, 2) px (NaN where a view has no detection row), their confidences (n, V, 21), and the crop sides (px) of
    every detection of those hands on the capture. One read of the detections per hand."""
    V, P = len(rig), tris.tri.points3d.shape[1]
    parts, confs, widths = [], [], []
    for hand in (np.unique(tris.hands) if model_id is not None and len(tris) else []):
        det = store.get_detections(capture_id, int(model_id), hand=int(hand))
        b = det.boxes[det.found]
        widths.append((b[:, 2] - b[:, 0])[np.isfinite(b[:, 0])])
        row = {int(f): i for i, f in enumerate(det.frame_ids)}
        sel = np.flatnonzero((tris.hands == hand) & np.isin(tris.frame_ids, det.frame_ids))
        if not len(sel):
            continue
        rows = [row[int(f)] for f in tris.frame_ids[sel]]
        obs = np.where(det.found[rows][..., None, None], det.keypoints[rows].astype(np.float64), np.nan)
        parts.append(obs - rig.project(tris.tri.points3d[sel]))
        confs.append(det.confidence[rows])
    if not parts:
        return np.zeros((0, V, P, 2)), np.zeros((0, V, P)), np.concatenate(widths) if widths else np.zeros(0)
    return np.concatenate(parts), np.concatenate(confs), np.concatenate(widths)


def signed_consistency(store, round_index: int, capture_id: int, tris) -> tuple[np.ndarray, np.ndarray]:
    """(V,) |mean residual vector| / mean residual length of each camera (detection − reprojection over the
    triangulated joints of the round's frames), and (V,) whether there is enough of it (MIN_EVIDENCE joints in
    MIN_FRAMES frames)."""
    rnd = store.get_round(round_index)
    d_all, _, _ = round_residuals(store, rnd.model_in_id if rnd is not None else None, capture_id,
                                  store.rig(capture_id), tris)
    ok = np.isfinite(d_all).all(axis=-1)  # (n, V, 21)
    n = ok.sum(axis=(0, 2))
    frames = ok.any(axis=2).sum(axis=0)
    d = np.where(ok[..., None], d_all, 0.0)
    with np.errstate(invalid="ignore", divide="ignore"):
        mean_vec = d.sum(axis=(0, 2)) / np.maximum(n, 1)[:, None]
        mean_len = np.linalg.norm(d, axis=-1).sum(axis=(0, 2)) / np.maximum(n, 1)
        consistency = np.where(mean_len > 0, np.linalg.norm(mean_vec, axis=-1) / mean_len, np.nan)
    return consistency, (n >= MIN_EVIDENCE) & (frames >= MIN_FRAMES)


def pck_plot_png(rows: list[tuple[int, float | None, float | None]]) -> bytes | None:
    """PNG of PCK@0.2 before and after each round (matplotlib, Agg)."""
    pts = [(i, b, a) for i, b, a in rows if b is not None or a is not None]
    if not pts:
        return None
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(4.2, 2.4), dpi=90)
    xs = [p[0] for p in pts]
    ax.plot(xs, [np.nan if p[1] is None else p[1] for p in pts], "o--", label="before (d_i)")
    ax.plot(xs, [np.nan if p[2] is None else p[2] for p in pts], "o-", label="after (d_i+1)")
    ax.set_xlabel("round")
    ax.set_ylabel("PCK@0.2")
    ax.set_ylim(0, 1)
    ax.set_xticks(xs)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    fig.tight_layout()
    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    plt.close(fig)
    return buf.getvalue()


def dashboard_html(app) -> str:
    store = app.store
    st = store.status()
    parts = ["<div style='font-size:12px'>"]
    parts.append("<b>Rounds</b><table style='width:100%;font-size:11px'><tr><th>round</th><th>status</th>"
                 "<th>queue</th><th>decisions</th><th>PCK before</th><th>PCK after</th>"
                 "<th>validation (held-out labels)</th></tr>")
    rows = []
    for r in st["rounds"]:
        b, a = pck_of(r["metrics"], "pck_before"), pck_of(r["metrics"], "pck_after")
        rows.append((r["index"], b, a))
        dec = html.escape(", ".join(f"{k} {v}" for k, v in sorted(r["by_decision"].items())))
        err = (r["metrics"] or {}).get("train_error")
        parts.append(f"<tr><td>{r['index']}</td><td>{html.escape(str(r['status']))}{' ⚠' if err else ''}</td>"
                     f"<td>{r['candidates']}</td>"
                     f"<td>{dec}</td><td>{'–' if b is None else f'{b:.3f}'}</td>"
                     f"<td>{'–' if a is None else f'{a:.3f}'}</td>"
                     f"<td>{html.escape(validation_summary(r['metrics']) or '–')}</td></tr>")
    parts.append("</table>")
    measured = [(r["index"], (r["metrics"] or {}).get("pck_measured_on")) for r in st["rounds"]]
    measured = [(i, m) for i, m in measured if m]
    if measured:
        i, m = measured[-1]
        parts.append(f"<i id='mvb-pck-measured-on'>PCK@0.2 of round {i} measured on {html.escape(str(m))}</i><br>")
    by_src: dict[str, int] = {}
    for lb in st["labels"]:
        if not lb["superseded"]:
            key = lb["source"] + ("" if lb["round_index"] is None else f" (round {lb['round_index']})")
            by_src[key] = by_src.get(key, 0) + lb["count"]
    parts.append("<b>Labels</b>: " + (html.escape(", ".join(f"{k}: {v}" for k, v in by_src.items())) or "none")
                 + "<br>")
    png = pck_plot_png(rows)
    if png:
        parts.append(f"<img id='mvb-pck-plot' src='data:image/png;base64,{base64.b64encode(png).decode()}' "
                     "style='width:100%'>")
    else:
        parts.append("<i>PCK per round: no evaluation yet (finish a round on a capture with ground truth)</i><br>")
    for cap in store.captures():
        parts.append(calibration_report_html(cap))
    rnd = store.get_round()
    if rnd is not None:
        caps = sorted({c.capture_id for c in store.candidates(rnd.index)}) or [c.id for c in store.captures()[:1]]
        for cid in caps:
            cr = camera_residuals(store, rnd.index, cid)
            if not cr["names"]:
                continue
            mark = {**{n: "high detector residual" for n in cr["detector"]}, **{n: "⚠ calibration?"
                                                                               for n in cr["flagged"]}}
            rows_html = "".join(
                f"<tr style='{_RED if n in cr['flagged'] else _AMBER if n in cr['detector'] else ''}'>"
                f"<td>{html.escape(str(n))}</td>"
                f"<td style='text-align:right'>{'–' if not np.isfinite(m) else f'{m:.1f}'}</td>"
                f"<td style='text-align:right'>{'–' if not np.isfinite(c) else f'{c:.2f}'}</td>"
                f"<td>{mark.get(n, '')}</td></tr>"
                for n, m, c in zip(cr["names"], cr["median"], cr["consistency"], strict=True))
            parts.append(f"<b>Median residual per camera (px), round {rnd.index}, capture {cid}</b>"
                         "<table id='mvb-camera-residuals' style='font-size:11px'><tr><th>camera</th>"
                         f"<th>median px</th><th title='|mean residual vector| / mean residual: 1 when every "
                         f"joint is off the same way'>same way</th><th></th></tr>{rows_html}</table>")
            if cr["flagged"]:
                parts.append(f"<span id='mvb-calib-flag' style='color:#ff6b6b'>⚠ likely calibration fault: "
                             f"{html.escape(', '.join(cr['flagged']))} (residual > {FAULT_FACTOR}× the rig's median "
                             f"{cr['overall']:.1f} px, every joint off the same way: consistency ≥ "
                             f"{CONSISTENCY})</span><br>")
            if cr["detector"]:
                parts.append(f"<span id='mvb-detector-flag' style='{_AMBER}'>high detector residual: "
                             f"{html.escape(', '.join(cr['detector']))} (residual > {FAULT_FACTOR}× the rig's median "
                             f"{cr['overall']:.1f} px in no one direction, or too few joints to tell: the detector is "
                             "worse there, not the calibration)</span><br>")
        pred = prediction(app, rnd, caps[0] if caps else None)
        parts.append(prediction_html(pred))
        parts.append(observed_html(rnd.index, observed_rates(store, rnd.index), pred))
    parts.append("</div>")
    return "".join(parts)


def prediction(app, rnd, capture_id: int | None) -> dict | None:
    """Section 5 for this round: {V, width, sigma, source, rows: [(PCK, {ft, tp_point, ..., fdr})], pck_known}.
    PCK is the detector's measured share of detections within the round's σ of its triangulated hands (every view
    of the triangulated joints, confidence > 0), the width its median crop side on the capture; both from the
    round's own detections, so they need no ground truth."""
    from core.theory import predict

    if capture_id is None:
        return None
    cap = app.capture(capture_id)
    V = len(cap.rig)
    sigma = app.round_sigma(rnd.index)
    pck_known, width = measured_detector(app.store, rnd, capture_id, cap.rig, sigma)
    pcks = [pck_known] if pck_known is not None else [0.3, 0.5, 0.7]
    w = width if width is not None else 368.0
    rows = [(p, predict(V, 3, p, sigma=sigma, width=w, keypoints=21).as_dict()) for p in pcks]
    src = ("PCK within σ measured on the round's detections against its triangulated hands" if pck_known is not None
           else "assumed PCK values (no detections to measure)")
    return {"V": V, "width": w, "sigma": sigma, "source": src, "rows": rows, "pck_known": pck_known}


def measured_detector(store, rnd, capture_id: int, rig, sigma: float) -> tuple[float | None, float | None]:
    """(share of the round model's detections within σ px of the reprojected triangulated joints, median crop side
    px) on a capture; None where there is nothing to measure."""
    if rnd.model_in_id is None:
        return None, None
    tris = store.get_triangulations(rnd.index, capture_id=capture_id)
    d, conf, w = round_residuals(store, rnd.model_in_id, capture_id, rig, tris)
    seen = np.isfinite(d).all(axis=-1) & (conf > 0)
    with np.errstate(invalid="ignore"):
        hits = int((seen & (np.linalg.norm(d, axis=-1) <= sigma)).sum())
    total = int(seen.sum())
    return (hits / total if total else None), (float(np.median(w)) if len(w) else None)


def prediction_html(pred: dict | None) -> str:
    if pred is None:
        return ""
    keys = list(pred["rows"][0][1])
    head = "".join(f"<th>{k}</th>" for k in keys)
    rows = "".join("<tr>" + f"<td>{p:.2f}</td>" + "".join(f"<td>{v:.3g}</td>" for v in pr.values()) + "</tr>"
                   for p, pr in pred["rows"])
    return (f"<span id='mvb-theory-head'><b>Section 5 prediction</b> (V = {pred['V']}, n = 3, σ = {pred['sigma']:g} "
            f"px (the round's), crop width {pred['width']:.0f} px, {pred['source']})</span>"
            f"<table id='mvb-theory' style='width:100%;font-size:11px'><tr><th>PCK</th>{head}</tr>{rows}</table>")


def observed_rates(store, round_index: int) -> dict[str, int]:
    """What the reviewers found in the round's queue (standing verdicts; skips are not judgements): frames judged,
    frames rejected, frames found wrong (rejected, or accepted with a finger rejected), and fingers rejected of
    the fingers judged (a rejected frame counts all its fingers)."""
    from core.skeleton import FINGER_NAMES

    judged = store.standing_verdicts(round_index, ("accept", "reject"))
    rejected = sum(v.decision == "reject" for v in judged)
    part = [v for v in judged if v.decision == "accept" and v.rejected_fingers]
    fingers = len(FINGER_NAMES)
    return {"judged": len(judged), "rejected": rejected, "frames_wrong": rejected + len(part),
            "fingers_rejected": rejected * fingers + sum(len(v.rejected_fingers) for v in part),
            "fingers_judged": len(judged) * fingers}


def _share(k: int, n: int) -> str:
    return f"{k} of {n} ({100.0 * k / n:.0f}%)" if n else f"{k} of 0 (–)"


def observed_html(round_index: int, obs: dict[str, int], pred: dict | None) -> str:
    """The observed rates beside the theory's predicted FDR, each labelled with what it is."""
    if pred is None:
        fdr = "–"
    elif pred["pck_known"] is not None:
        fdr = f"{pred['rows'][0][1]['fdr']:.3g} (measured PCK within σ {pred['pck_known']:.2f})"
    else:
        fdr = " / ".join(f"{pr['fdr']:.3g}" for _, pr in pred["rows"]) + " (PCK " + " / ".join(
            f"{p:.1f}" for p, _ in pred["rows"]) + ", assumed)"
    rows = [
        ("observed: frames the reviewers rejected", _share(obs["rejected"], obs["judged"])),
        ("observed: frames found wrong (rejected, or a finger rejected) — the reviewers' FDR",
         _share(obs["frames_wrong"], obs["judged"])),
        ("observed: fingers rejected (a rejected frame counts 5)",
         _share(obs["fingers_rejected"], obs["fingers_judged"])),
        ("predicted FDR (Section 5 theory): frames with a false keypoint", fdr),
    ]
    body = "".join(f"<tr><td>{html.escape(k)}</td><td style='text-align:right'>{html.escape(v)}</td></tr>"
                   for k, v in rows)
    return (f"<b>False discoveries, round {round_index}</b> (observed = the reviewers' standing verdicts on the "
            "queue, skips left out; a real capture has no other truth)"
            f"<table id='mvb-observed-fdr' style='width:100%;font-size:11px'>{body}</table>")


def calibration_report_html(capture) -> str:
    """The report `mvboot calibrate --import` stored with a capture: RMS, corners, frames and coverage per camera,
    and its warnings ("" when the capture's calibration came from elsewhere)."""
    rep = (capture.meta or {}).get("calibration_report")
    if not isinstance(rep, dict) or not isinstance(rep.get("cameras"), list):
        return ""
    e = html.escape

    def num(x, fmt):
        return "–" if not isinstance(x, int | float) else format(x, fmt)

    rows = "".join(
        f"<tr style='{_RED if c.get('warnings') else ''}'><td>{e(str(c.get('camera')))}</td>"
        f"<td style='text-align:right'>{num(c.get('rms_px'), '.3f')}</td><td>{num(c.get('corners'), 'd')}</td>"
        f"<td>{num(c.get('frames'), 'd')}</td><td>{num(c.get('coverage'), '.0%')}</td>"
        f"<td>{e('; '.join(str(w) for w in c.get('warnings') or []))}</td></tr>"
        for c in rep["cameras"] if isinstance(c, dict))
    return (f"<b>Calibration of capture {e(str(capture.name))}</b> (RMS {num(rep.get('rms_px'), '.3f')} px)"
            "<table class='mvb-calibration-report' style='font-size:11px'><tr><th>camera</th><th>RMS px</th>"
            f"<th>corners</th><th>frames</th><th>coverage</th><th>warnings</th></tr>{rows}</table>")
