"""Import a set of single hand images with `labels.json` (core/synth's T0 "Render" set) as manual labels.

    labels.json: {"version": 1, "items": [{"image": "images/000000.jpg", "width", "height", "hand": "right"|"left",
                  "keypoints": [[x, y] × 21], "visible": [bool × 21], "azimuth_deg", "elevation_deg",
                  "hand_size_px"}]}

The directory becomes a capture of kind 'singles' (images without frame or camera); each item becomes an
image (its extra fields kept in image.extra) and a 'manual' label with weight 1 on every finite keypoint.
One transaction; re-importing adds nothing new (labels are reused when unchanged, superseded when changed).
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import numpy as np

from core.formats.json_file import read_json
from core.skeleton import HANDS
from db.models import P
from db.panoptic import CaptureImportError, image_inside, probe_image
from db.store import Store


def import_singles(store: Store, directory: str | Path, *, created_by: str = "import",
                   warn: Callable[[str], None] | None = None) -> str:
    root = Path(directory).expanduser().resolve()
    path = root / "labels.json"
    if not path.is_file():
        raise CaptureImportError(f"{path}: file not found")
    data = read_json(path, CaptureImportError)
    items = data.get("items") if isinstance(data, dict) else None
    if not isinstance(items, list):
        raise CaptureImportError(f"{path}: no 'items' list at the top level")
    rel, kps, vis, hands, extras, checks = [], [], [], [], [], []
    for i, it in enumerate(items):
        where = f"items[{i}]"
        if not isinstance(it, dict) or "image" not in it or "keypoints" not in it:
            raise CaptureImportError(f"{path}: {where} needs 'image' and 'keypoints'")
        try:
            kp = np.asarray(it["keypoints"], dtype=np.float64)
        except (TypeError, ValueError):
            raise CaptureImportError(f"{path}: {where}.keypoints is not numeric") from None
        if kp.shape != (P, 2):
            raise CaptureImportError(f"{path}: {where}.keypoints has shape {kp.shape}, expected (21, 2)")
        v = np.asarray(it.get("visible", [True] * P), dtype=bool)
        if v.shape != (P,):
            raise CaptureImportError(f"{path}: {where}.visible has {v.size} values, expected 21")
        hand = it.get("hand", "right")
        if hand not in HANDS:
            raise CaptureImportError(f"{path}: {where}.hand is {hand!r}, expected 'right' or 'left'")
        image = image_inside(path, f"{where}.image", it["image"])
        status, w, h, msg = probe_image(root / image)
        if status == "ok" and "width" in it and (w, h) != (it["width"], it["height"]):
            status, msg = "size_mismatch", f"image is {w}x{h} but labels.json says {it['width']}x{it['height']}"
        rel.append(image)
        kps.append(kp)
        vis.append(v)
        hands.append(0 if hand == "right" else 1)
        extras.append({k: val for k, val in it.items() if k not in ("image", "keypoints", "visible")})
        checks.append((status, w, h, msg))
    if len(set(rel)) != len(rel):
        raise CaptureImportError(f"{path}: an image is listed twice")
    bad = [(r, c[3]) for r, c in zip(rel, checks, strict=True) if c[0] != "ok"]
    if bad and warn:
        warn(f"{len(bad)} of {len(rel)} images are not usable (first: {bad[0][0]}: {bad[0][1]})")
    kp_a = np.stack(kps) if kps else np.zeros((0, P, 2))
    weight = np.isfinite(kp_a).all(axis=-1).astype(np.float32)
    with store.transaction():  # all of it or nothing
        cap = store.add_capture(root.name, root, "singles", unit="cm", unit_m=0.01, meta={"labels": "labels.json"})
        ids = store.add_images(cap.id, rel, widths=[c[1] for c in checks], heights=[c[2] for c in checks],
                               statuses=[c[0] for c in checks], messages=[c[3] for c in checks], extras=extras)
        cap_id = cap.id
        labels = store.add_labels(ids, kp_a, weight, np.stack(vis) if vis else np.zeros((0, P), bool),
                                  source="manual", created_by=created_by, hands=hands, persons=0)
    return (f"capture {cap_id} {root.name!r} (singles): {len(ids)} images ({len(bad)} not usable), "
            f"{len(set(labels))} standing manual labels")
