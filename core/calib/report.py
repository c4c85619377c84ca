"""The calibration report: per camera the reprojection RMS, corners and frames used, how much of the image the
board covered (with a PNG heat map), and warnings for cameras that see too little or disagree with the rest."""

from __future__ import annotations

import html
from pathlib import Path

import cv2
import numpy as np

from core.calib.pipeline import CalibrationResult
from core.formats.atomic import write_bytes, write_json

GRID_COLUMNS = 12          # coverage cells across the image (rows follow the aspect ratio)
MIN_FRAMES = 10            # fewer frames used: the camera "sees too little"
MIN_COVERAGE = 0.3         # share of cells with a corner
DISAGREE_FACTOR = 2.0      # RMS above this × the median of the rig (and above DISAGREE_PX) px: "disagrees"
DISAGREE_PX = 0.5


def coverage_grid(uv: np.ndarray, size: tuple[int, int], columns: int = GRID_COLUMNS) -> np.ndarray:
    """(rows, columns) counts of corners (M, 2) in a grid over an image of `size` (width, height)."""
    w, h = int(size[0]), int(size[1])
    rows = max(1, round(columns * h / w))
    c = np.clip(((uv[:, 0] + 0.5) / w * columns).astype(int), 0, columns - 1)
    r = np.clip(((uv[:, 1] + 0.5) / h * rows).astype(int), 0, rows - 1)
    grid = np.zeros((rows, columns), np.int64)
    np.add.at(grid, (r, c), 1)
    return grid


def heatmap_png(uv: np.ndarray, size: tuple[int, int], grid: np.ndarray) -> bytes:
    """PNG of the image area: corner density (smoothed, log-scaled, colour-mapped) and the coverage grid."""
    w, h = int(size[0]), int(size[1])
    scale = min(1.0, 480.0 / w)
    W, H = max(1, round(w * scale)), max(1, round(h * scale))
    density = np.zeros((H, W), np.float32)
    xy = np.clip(np.round(uv * scale).astype(int), 0, [W - 1, H - 1])
    np.add.at(density, (xy[:, 1], xy[:, 0]), 1.0)
    density = cv2.GaussianBlur(density, (0, 0), max(2.0, W / 60))
    norm = np.log1p(density / max(float(density.max()), 1e-9) * 50) / np.log1p(50)
    img = cv2.applyColorMap((norm * 255).astype(np.uint8), cv2.COLORMAP_INFERNO)
    rows, cols = grid.shape
    for k in range(1, cols):
        cv2.line(img, (round(k * W / cols), 0), (round(k * W / cols), H), (90, 90, 90), 1)
    for k in range(1, rows):
        cv2.line(img, (0, round(k * H / rows)), (W, round(k * H / rows)), (90, 90, 90), 1)
    ok, buf = cv2.imencode(".png", img)
    return buf.tobytes()


def camera_report(result: CalibrationResult) -> list[dict]:
    """One entry per calibrated camera, warnings included."""
    det, obs, inl = result.detections, result.observations, result.bundle.inliers
    err = result.bundle.errors
    rows = []
    for v, cam in enumerate(result.rig):
        mine = inl & (obs.cam == v)
        uv = obs.uv[mine]
        grid = coverage_grid(uv, det.sizes[v])
        rows.append({
            "camera": cam.name, "rms_px": float(np.sqrt(np.mean(err[mine] ** 2))) if mine.any() else None,
            "corners": int(mine.sum()), "outliers": int(((obs.cam == v) & ~inl).sum()),
            "frames": int(len(np.unique(obs.frame[mine]))), "frames_tried": int(len(det.frames)),
            "frames_with_board": int((det.counts[:, v] > 0).sum()),
            "intrinsics_frames": int(len(result.intrinsics[v].frames)),
            "intrinsics_rms_px": result.intrinsics[v].rms,
            "dropped_frames": _reason_counts(result.intrinsics[v].dropped),
            "coverage": float((grid > 0).mean()),
            "focal_px": [float(cam.K[0, 0]), float(cam.K[1, 1])],
            "principal_px": [float(cam.K[0, 2]), float(cam.K[1, 2])], "dist": cam.dist.tolist(),
            "_grid": grid, "_uv": uv,
        })
    _warn(rows)
    return rows


