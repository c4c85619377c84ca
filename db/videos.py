"""Import synchronized per-camera videos (or image folders) with a calibration as a capture (kind 'videos').

    import_videos(store, "calib.toml", ["cam0.mp4", "cam1.mp4", ...], out_dir="captures/session1",
                  frame_step=2, start=0, end=600, offsets={"cam1": 3})

1. The calibration (Panoptic JSON, anipose TOML, OpenCV JSON/YAML: core.formats.calibration.load_calibration) names the
   cameras; each input's file stem (a video) or folder name (an image folder) must be one of them. Unknown inputs
   are an error listing both sets; calibration cameras without an input are left out of the capture (a warning).
2. Every input is checked before anything is written: it opens, its frame size equals the calibration's, all
   videos have the same frame rate (`allow_fps_mismatch` to override) and, after the per-camera offsets, the same
   number of frames (or `end` is within all of them).
3. Frames `range(start, end, frame_step)` (capture frame n = source frame n + offset[camera]) are decoded and
   written as JPEGs in the Panoptic layout (`hdImgs/{cam}/{cam}_{n:08d}.jpg` plus `calibration_{name}.json`) in a
   temporary folder beside `out_dir`; an unreadable frame stops the import with an error naming camera and frame.
   Optional Panoptic body files (`bodies_dir/body3DScene_{n:08d}.json`) are copied into
   `hdPose3d_stage1_coco19/`.
4. Only when every frame is written is the folder moved into place and registered with `db.panoptic.import_panoptic`
   (one transaction), then marked kind 'videos' with its unit and source metadata. On any error the temporary
   folder is removed and the store is unchanged.

World unit: `unit` ('cm', 'mm' or 'm'); default guessed from the camera distances (Panoptic cm, anipose often mm).
"""

from __future__ import annotations

import json
import re
import shutil
import tempfile
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from core.camera import Rig
from core.formats.calibration import load_calibration, write_panoptic
from core.formats.video import count_frames
from core.progress import Progress
from db.panoptic import BODY_DIR, IMAGE_DIR, CaptureImportError, ImportReport, import_panoptic
from db.store import Store

IMAGE_EXTS = (".jpg", ".jpeg", ".png", ".bmp", ".tif", ".tiff")
UNITS = {"cm": 0.01, "mm": 0.001, "m": 1.0}


class VideoImportError(CaptureImportError):
    """Bad input for a video import; the message names the camera, file and problem."""


@dataclass
class Source:
    name: str  # camera name
    path: Path
    kind: str  # 'video' or 'images'
    frames: int
    fps: float | None
    width: int
    height: int
    files: list[Path] | None = None  # image folders


def _natural(p: Path) -> list:
    return [int(t) if t.isdigit() else t for t in re.split(r"(\d+)", p.name)]


def probe_source(name: str, path: Path) -> Source:
    if path.is_dir():
        files = sorted((p for p in path.iterdir() if p.suffix.lower() in IMAGE_EXTS), key=_natural)
        if not files:
            raise VideoImportError(f"camera {name}: {path} has no images ({', '.join(IMAGE_EXTS)})")
        im = cv2.imread(str(files[0]), cv2.IMREAD_COLOR)
        if im is None:
            raise VideoImportError(f"camera {name}: {files[0]} cannot be decoded")
        return Source(name, path, "images", len(files), None, im.shape[1], im.shape[0], files)
    if not path.is_file():
        raise VideoImportError(f"camera {name}: {path} does not exist")
    cap = cv2.VideoCapture(str(path))
    try:
        if not cap.isOpened():
            raise VideoImportError(f"camera {name}: OpenCV cannot open {path} as a video")
        n = int(cap.get(cv2.CAP_PROP_FRAME_COUNT) or 0)
        fps = float(cap.get(cv2.CAP_PROP_FPS) or 0.0) or None
        w, h = int(cap.get(cv2.CAP_PROP_FRAME_WIDTH)), int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT))
        if n <= 0 or w <= 0 or h <= 0:
            ok, fr = cap.read()
            if not ok:
                raise VideoImportError(f"camera {name}: {path} has no readable frame")
            h, w = fr.shape[:2]
            n = n if n > 0 else count_frames(path)
    finally:
        cap.release()
    return Source(name, path, "video", n, fps, w, h)


