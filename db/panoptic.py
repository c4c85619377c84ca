"""Import a CMU Panoptic capture directory (or a core/synth capture in the same layout) into the store.

Layout (the Panoptic toolbox's, https://github.com/CMU-Perceptual-Computing-Lab/panoptic-toolbox; docs/conventions.md):
    calibration_<seq>.json
    hdImgs/{PP_NN}/{PP_NN}_{frame:08d}.jpg
    hdHand3d/handRecon3D_hd{frame:08d}.json               (optional)
    hdPose3d_stage1_coco19/body3DScene_{frame:08d}.json   (optional)
    gt/hands2d.npz, gt/hands3d.npz, meta.json             (synthetic captures)

Everything is read and checked first (no pixels are decoded: a cheap header/trailer check per image), then
written in one transaction, so a bad file or a kill leaves the store as it was. Re-importing upserts:
nothing is duplicated, image status is re-checked, a changed calibration is refused.
"""

from __future__ import annotations

import os
import re
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from core.camera import Rig
from core.formats.calibration import CalibrationError, read_panoptic
from core.formats.images import ImageFileError, probe_image_bytes, read_image_file
from core.formats.json_file import read_json
from core.progress import Progress
from db.models import P
from db.store import Store

IMAGE_DIR = "hdImgs"
HAND_DIR = "hdHand3d"
BODY_DIR = "hdPose3d_stage1_coco19"
HANDS = {"right_hand": 0, "left_hand": 1}


class CaptureImportError(ValueError):
    """Bad input in a capture directory; the message names the file and the problem."""


@dataclass
class ImportReport:
    capture_id: int
    name: str
    kind: str
    cameras: int
    frames: int
    images: int
    images_by_status: dict[str, int]
    hands3d: int
    bodies3d: int
    hands2d_gt: int
    new_frames: int
    new_images: int
    warnings: list[str] = field(default_factory=list)

    def summary(self) -> str:
        st = ", ".join(f"{k} {v}" for k, v in sorted(self.images_by_status.items()))
        return (f"capture {self.capture_id} {self.name!r} ({self.kind}): {self.cameras} cameras, {self.frames} frames "
                f"({self.new_frames} new), {self.images} images ({self.new_images} new; {st}), "
                f"{self.hands3d} 3D hands, {self.bodies3d} bodies, {self.hands2d_gt} 2D ground-truth hands")


# -- cheap image checks -----------------------------------------------------------------------------------
def probe_image(path: Path) -> tuple[str, int | None, int | None, str | None]:
    """(status, width, height, message) from the file's structure, without decoding pixels
    (`core.formats.images.probe_image_bytes`)."""
    try:
        data = read_image_file(path)  # a regular file of bounded size only: a FIFO or /dev/zero is never read
    except ImageFileError as exc:
        return exc.status, None, None, str(exc).removeprefix(f"{path}: ")
    return probe_image_bytes(data)


def image_inside(source: Path, where: str, name: Any, *, absolute_ok: bool = False) -> str:
    """`name`, an image path a label file gives relative to its images folder, if it stays inside that folder;
    else CaptureImportError naming `source` and `where` (a label file must not reach `../../etc/passwd`). An
    absolute path is refused too unless `absolute_ok` (formats that write absolute paths, as COCO export does)."""
    text = str(name)
    norm = os.path.normpath(text) if text else ""
    if not absolute_ok and os.path.isabs(text):
        raise CaptureImportError(f"{source}: {where} is {text!r:.80}, an absolute path; image paths are relative "
                                 "to the images folder")
    if not text or "\0" in text or (not os.path.isabs(text) and (norm == ".." or norm.startswith(".." + os.sep))):
        raise CaptureImportError(f"{source}: {where} is {text!r:.80}, which points outside the images folder")
    return text


# -- reading ----------------------------------------------------------------------------------------------
def _whole_number(path: Path, where: str, value: Any) -> int:
    """An id field as an int (7, 7.0 or "7"), or CaptureImportError naming the file and the field."""
    if isinstance(value, bool) or not isinstance(value, (int, float, str)):
        raise CaptureImportError(f"{path}: {where} is {value!r:.40}, expected a whole number")
    try:
        number = float(value)
    except ValueError:
        raise CaptureImportError(f"{path}: {where} is {value!r:.40}, expected a whole number") from None
    if not number.is_integer() or abs(number) > 2**62:
        raise CaptureImportError(f"{path}: {where} is {value!r:.40}, expected a whole number")
    return int(number)


