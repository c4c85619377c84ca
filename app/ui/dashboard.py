"""The Dashboard: rounds, label counts by source, PCK per round (a plot), mean residual per camera with a
calibration-fault flag, the paper's Section 5 prediction for this rig and detector (core.theory.predict), and
beside its FDR the rates the reviewers observed in the round (their verdicts are the only truth a real capture
has)."""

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
FAULT_FACTOR = 2.5  # a camera whose median residual is this many times the rig's median is flagged


def camera_residuals(store, round_id: int, capture_id: int) -> dict[str, Any]:
    """Median residual (px) per camera over the round's triangulated keypoints, and the flagged cameras."""
    tris = store.get_triangulations(round_id, capture_id=capture_id)
    if len(tris) == 0:
        return {"names": [], "median": np.zeros(0), "flagged": []}
    med = median_per_view(tris.tri.residuals)  # (N, V, 21) -> (V,)
    names = store.rig(capture_id).names
    overall = float(np.nanmedian(med)) if np.isfinite(med).any() else float("nan")
    flagged = [names[v] for v in range(len(med))
               if np.isfinite(med[v]) and np.isfinite(overall) and med[v] > FAULT_FACTOR * overall and med[v] > 4.0]
    return {"names": names, "median": med, "overall": overall, "flagged": flagged}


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
        caps = sorted({c.capture_id for c in store.candidates(rnd.id)}) or [c.id for c in store.captures()[:1]]
        for cid in caps:
            cr = camera_residuals(store, rnd.id, cid)
            if not cr["names"]:
                continue
            rows_html = "".join(
                f"<tr style='{_RED if n in cr['flagged'] else ''}'><td>{html.escape(str(n))}</td>"
                f"<td style='text-align:right'>{'–' if not np.isfinite(m) else f'{m:.1f}'}</td>"
                f"<td>{'⚠ fault?' if n in cr['flagged'] else ''}</td></tr>"
                for n, m in zip(cr["names"], cr["median"], strict=True))
            parts.append(f"<b>Median residual per camera (px), round {rnd.index}, capture {cid}</b>"
                         "<table id='mvb-camera-residuals' style='font-size:11px'><tr><th>camera</th>"
                         f"<th>median px</th><th></th></tr>{rows_html}</table>")
            if cr["flagged"]:
                parts.append(f"<span id='mvb-calib-flag' style='color:#ff6b6b'>⚠ likely calibration fault: "
                             f"{html.escape(', '.join(cr['flagged']))} (residual > {FAULT_FACTOR}× the rig's median "
                             f"{cr['overall']:.1f} px)</span><br>")
        pred = prediction(app, rnd, caps[0] if caps else None)
        parts.append(prediction_html(pred))
        parts.append(observed_html(rnd.index, observed_rates(store, rnd.id), pred))
    parts.append("</div>")
    return "".join(parts)


def prediction(app, rnd, capture_id: int | None) -> dict | None:
    """Section 5 for this round: {V, width, source, rows: [(PCK, {ft, tp_point, ..., fdr})], pck_known}."""
    from core.theory import predict

    if capture_id is None:
        return None
    cap = app.capture(capture_id)
    V = len(cap.rig)
    tris = app.store.get_triangulations(rnd.id, capture_id=capture_id, passed_only=True)
    width = 368.0
    if len(tris):
        from app.ui.frames import crop_boxes

        sides = []
        for i in range(min(len(tris), 50)):
            b = crop_boxes(cap.rig.project(tris.tri.points3d[i]), cap.sizes, scale=2.2 / 1.0)
            sides += [s for s in b[:, 2] if np.isfinite(s)]
        if sides:
            width = float(np.median(sides))
    prev = [r for r in app.store.rounds() if pck_of(r.metrics, "pck_after") is not None]
    pck_known = pck_of(rnd.metrics, "pck_before") or (pck_of(prev[-1].metrics, "pck_after") if prev else None)
    pcks = [pck_known] if pck_known is not None else [0.3, 0.5, 0.7]
    rows = [(p, predict(V, 3, p, sigma=4.0, width=width, keypoints=21).as_dict()) for p in pcks]
    src = "the round's detector" if pck_known is not None else "assumed PCK values (no evaluation yet)"
    return {"V": V, "width": width, "source": src, "rows": rows, "pck_known": pck_known}


def prediction_html(pred: dict | None) -> str:
    if pred is None:
        return ""
    keys = list(pred["rows"][0][1])
    head = "".join(f"<th>{k}</th>" for k in keys)
    rows = "".join("<tr>" + f"<td>{p:.2f}</td>" + "".join(f"<td>{v:.3g}</td>" for v in pr.values()) + "</tr>"
                   for p, pr in pred["rows"])
    return (f"<b>Section 5 prediction</b> (V = {pred['V']}, n = 3, σ = 4 px, crop width {pred['width']:.0f} px, "
            f"{pred['source']})<table style='width:100%;font-size:11px'><tr><th>PCK</th>{head}</tr>{rows}</table>")


def observed_rates(store, round_id: int) -> dict[str, int]:
    """What the reviewers found in the round's queue (standing verdicts; skips are not judgements): frames judged,
    frames rejected, frames found wrong (rejected, or accepted with a finger rejected), and fingers rejected of
    the fingers judged (a rejected frame counts all its fingers)."""
    from core.skeleton import FINGER_NAMES

    judged = store.effective_verdicts(round_id, ("accept", "reject"))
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
        fdr = f"{pred['rows'][0][1]['fdr']:.3g} (PCK {pred['pck_known']:.2f})"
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