def match_cameras(rig: Rig, inputs: Sequence[str | Path], calib: Path) -> list[tuple[int, Path]]:
    """[(view index in the calibration, input path)] by file stem / folder name; VideoImportError listing both sets
    when an input matches no camera (exact names first, then ignoring case)."""
    names = rig.names
    lower = {n.lower(): i for i, n in enumerate(names)}
    out, unknown = [], []
    for p in map(Path, inputs):
        stem = p.name if p.is_dir() else p.stem
        if stem in names:
            out.append((names.index(stem), p))
        elif stem.lower() in lower:
            out.append((lower[stem.lower()], p))
        else:
            unknown.append(stem)
    if unknown:
        raise VideoImportError(f"input(s) {', '.join(unknown)} match no camera of {calib.name}: the calibration has "
                               f"{', '.join(names)}; the inputs are {', '.join(Path(p).stem for p in inputs)} "
                               f"(name each video or folder after its camera)")
    seen: dict[int, Path] = {}
    for v, p in out:
        if v in seen:
            raise VideoImportError(f"camera {names[v]} has two inputs: {seen[v]} and {p}")
        seen[v] = p
    return sorted(out)


def guess_unit(rig: Rig) -> str:
    """'m', 'cm' or 'mm' from the median camera distance to the cameras' centroid."""
    c = rig.centers
    d = float(np.median(np.linalg.norm(c - c.mean(axis=0), axis=1))) if len(rig) > 1 else float(np.linalg.norm(c))
    return "m" if d < 30 else ("cm" if d < 1500 else "mm")


def _safe_name(name: str) -> str:
    if not name or not re.fullmatch(r"[A-Za-z0-9_.\-]+", name) or name in (".", ".."):
        raise VideoImportError(f"camera name {name!r} cannot be a folder name (letters, digits, _ . - only)")
    return name