def _numbered(directory: Path, pattern: str) -> dict[int, Path]:
    rx = re.compile(pattern)
    out = {}
    if directory.is_dir():
        for p in directory.iterdir():
            m = rx.fullmatch(p.name)
            if m:
                out[int(m.group(1))] = p
    return out


def _floats(path: Path, where: str, value: Any, n: int) -> np.ndarray:
    try:
        arr = np.asarray(value, dtype=np.float64).ravel()
    except (TypeError, ValueError):
        raise CaptureImportError(f"{path}: {where} is not a list of numbers") from None
    if arr.size != n:
        raise CaptureImportError(f"{path}: {where} has {arr.size} values, expected {n}")
    return arr


def read_hand_file(path: Path) -> list[dict[str, Any]]:
    """[{person, hand, points (21, 3), score (21,), reproj_error (21,), extra}] of one handRecon3D file."""
    data = read_json(path, CaptureImportError)
    people = data.get("people") if isinstance(data, dict) else None
    if not isinstance(people, list):
        raise CaptureImportError(f"{path}: no 'people' list at the top level")
    out = []
    for i, person in enumerate(people):
        if not isinstance(person, dict) or "id" not in person:
            raise CaptureImportError(f"{path}: people[{i}] has no 'id'")
        pid = _whole_number(path, f"people[{i}].id", person["id"])
        for key, hand in HANDS.items():
            h = person.get(key)
            if h is None:
                continue
            where = f"people[{i}].{key}"
            if not isinstance(h, dict) or "landmarks" not in h:
                raise CaptureImportError(f"{path}: {where} has no 'landmarks'")
            pts = _floats(path, f"{where}.landmarks", h["landmarks"], 3 * P).reshape(P, 3)
            score = _floats(path, f"{where}.averageScore", h["averageScore"], P) if "averageScore" in h else None
            err = (_floats(path, f"{where}.averageReproError", h["averageReproError"], P)
                   if "averageReproError" in h else None)
            extra = {k: v for k, v in h.items() if k in ("visibility", "validity")}
            out.append({"person": pid, "hand": hand, "points": pts, "score": score, "reproj_error": err,
                        "extra": extra})
    return out


def read_body_file(path: Path) -> list[tuple[int, np.ndarray]]:
    """[(body id, joints (19, 4))] of one body3DScene file."""
    data = read_json(path, CaptureImportError)
    bodies = data.get("bodies") if isinstance(data, dict) else None
    if not isinstance(bodies, list):
        raise CaptureImportError(f"{path}: no 'bodies' list at the top level")
    out = []
    for i, b in enumerate(bodies):
        if not isinstance(b, dict) or "joints19" not in b:
            raise CaptureImportError(f"{path}: bodies[{i}] has no 'joints19'")
        joints = _floats(path, f"bodies[{i}].joints19", b["joints19"], 76).reshape(19, 4)
        out.append((_whole_number(path, f"bodies[{i}].id", b.get("id", i)), joints))
    return out


def _npz(path: Path, keys: tuple[str, ...]) -> dict[str, np.ndarray]:
    try:
        with np.load(path, allow_pickle=False) as z:
            missing = [k for k in keys if k not in z.files]
            if missing:
                raise CaptureImportError(f"{path}: missing arrays {missing}")
            return {k: z[k] for k in z.files}
    except (OSError, ValueError) as exc:
        raise CaptureImportError(f"{path}: not a readable .npz file: {exc}") from None


# -- import -----------------------------------------------------------------------------------------------
def find_calibration(root: Path) -> Path:
    found = sorted(root.glob("calibration_*.json"))
    if not found:
        raise CaptureImportError(f"{root}: no calibration_<sequence>.json file")
    if len(found) > 1:
        raise CaptureImportError(f"{root}: several calibration files ({', '.join(p.name for p in found)}); keep one")
    return found[0]


