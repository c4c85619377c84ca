"""COCO keypoints JSON for hands.

    {"info": {...}, "images": [{"id", "file_name", "width", "height"}],
     "annotations": [{"id", "image_id", "category_id": 1, "keypoints": [x, y, v] × 21, "num_keypoints",
                      "bbox": [x, y, w, h], "area", "iscrowd": 0, "hand": "right"|"left", "weights": [21]}],
     "categories": [{"id": 1, "name": "hand", "supercategory": "hand", "keypoints": [21 names],
                     "skeleton": [[parent, child] 1-based × 20]}]}

Visibility flags follow COCO: 0 not labelled (x = y = 0), 1 labelled but not visible (occluded), 2 labelled and
visible. `hand` and `weights` are extensions (readers that do not know them ignore them). bbox is the tight box of
the labelled keypoints (x0, y0, width, height), area its w × h.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from core.formats.atomic import write_json
from core.formats.json_file import read_json
from core.skeleton import BONES, HANDS, KEYPOINT_NAMES

CATEGORY = {"id": 1, "name": "hand", "supercategory": "hand", "keypoints": list(KEYPOINT_NAMES),
            "skeleton": [[a + 1, b + 1] for a, b in BONES]}


@dataclass
class CocoItem:
    file_name: str
    width: int
    height: int
    keypoints: np.ndarray  # (21, 2) NaN where not labelled
    visible: np.ndarray  # (21,) bool
    hand: str = "right"
    weight: np.ndarray | None = None  # (21,)


def visibility_flags(keypoints: np.ndarray, visible: np.ndarray | None, weight: np.ndarray | None = None
                     ) -> np.ndarray:
    """(N, 21) int flags 0/1/2 from keypoints (N, 21, 2) NaN where unlabelled, visible (N, 21), weight (N, 21)."""
    kp = np.asarray(keypoints, np.float64)
    lab = np.all(np.isfinite(kp), axis=-1)
    if weight is not None:
        lab &= np.asarray(weight) > 0
    vis = np.ones(lab.shape, bool) if visible is None else np.asarray(visible, bool)
    return np.where(lab, np.where(vis, 2, 1), 0).astype(np.int64)


def annotation(ann_id: int, image_id: int, keypoints: np.ndarray, flags: np.ndarray, hand: str = "right",
               weight: np.ndarray | None = None) -> dict:
    kp = np.asarray(keypoints, np.float64)
    lab = flags > 0
    xyv = np.zeros((21, 3))
    xyv[lab, :2] = kp[lab]
    xyv[:, 2] = flags
    if lab.any():
        x0, y0 = kp[lab].min(axis=0)
        x1, y1 = kp[lab].max(axis=0)
        bbox = [float(x0), float(y0), float(x1 - x0), float(y1 - y0)]
    else:
        bbox = [0.0, 0.0, 0.0, 0.0]
    a = {"id": int(ann_id), "image_id": int(image_id), "category_id": 1,
         "keypoints": [round(float(x), 3) if i % 3 != 2 else int(x) for i, x in enumerate(xyv.ravel())],
         "num_keypoints": int(lab.sum()), "bbox": [round(b, 3) for b in bbox],
         "area": round(bbox[2] * bbox[3], 3), "iscrowd": 0, "hand": hand}
    if weight is not None:
        a["weights"] = [round(float(w), 4) for w in weight]
    return a


def build_coco(items: list[CocoItem], info: dict | None = None) -> dict:
    """A COCO keypoints dict: one image and one annotation per item (same file name → same image entry)."""
    images, anns, image_of = [], [], {}
    for it in items:
        if it.file_name not in image_of:
            image_of[it.file_name] = len(images) + 1
            images.append({"id": len(images) + 1, "file_name": it.file_name, "width": int(it.width),
                           "height": int(it.height)})
        flags = visibility_flags(it.keypoints[None], it.visible[None],
                                 None if it.weight is None else it.weight[None])[0]
        anns.append(annotation(len(anns) + 1, image_of[it.file_name], it.keypoints, flags, it.hand, it.weight))
    return {"info": info or {"description": "mvboot hand keypoints"}, "licenses": [], "images": images,
            "annotations": anns, "categories": [CATEGORY]}


def write_coco(path: str | Path, items: list[CocoItem], info: dict | None = None) -> Path:
    path = Path(path)
    write_json(path, build_coco(items, info))
    return path


MAX_COCO_BYTES = 256 * 2**20
MAX_SIDE = 100_000  # px: no image is wider, so no coordinate or size is larger


def _is_number(x) -> bool:
    return isinstance(x, int | float) and not isinstance(x, bool) and np.isfinite(x)


def _is_id(x) -> bool:
    return (isinstance(x, int) and not isinstance(x, bool)) or isinstance(x, str)


def read_coco(path: str | Path) -> list[CocoItem]:
    """Items (one per annotation with 21 keypoints) of a COCO keypoints file; ValueError naming the bad field."""
    path = Path(path)
    try:
        size = path.stat().st_size
    except OSError as exc:
        raise ValueError(f"{path}: not readable ({exc.strerror or exc})") from None
    if size > MAX_COCO_BYTES:
        raise ValueError(f"{path}: {size / 2**20:.0f} MB, over the {MAX_COCO_BYTES // 2**20} MB a COCO file may have "
                         "here; split it (one file per few hundred thousand annotations) and import each")
    data = read_json(path, what="readable JSON")
    if not isinstance(data, dict) or not isinstance(data.get("images"), list) \
            or not isinstance(data.get("annotations"), list):
        raise ValueError(f"{path}: a COCO file needs 'images' and 'annotations' lists")
    cats = {c.get("id"): c for c in data.get("categories", []) if isinstance(c, dict)}
    images = {}
    for i, im in enumerate(data["images"]):
        if not isinstance(im, dict) or not {"id", "file_name"} <= set(im):
            raise ValueError(f"{path}: images[{i}] needs 'id' and 'file_name'")
        if not _is_id(im["id"]):
            raise ValueError(f"{path}: images[{i}].id is {im['id']!r:.60}, expected a number or a string")
        for key in ("width", "height"):
            if im.get(key) is not None and not (_is_number(im[key]) and 0 <= im[key] <= MAX_SIDE
                                                and float(im[key]).is_integer()):
                raise ValueError(f"{path}: images[{i}].{key} is {im[key]!r:.60}, expected a whole number of pixels "
                                 f"up to {MAX_SIDE}")
        images[im["id"]] = im
    out = []
    for i, a in enumerate(data["annotations"]):
        where = f"{path}: annotations[{i}]"
        if not isinstance(a, dict) or "keypoints" not in a or "image_id" not in a:
            raise ValueError(f"{where} needs 'image_id' and 'keypoints'")
        cat = cats.get(a.get("category_id"))
        if cat is not None and len(cat.get("keypoints", KEYPOINT_NAMES)) != 21:
            raise ValueError(f"{where}: category {cat.get('name')!r} has {len(cat['keypoints'])} keypoints, "
                             f"expected the 21-keypoint hand")
        raw = a["keypoints"]
        if not isinstance(raw, list) or not all(_is_number(x) for x in raw):
            raise ValueError(f"{where}.keypoints is not a flat list of numbers (COCO: [x1, y1, v1, x2, ...])")
        if len(raw) != 63:
            raise ValueError(f"{where}.keypoints has {len(raw)} values, expected 63 (21 × x y v)")
        xyv = np.asarray(raw, np.float64).reshape(21, 3)
        if not np.isin(xyv[:, 2], (0, 1, 2)).all():
            raise ValueError(f"{where}.keypoints: visibility flags must be 0, 1 or 2")
        xy = xyv[xyv[:, 2] > 0, :2]
        if not (np.isfinite(xy).all() and (xy >= -0.5).all() and (xy <= MAX_SIDE).all()):
            raise ValueError(f"{where}.keypoints: a labelled point lies outside 0..{MAX_SIDE} px (or is not finite)")
        if not _is_id(a["image_id"]):
            raise ValueError(f"{where}.image_id is {a['image_id']!r:.60}, expected a number or a string")
        im = images.get(a["image_id"])
        if im is None:
            raise ValueError(f"{where}: image_id {a['image_id']} is not in 'images'")
        v = xyv[:, 2]
        kp = np.where((v > 0)[:, None], xyv[:, :2], np.nan)
        hand = a.get("hand", "right")
        if hand not in HANDS:
            raise ValueError(f"{where}.hand is {hand!r}, expected 'right' or 'left'")
        w = None
        if "weights" in a:
            if not (isinstance(a["weights"], list) and len(a["weights"]) == 21 and all(_is_number(x) and 0 <= x <= 1e3
                                                                                     for x in a["weights"])):
                raise ValueError(f"{where}.weights: expected 21 numbers from 0 to 1000")
            w = np.asarray(a["weights"], np.float64)
        out.append(CocoItem(str(im["file_name"]), int(im.get("width") or 0), int(im.get("height") or 0), kp, v >= 2,
                            hand, w))
    return out