def _reason_counts(dropped: dict[int, str]) -> dict[str, int]:
    out: dict[str, int] = {}
    for reason in dropped.values():
        key = reason.split(" (")[0] if "(" in reason else reason
        key = "reprojection error" if key.startswith("reprojection error") else key
        key = "corners" if key.endswith("corners") else key
        key = "small in the image" if key.startswith("board covers") else key
        out[key] = out.get(key, 0) + 1
    return out


def _warn(rows: list[dict]) -> None:
    rms = np.array([r["rms_px"] if r["rms_px"] is not None else np.inf for r in rows])
    median = float(np.median(rms[np.isfinite(rms)])) if np.isfinite(rms).any() else np.inf
    for r, e in zip(rows, rms, strict=True):
        w = []
        if r["frames"] < MIN_FRAMES:
            w.append(f"sees too little: the board in {r['frames']} frames (want >= {MIN_FRAMES})")
        if r["coverage"] < MIN_COVERAGE:
            w.append(f"sees too little: corners cover {r['coverage']:.0%} of the image (want >= "
                     f"{MIN_COVERAGE:.0%}); move the board into its corners")
        if np.isfinite(e) and e > max(DISAGREE_FACTOR * median, DISAGREE_PX):
            w.append(f"disagrees: RMS {e:.2f} px against the rig's median {median:.2f} px")
        r["warnings"] = w


def summary(result: CalibrationResult, cameras: list[dict]) -> dict:
    b = result.bundle
    inl = b.inliers
    return {
        "cameras": [{k: v for k, v in c.items() if not k.startswith("_")} for c in cameras],
        "rms_px": float(np.sqrt(np.mean(b.errors[inl] ** 2))), "observations": int(inl.sum()),
        "outliers": int((~inl).sum()), "rounds": b.rounds, "seconds": round(b.seconds, 3),
        "world": result.world, "dropped_cameras": result.dropped_cameras,
        "warnings": [f"{c['camera']}: {w}" for c in cameras for w in c["warnings"]],
    }


def write_report(result: CalibrationResult, folder: str | Path, extra: dict | None = None) -> dict:
    """Write report.json, report.html and coverage_<camera>.png into `folder`; returns the report."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    cams = camera_report(result)
    rep = {**summary(result, cams), **(extra or {})}
    for c in cams:
        write_bytes(folder / f"coverage_{c['camera']}.png", heatmap_png(c["_uv"], result.detections.sizes[
            result.rig.names.index(c["camera"])], c["_grid"]))
    write_json(folder / "report.json", rep, indent=1)
    write_bytes(folder / "report.html", report_html(rep).encode("utf-8"))
    return rep


def report_html(rep: dict) -> str:
    """A small static page: the table and the heat maps (every value escaped)."""
    e = html.escape
    head = ("<tr><th>camera</th><th>RMS px</th><th>corners</th><th>frames</th><th>coverage</th>"
            "<th>focal px</th><th>principal px</th><th>warnings</th><th>coverage map</th></tr>")
    rows = []
    for c in rep["cameras"]:
        rms = "-" if c["rms_px"] is None else f"{c['rms_px']:.3f}"
        rows.append(
            f"<tr><td>{e(c['camera'])}</td><td>{rms}</td><td>{c['corners']}</td><td>{c['frames']}</td>"
            f"<td>{c['coverage']:.0%}</td><td>{c['focal_px'][0]:.1f}</td>"
            f"<td>{c['principal_px'][0]:.1f}, {c['principal_px'][1]:.1f}</td>"
            f"<td>{'<br>'.join(e(w) for w in c['warnings'])}</td>"
            f"<td><img src=\"{e('coverage_' + c['camera'] + '.png', quote=True)}\" width=\"160\"></td></tr>")
    return ("<!doctype html><meta charset=\"utf-8\"><title>calibration report</title>"
            f"<h1>Calibration report</h1><p>RMS {rep['rms_px']:.3f} px over {rep['observations']} corners "
            f"({rep['outliers']} outliers dropped)</p><table border=\"1\" cellpadding=\"4\">{head}"
            + "".join(rows) + "</table>")