def _requested_frames(root: Path, found: set[int], frames, warning: Callable[[str], None]) -> set[int]:
    """The found frame numbers that `frames` (a range or any container) asks for. Only membership is tested, so a
    range of 10^12 frames costs nothing; one reaching past the capture is imported as far as the capture goes."""
    lo, hi = min(found), max(found)
    chosen = {n for n in found if n in frames}
    if not chosen:
        raise CaptureImportError(f"{root}: none of the requested frames exist (the capture has {len(found)} "
                                 f"frames, numbered {lo} to {hi})")
    if isinstance(frames, range) and len(frames) and (frames[0] < lo or frames[-1] > hi):
        warning(f"{root}: the requested frames {frames.start}:{frames.stop} reach past the capture's frames "
                f"{lo} to {hi}; {len(chosen)} frames imported")
    return chosen


def import_panoptic(store: Store, directory: str | Path, *, frames: range | None = None,
                    progress: Progress | None = None,
                    warn: Callable[[str], None] | None = None) -> ImportReport:
    """Import (or re-import) a capture directory into `store`; returns what is now stored for it.

    frames: only these frame numbers (default all found). progress("check images", done, total) is called while
    images are checked. Raises CaptureImportError / CalibrationError (both ValueError) naming the bad file;
    nothing is written then."""
    root = Path(directory).expanduser().resolve()
    if not root.is_dir():
        raise CaptureImportError(f"{root}: not a directory")
    calib = find_calibration(root)
    seq = calib.stem[len("calibration_"):] or root.name
    try:
        rig = read_panoptic(calib)
    except CalibrationError as exc:
        raise CaptureImportError(str(exc)) from None
    warnings: list[str] = []

    def warning(msg: str) -> None:
        warnings.append(msg)
        if warn:
            warn(msg)

    # images: frame numbers per camera folder
    img_dir = root / IMAGE_DIR
    per_cam: list[dict[int, Path]] = []
    no_folder = []
    for cam in rig:
        files = _numbered(img_dir / cam.name, re.escape(cam.name) + r"_(\d{8})\.(?:jpg|jpeg|png)")
        if not (img_dir / cam.name).is_dir():
            no_folder.append(cam.name)
        per_cam.append(files)
    if no_folder and len(no_folder) < len(rig):
        warning(f"{img_dir}: no image folder for camera(s) {', '.join(no_folder[:8])}"
                f"{' ...' if len(no_folder) > 8 else ''}; their images are recorded missing")
    if img_dir.is_dir():
        extra = sorted(p.name for p in img_dir.iterdir() if p.is_dir() and p.name not in set(rig.names))
        if extra:
            warning(f"{img_dir}: folders without an hd camera in {calib.name} ignored: {', '.join(extra[:5])}")
    hand_files = _numbered(root / HAND_DIR, r"handRecon3D_hd(\d{8})\.json")
    body_files = _numbered(root / BODY_DIR, r"body3DScene_(\d{8})\.json")

    # synthetic ground truth
    gt_dir = root / "gt"
    kind = "synthetic" if gt_dir.is_dir() else "panoptic"
    meta: dict[str, Any] = {}
    if (root / "meta.json").is_file():
        meta = read_json(root / "meta.json", CaptureImportError)
        if not isinstance(meta, dict):
            raise CaptureImportError(f"{root / 'meta.json'}: not a JSON object")
    gt2d = gt3d = None
    if (gt_dir / "hands2d.npz").is_file():
        gt2d = _npz(gt_dir / "hands2d.npz", ("points2d", "visible", "in_image", "frames", "camera_names"))
    if (gt_dir / "hands3d.npz").is_file():
        gt3d = _npz(gt_dir / "hands3d.npz", ("points3d", "frames"))

    numbers = set().union(*[set(c) for c in per_cam])
    if not numbers:
        numbers = set(hand_files) | (set(int(f) for f in gt3d["frames"]) if gt3d is not None else set())
        if not numbers:
            raise CaptureImportError(f"{img_dir}: no images named {{PP_NN}}/{{PP_NN}}_{{frame:08d}}.jpg for the "
                                     f"cameras of {calib.name} ({', '.join(rig.names[:3])}, ...)")
        warning(f"{img_dir}: no images; frames taken from the 3D files, every image recorded missing")
    if frames is not None:
        numbers = _requested_frames(root, numbers, frames, warning)
    numbers_sorted = sorted(numbers)

    # check images (header only)
    total = len(numbers_sorted) * len(rig)
    checked = []  # (frame number, view, rel path, status, w, h, message)
    done = 0
    for v, cam in enumerate(rig):
        for n in numbers_sorted:
            p = per_cam[v].get(n, img_dir / cam.name / f"{cam.name}_{n:08d}.jpg")
            status, w, h, msg = probe_image(p)
            if status == "ok" and (w, h) != (cam.width, cam.height) and cam.width and cam.height:
                status, msg = "size_mismatch", f"image is {w}x{h} but {calib.name} says {cam.width}x{cam.height}"
            checked.append((n, v, str(p.relative_to(root)), status, w, h, msg))
            done += 1
            if progress and (done % 200 == 0 or done == total):
                progress("check images", done, total)
    bad = [c for c in checked if c[3] != "ok"]
    if bad:
        warning(f"{len(bad)} of {len(checked)} images are not usable (first: {bad[0][2]}: {bad[0][6]})")

    hands = {n: read_hand_file(hand_files[n]) for n in numbers_sorted if n in hand_files}
    bodies = {n: read_body_file(body_files[n]) for n in numbers_sorted if n in body_files}
    gt2d_rows = _gt2d_rows(gt_dir / "hands2d.npz", gt2d, rig, numbers) if gt2d is not None else []
    gt3d_rows = _gt3d_rows(gt_dir / "hands3d.npz", gt3d, numbers) if gt3d is not None else []

    unit = str(meta.get("unit", "cm")) if kind == "synthetic" else "cm"
    unit_m = {"cm": 0.01, "mm": 0.001, "m": 1.0}.get(unit, 0.01)
    with store.transaction():  # all of it or nothing
        cap = store.add_capture(seq, root, kind, unit=unit, unit_m=unit_m, calibration_file=calib.name,
                                meta=meta or None)
        try:
            cam_ids = store.set_cameras(cap.id, rig)
        except ValueError as exc:
            raise CaptureImportError(f"{calib}: {exc}") from None
        frames_before, images_before = store.count_frames_and_images(cap.id)
        frame_of = store.add_frames(cap.id, numbers_sorted)
        image_ids = store.add_images(cap.id, [c[2] for c in checked], frame_ids=[frame_of[c[0]] for c in checked],
                                     camera_ids=[cam_ids[c[1]] for c in checked], widths=[c[4] for c in checked],
                                     heights=[c[5] for c in checked], statuses=[c[3] for c in checked],
                                     messages=[c[6] for c in checked])
        image_of = {(c[0], c[1]): i for c, i in zip(checked, image_ids, strict=True)}
        h3 = [(n, r) for n, rs in hands.items() for r in rs]
        _write_hands3d(store, [(frame_of[n], r, "panoptic") for n, r in h3] +
                       [(frame_of[n], r, "synthetic") for n, r in gt3d_rows])
        _write_bodies(store, [(frame_of[n], bid, j) for n, bs in bodies.items() for bid, j in bs])
        _write_gt2d(store, gt2d_rows, image_of)
        frames_after, images_after = store.count_frames_and_images(cap.id)
        report_ids = (cap.id, cap.name)
    st = store.status()
    info = next(c for c in st["captures"] if c["id"] == report_ids[0])
    return ImportReport(capture_id=report_ids[0], name=report_ids[1], kind=kind, cameras=info["cameras"],
                        frames=info["frames"], images=info["images"], images_by_status=info["images_by_status"],
                        hands3d=info["hands3d"], bodies3d=info["bodies3d"], hands2d_gt=info["hands2d_gt"],
                        new_frames=frames_after - frames_before, new_images=images_after - images_before,
                        warnings=warnings)