def import_videos(store: Store, calib: str | Path, inputs: Sequence[str | Path], *, out_dir: str | Path | None = None,
                  name: str | None = None, frame_step: int = 1, start: int = 0, end: int | None = None,
                  offsets: dict[str, int] | None = None, quality: int = 92, unit: str | None = None,
                  allow_fps_mismatch: bool = False, bodies_dir: str | Path | None = None,
                  progress: Progress | None = None,
                  warn: Callable[[str], None] | None = None) -> ImportReport:
    """Extract, write and register a capture (see the module docstring). Returns import_panoptic's report."""
    calib = Path(calib).expanduser()
    rig_all = load_calibration(calib)  # CalibrationError (a ValueError) names the file and field
    if not inputs:
        raise VideoImportError("no videos or image folders given")
    if frame_step < 1:
        raise VideoImportError(f"--frame-step must be at least 1, got {frame_step}")
    if start < 0:
        raise VideoImportError(f"--start must be >= 0, got {start}")
    pairs = match_cameras(rig_all, inputs, calib)
    views = [v for v, _ in pairs]
    for n in rig_all.names:
        _safe_name(n)
    rig = rig_all.subset(views)
    missing = [n for i, n in enumerate(rig_all.names) if i not in views]
    warnings: list[str] = []

    def warning(msg: str) -> None:
        warnings.append(msg)
        if warn:
            warn(msg)

    if missing:
        warning(f"calibration cameras without an input are left out: {', '.join(missing)}")
    offsets = dict(offsets or {})
    bad_off = sorted(set(offsets) - set(rig.names))
    if bad_off:
        raise VideoImportError(f"--offset for unknown camera(s) {', '.join(bad_off)} (cameras: {', '.join(rig.names)})")
    if any(k < 0 for k in offsets.values()):
        raise VideoImportError("offsets must be >= 0 (frame K of that camera is frame 0 of the capture)")

    # -- check every input before writing anything
    sources = [probe_source(rig[i].name, p) for i, (_, p) in enumerate(pairs)]
    for s, cam in zip(sources, rig, strict=True):
        if (s.width, s.height) != (cam.width, cam.height):
            raise VideoImportError(f"camera {cam.name}: {s.path} is {s.width}x{s.height} but {calib.name} says "
                                   f"{cam.width}x{cam.height}")
    rates = {s.name: s.fps for s in sources if s.fps}
    if rates and not allow_fps_mismatch:
        lo, hi = min(rates.values()), max(rates.values())
        if hi - lo > 0.01 * hi:
            raise VideoImportError("videos have different frame rates: " + ", ".join(
                f"{k} {v:.3f} fps" for k, v in rates.items()) + " (resample them, or --allow-fps-mismatch)")
    lengths = {s.name: s.frames - offsets.get(s.name, 0) for s in sources}
    if min(lengths.values()) <= 0:
        raise VideoImportError("offset beyond the end of the video: " + ", ".join(
            f"{k} {v + offsets.get(k, 0)} frames, offset {offsets.get(k, 0)}" for k, v in lengths.items()))
    if len(set(lengths.values())) > 1 and (end is None or end > min(lengths.values())):
        raise VideoImportError("inputs have different lengths after offsets: " + ", ".join(
            f"{k} {v}" for k, v in lengths.items()) + f" frames (pass --end {min(lengths.values())} to keep the "
            f"common part, or fix the offsets)")
    stop = min(lengths.values()) if end is None else min(end, min(lengths.values()))
    numbers = list(range(start, stop, frame_step))
    if not numbers:
        raise VideoImportError(f"no frames in range({start}, {stop}, {frame_step})")
    fps = float(np.median(list(rates.values()))) if rates else None
    unit = unit or guess_unit(rig)
    if unit not in UNITS:
        raise VideoImportError(f"unit {unit!r}: expected one of {', '.join(UNITS)}")

    name = name or (Path(out_dir).expanduser().resolve().name if out_dir else calib.parent.resolve().name) or "videos"
    _safe_name(name)
    out = Path(out_dir).expanduser().resolve() if out_dir else (Path.cwd() / name).resolve()
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise FileExistsError(f"{out} already exists; pick another --out (an import never overwrites a capture)")
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.importing-", dir=out.parent))
    try:
        write_panoptic(tmp / f"calibration_{name}.json", rig, source=str(calib))
        total = len(numbers) * len(sources)
        done = 0
        params = [cv2.IMWRITE_JPEG_QUALITY, int(quality)]
        for s in sources:
            d = tmp / IMAGE_DIR / s.name
            d.mkdir(parents=True)
            off = offsets.get(s.name, 0)
            for n, im in _frames(s, [n + off for n in numbers]):
                target = d / f"{s.name}_{n - off:08d}.jpg"
                if not cv2.imwrite(str(target), im, params):
                    raise VideoImportError(f"camera {s.name}: cannot write {target}")
                done += 1
                if progress and (done % 100 == 0 or done == total):
                    progress("extract frames", done, total)
        if bodies_dir:
            bd = Path(bodies_dir)
            (tmp / BODY_DIR).mkdir()
            for n in numbers:
                src = bd / f"body3DScene_{n:08d}.json"
                if src.is_file():
                    shutil.copy2(src, tmp / BODY_DIR / src.name)
        meta = {"source": "videos", "calibration": str(calib.resolve()), "unit": unit, "fps": fps,
                "frame_step": frame_step, "start": start, "end": stop, "offsets": offsets,
                "inputs": {s.name: str(s.path.resolve()) for s in sources}}
        (tmp / "import.json").write_text(json.dumps(meta, indent=1))
        if out.exists():
            out.rmdir()  # empty (checked above)
        tmp.rename(out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    try:
        with store.transaction():  # the capture is stored as a video capture, or not at all
            report = import_panoptic(store, out, warn=warning)
            store.add_capture(report.name, out, "videos", unit=unit, unit_m=UNITS[unit],
                              calibration_file=f"calibration_{name}.json", meta=meta)
    except BaseException:
        shutil.rmtree(out, ignore_errors=True)
        raise
    report.kind = "videos"
    report.warnings = warnings + [w for w in report.warnings if w not in warnings]
    return report


def _frames(s: Source, wanted: list[int]):
    """Yield (source frame number, BGR image) for the wanted source frames (increasing)."""
    if s.kind == "images":
        for k in wanted:
            if k >= len(s.files):
                raise VideoImportError(f"camera {s.name}: no image for frame {k} in {s.path}")
            im = cv2.imread(str(s.files[k]), cv2.IMREAD_COLOR)
            if im is None:
                raise VideoImportError(f"camera {s.name}: {s.files[k]} (frame {k}) cannot be decoded")
            if im.shape[:2] != (s.height, s.width):
                raise VideoImportError(f"camera {s.name}: {s.files[k]} is {im.shape[1]}x{im.shape[0]}, "
                                       f"expected {s.width}x{s.height}")
            yield k, im
        return
    cap = cv2.VideoCapture(str(s.path))
    try:
        pos = 0
        for k in wanted:
            while pos < k:
                if not cap.grab():
                    raise VideoImportError(f"camera {s.name}: {s.path} ends at frame {pos}, before frame {k} "
                                           f"(the container said {s.frames} frames)")
                pos += 1
            ok, im = cap.read()
            if not ok or im is None:
                raise VideoImportError(f"camera {s.name}: frame {k} of {s.path} cannot be decoded "
                                       f"(the container says {s.frames} frames)")
            pos += 1
            yield k, im
    finally:
        cap.release()
