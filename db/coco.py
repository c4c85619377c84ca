"""Store glue for outside formats: training labels → COCO keypoints (with optional crops), detections → OpenPose
JSON, and COCO keypoint files → T0 manual labels. The pure readers/writers are in core/formats/.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from pathlib import Path

import cv2
import numpy as np

from core.formats.atomic import write_bytes
from core.formats.coco import CocoItem, read_coco, write_coco
from core.skeleton import hand_name
from db.panoptic import CaptureImportError, image_inside, probe_image
from db.store import ROUND_SOURCES, Store

MAX_CROP_SIZE = 4096  # px: a crop side beyond this is a typo (100000 px would take 28 GiB per crop)


def bootstrap_rounds(store: Store) -> list[int]:
    """Round indices that have standing labels of their own (bootstrap or corrected)."""
    return sorted({int(lb["round_index"]) for lb in store.status()["labels"]
                   if lb["source"] in ROUND_SOURCES and lb["round_index"] is not None and not lb["superseded"]})


def export_training_coco(store: Store, out_dir: str | Path, *, rounds: Sequence[int] | None = None,
                         manual: bool = True, crops: bool = False, crop_scale: float = 2.2,
                         crop_size: int | None = 256, capture_ids: Sequence[int] | None = None) -> dict:
    """Write `out_dir/annotations.json` of the store's training labels (T0 and the given bootstrap rounds; default
    every round with labels). Without crops `file_name` is the absolute image path; with crops each label's square
    (crop_scale × its keypoints' larger side, resized to crop_size px, None keeps the native size) is written to
    `out_dir/images/{label_id:08d}.jpg` and the keypoints are in crop pixels. Returns counts."""
    from core.crop import crop_images, crop_matrices, image_to_crop, training_boxes

    check_crop_size(crop_size)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    rounds = bootstrap_rounds(store) if rounds is None else list(rounds)
    labels = store.training_labels(rounds=rounds, manual=manual, capture_ids=capture_ids)
    items = []
    skipped = 0
    if crops:
        (out / "images").mkdir(exist_ok=True)
    for i in range(len(labels.label_ids)):
        kp = np.where((labels.weight[i] > 0)[:, None], labels.keypoints[i].astype(np.float64), np.nan)
        hand = hand_name(labels.hands[i])
        if not np.isfinite(kp).any():
            skipped += 1
            continue
        w, h = (int(x) for x in labels.sizes[i])
        name = labels.paths[i]
        if crops:
            im = cv2.imread(labels.paths[i], cv2.IMREAD_COLOR)
            if im is None:
                skipped += 1
                continue
            box = training_boxes(kp[None], scale=crop_scale)
            size = int(crop_size or min(MAX_CROP_SIZE, max(8, round(box[0, 2]))))
            M = crop_matrices(box, size)
            crop = crop_images([im], M, size)[0]
            kp = image_to_crop(kp[None], M)[0]
            name = f"images/{int(labels.label_ids[i]):08d}.jpg"
            write_bytes(out / name, _jpeg(crop))
            w = h = size
        items.append(CocoItem(name, w, h, kp, labels.visible[i].astype(bool), hand, labels.weight[i]))
    info = {"description": "mvboot training labels", "rounds": rounds, "manual": manual, "crops": crops}
    write_coco(out / "annotations.json", items, info)
    return {"annotations": len(items), "images": len({it.file_name for it in items}), "skipped": skipped,
            "rounds": rounds, "path": str(out / "annotations.json")}


def check_crop_size(crop_size: int | None) -> None:
    """ValueError naming --crop-size unless it is None (native size) or 8..MAX_CROP_SIZE px."""
    if crop_size is not None and not 8 <= int(crop_size) <= MAX_CROP_SIZE:
        raise ValueError(f"--crop-size {crop_size}: must be 0 (native size) or 8 to {MAX_CROP_SIZE} px")


def _jpeg(image_bgr: np.ndarray) -> bytes:
    ok, enc = cv2.imencode(".jpg", image_bgr, [cv2.IMWRITE_JPEG_QUALITY, 95])
    if not ok:
        raise ValueError(f"cannot encode a {image_bgr.shape} crop as JPEG")
    return enc.tobytes()


def export_detections_openpose(store: Store, model_id: int, capture_id: int, out_dir: str | Path) -> dict:
    """OpenPose per-frame JSON of a model's stored detections: `out_dir/{camera}/{camera}_{frame:012d}_keypoints.json`
    with both hands (zeros where a hand has no detection). Returns counts."""
    from core.formats.openpose import frame_filename, person_record, write_frame_json

    out = Path(out_dir)
    dets = [store.get_detections(capture_id, model_id, hand=h) for h in (0, 1)]
    grid = store.image_grid(capture_id)
    files = 0
    for v, cam in enumerate(grid.camera_names):
        d = out / cam
        d.mkdir(parents=True, exist_ok=True)
        for f, n in enumerate(dets[0].frame_numbers):
            hands = [(det.keypoints[f, v], det.confidence[f, v]) if det.found[f, v] else None for det in dets]
            if hands[0] is None and hands[1] is None and grid.image_ids[f, v] < 0:
                continue
            write_frame_json(d / frame_filename(cam, int(n)), [person_record(right=hands[0], left=hands[1])])
            files += 1
    return {"files": files, "detections": int(sum(det.found.sum() for det in dets)), "path": str(out)}


def import_coco(store: Store, path: str | Path, *, images_dir: str | Path | None = None, created_by: str = "import",
                warn: Callable[[str], None] | None = None) -> str:
    """A COCO keypoints file's annotations as T0 (manual) labels on a 'singles' capture rooted at `images_dir`
    (default: the file's folder). Flags: 0 → weight 0; 1 → labelled, not visible; 2 → labelled and visible.
    One transaction; rerunning adds nothing new."""
    path = Path(path).expanduser().resolve()
    try:
        items = read_coco(path)
    except ValueError as exc:
        raise CaptureImportError(str(exc)) from None
    if not items:
        raise CaptureImportError(f"{path}: no annotations")
    root = Path(images_dir).expanduser().resolve() if images_dir else path.parent
    # one image row per (file, hand): the store keys labels by image, person, hand
    per_image: dict[str, int] = {}
    rel, checks = [], []
    for it in items:
        if it.file_name in per_image:
            continue
        image_inside(path, "an image's file_name", it.file_name, absolute_ok=True)
        per_image[it.file_name] = len(rel)
        status, w, h, msg = probe_image(root / it.file_name)
        if status == "ok" and it.width and it.height and (w, h) != (it.width, it.height):
            status, msg = "size_mismatch", f"image is {w}x{h} but {path.name} says {it.width}x{it.height}"
        rel.append(it.file_name)
        checks.append((status, w, h, msg))
    seen = set()
    for it in items:
        key = (it.file_name, it.hand)
        if key in seen:
            raise CaptureImportError(f"{path}: two {it.hand} hands on {it.file_name} (one hand per side per image)")
        seen.add(key)
    bad = [(r, c[3]) for r, c in zip(rel, checks, strict=True) if c[0] != "ok"]
    if bad and warn:
        warn(f"{len(bad)} of {len(rel)} images are not usable (first: {bad[0][0]}: {bad[0][1]})")
    kp = np.stack([np.where(np.isfinite(it.keypoints), it.keypoints, 0.0) for it in items]).astype(np.float32)
    lab = np.stack([np.isfinite(it.keypoints).all(-1) for it in items])
    weight = np.stack([lab[i] * (1.0 if it.weight is None else np.clip(it.weight, 0, None))
                       for i, it in enumerate(items)]).astype(np.float32)
    vis = np.stack([it.visible for it in items]) & lab
    with store.transaction():  # all of it or nothing
        cap = store.add_capture(path.stem, root, "singles", unit="cm", unit_m=0.01, meta={"coco": str(path)})
        ids = store.add_images(cap.id, rel, widths=[c[1] for c in checks], heights=[c[2] for c in checks],
                               statuses=[c[0] for c in checks], messages=[c[3] for c in checks])
        img = [ids[per_image[it.file_name]] for it in items]
        labels = store.add_labels(img, kp, weight, vis, source="manual", created_by=created_by,
                                  hands=[it.hand for it in items], persons=0)
        cap_id = cap.id
    return (f"capture {cap_id} {path.stem!r} (singles, from COCO): {len(ids)} images ({len(bad)} not usable), "
            f"{len(set(labels))} standing manual labels")