def _write_hands3d(store: Store, rows: list[tuple[int, dict[str, Any], str]]) -> None:
    """(frame id, hand record, source) rows into the store's 3D hands."""
    if not rows:
        return
    store.add_hands3d([fid for fid, _, _ in rows], np.stack([r["points"] for _, r, _ in rows]),
                      sources=[src for _, _, src in rows], hands=[r["hand"] for _, r, _ in rows],
                      persons=[r["person"] for _, r, _ in rows], scores=[r["score"] for _, r, _ in rows],
                      reproj_errors=[r["reproj_error"] for _, r, _ in rows],
                      extras=[r.get("extra", {}) for _, r, _ in rows])


def _write_bodies(store: Store, rows: list[tuple[int, int, np.ndarray]]) -> None:
    """(frame id, body id, joints (19, 4)) rows into the store's bodies."""
    if rows:
        store.add_bodies([r[0] for r in rows], [r[1] for r in rows], np.stack([r[2] for r in rows]))


def _write_gt2d(store: Store, rows: list[dict[str, Any]], image_of: dict[tuple[int, int], int]) -> None:
    """Synthetic 2D truth rows (keyed by frame number and view) onto their images."""
    if not rows:
        return
    col = lambda k: [r[k] for r in rows]  # noqa: E731
    store.add_gt_hands2d([image_of[(r["frame"], r["view"])] for r in rows], col("hand"), np.stack(col("points")),
                         np.stack(col("visible")), np.stack(col("in_image")), azimuth_deg=col("azimuth_deg"),
                         elevation_deg=col("elevation_deg"), hand_size_px=col("hand_size_px"))


def _gt3d_rows(path: Path, gt: dict[str, np.ndarray], numbers: set[int]) -> list[tuple[int, dict[str, Any]]]:
    pts, fr = np.asarray(gt["points3d"], dtype=np.float64), np.asarray(gt["frames"]).astype(np.int64)
    if pts.ndim != 4 or pts.shape[1:] != (2, P, 3) or pts.shape[0] != fr.shape[0]:
        raise CaptureImportError(f"{path}: points3d has shape {pts.shape}, expected (F, 2, 21, 3) with F = {len(fr)}")
    out = []
    for i, n in enumerate(fr):
        if int(n) not in numbers:
            continue
        for hand in (0, 1):
            if np.isfinite(pts[i, hand]).any():
                out.append((int(n), {"person": 0, "hand": hand, "points": pts[i, hand], "score": None,
                                     "reproj_error": None}))
    return out


def _gt2d_rows(path: Path, gt: dict[str, np.ndarray], rig: Rig, numbers: set[int]) -> list[dict[str, Any]]:
    pts = np.asarray(gt["points2d"], dtype=np.float32)
    fr = np.asarray(gt["frames"]).astype(np.int64)
    names = [str(x) for x in np.asarray(gt["camera_names"]).ravel()]
    F, V = len(fr), len(names)
    if pts.shape != (F, V, 2, P, 2):
        raise CaptureImportError(f"{path}: points2d has shape {pts.shape}, expected {(F, V, 2, P, 2)}")
    vis = np.asarray(gt["visible"], dtype=bool)
    inim = np.asarray(gt["in_image"], dtype=bool)
    for key, arr in (("visible", vis), ("in_image", inim)):
        if arr.shape != (F, V, 2, P):
            raise CaptureImportError(f"{path}: {key} has shape {arr.shape}, expected {(F, V, 2, P)}")
    az = np.asarray(gt.get("azimuth_deg", np.full((F, V, 2), np.nan)), dtype=np.float64)
    el = np.asarray(gt.get("elevation_deg", np.full((F, V, 2), np.nan)), dtype=np.float64)
    hs = np.asarray(gt.get("hand_size_px", np.full((F, V, 2), np.nan)), dtype=np.float64)
    view_of = {n: i for i, n in enumerate(rig.names)}
    unknown = [n for n in names if n not in view_of]
    if unknown:
        raise CaptureImportError(f"{path}: camera_names {unknown[:3]} are not in the calibration")
    out = []
    for fi, n in enumerate(fr):
        if int(n) not in numbers:
            continue
        for vi, name in enumerate(names):
            for hand in (0, 1):
                if not np.isfinite(pts[fi, vi, hand]).any():
                    continue
                out.append({"frame": int(n), "view": view_of[name], "hand": hand, "points": pts[fi, vi, hand],
                            "visible": vis[fi, vi, hand], "in_image": inim[fi, vi, hand],
                            "azimuth_deg": _f(az[fi, vi, hand]) if az.shape == (F, V, 2) else None,
                            "elevation_deg": _f(el[fi, vi, hand]) if el.shape == (F, V, 2) else None,
                            "hand_size_px": _f(hs[fi, vi, hand]) if hs.shape == (F, V, 2) else None})
    return out


def _f(x: float) -> float | None:
    return float(x) if np.isfinite(x) else None
