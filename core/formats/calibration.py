"""Calibration readers and writers: CMU Panoptic JSON, anipose TOML, OpenCV-style JSON/YAML.

Every reader returns a `Rig`; every error names the file and the field that is missing or malformed.
"""

from __future__ import annotations

import json
import re
import tomllib
from pathlib import Path
from typing import Any

import numpy as np

from core.camera import Camera, Rig, matrix_to_rodrigues, rodrigues_to_matrix
from core.formats.atomic import atomic_path, write_json, write_text
from core.formats.json_file import read_json


class CalibrationError(ValueError):
    """A calibration file that cannot be read; the message names the file and the field."""


def _field(path: Path, where: str, mapping: Any, key: str, shape: tuple[int, ...] | None = None,
           optional: bool = False, default: Any = None) -> Any:
    """Fetch mapping[key] as a float array of `shape` (when given), or raise naming file and field."""
    if not isinstance(mapping, dict) or key not in mapping:
        if optional:
            return default
        raise CalibrationError(f"{path}: {where} has no field {key!r}")
    value = mapping[key]
    if shape is None:
        return value
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise CalibrationError(f"{path}: {where} field {key!r} is not numeric: {value!r:.80}") from None
    if arr.size != int(np.prod(shape)):
        raise CalibrationError(f"{path}: {where} field {key!r} has {arr.size} values, expected shape {shape}")
    if not np.all(np.isfinite(arr)):
        raise CalibrationError(f"{path}: {where} field {key!r} has non-finite values")
    return arr.reshape(shape)


def _checked(path: Path, where: str, cam: Camera) -> Camera:
    try:
        cam.validate()
    except ValueError as exc:
        raise CalibrationError(f"{path}: {where}: {exc}") from None
    return cam


def _dist(path: Path, where: str, mapping: dict, key: str) -> np.ndarray:
    raw = _field(path, where, mapping, key, optional=True, default=[0.0] * 5)
    try:
        arr = np.asarray(raw, dtype=np.float64).ravel()
    except (TypeError, ValueError):
        raise CalibrationError(f"{path}: {where} field {key!r} is not numeric") from None
    if arr.size > 5:
        if np.any(arr[5:]):
            raise CalibrationError(f"{path}: {where} field {key!r} has {arr.size} coefficients; "
                                   "only k1 k2 p1 p2 k3 are supported")
        arr = arr[:5]
    if not np.all(np.isfinite(arr)):
        raise CalibrationError(f"{path}: {where} field {key!r} has non-finite values")
    return np.pad(arr, (0, 5 - arr.size))


MAX_IMAGE_SIDE = 100_000  # px


def _size(path: Path, where: str, mapping: dict, key: str) -> tuple[int, int]:
    wh = _field(path, where, mapping, key, shape=(2,))
    return _checked_size(path, where, key, wh[0], wh[1])


def _checked_size(path: Path, where: str, key: str, w: float, h: float) -> tuple[int, int]:
    """(width, height) as whole pixels in 1..MAX_IMAGE_SIDE, or CalibrationError naming the field."""
    if not (w == int(w) and h == int(h) and 1 <= w <= MAX_IMAGE_SIDE and 1 <= h <= MAX_IMAGE_SIDE):
        raise CalibrationError(f"{path}: {where} field {key!r} is {w:g}x{h:g}; an image size is whole pixels, "
                               f"1 to {MAX_IMAGE_SIDE} on each side")
    return int(w), int(h)


def _unique_names(path: Path, cameras: list[Camera]) -> list[Camera]:
    """The cameras, or CalibrationError naming the first name given to two cameras (views are keyed by name) or
    the first name that is not one plain folder name (names become image and export folders: `../../x` must not
    reach outside them)."""
    seen: set[str] = set()
    for cam in cameras:
        if cam.name in ("", ".", "..") or any(c in cam.name for c in "/\\\0") or not cam.name.isprintable():
            raise CalibrationError(f"{path}: camera name {cam.name!r} is not a plain folder name (camera names name "
                                   "image folders: no '/', '\\', '..', control characters such as a newline, or "
                                   "empty names)")
        if cam.name in seen:
            raise CalibrationError(f"{path}: two cameras are named {cam.name!r}; camera names must be unique")
        seen.add(cam.name)
    return cameras


# -- CMU Panoptic -----------------------------------------------------------------------------------------
def read_panoptic(path: str | Path, camera_type: str | None = "hd") -> Rig:
    """Cameras of `calibration_<seq>.json`, in file order, keeping only `camera_type` (None keeps all)."""
    path = Path(path)
    data = _load_json(path)
    cams_raw = _field(path, "top level", data, "cameras")
    if not isinstance(cams_raw, list):
        raise CalibrationError(f"{path}: field 'cameras' is not a list")
    cameras = []
    for i, c in enumerate(cams_raw):
        where = f"cameras[{i}]"
        name = str(_field(path, where, c, "name"))
        where = f"cameras[{i}] ({name})"
        if camera_type is not None and c.get("type", camera_type) != camera_type:
            continue
        w, h = _size(path, where, c, "resolution")
        cam = Camera(K=_field(path, where, c, "K", (3, 3)), R=_field(path, where, c, "R", (3, 3)),
                     t=_field(path, where, c, "t", (3,)), dist=_dist(path, where, c, "distCoef"),
                     width=w, height=h, name=name)
        cameras.append(_checked(path, where, cam))
    if not cameras:
        raise CalibrationError(f"{path}: no cameras" + (f" of type {camera_type!r}" if camera_type else ""))
    return Rig(_unique_names(path, cameras))


def write_panoptic(path: str | Path, rig: Rig | list[Camera], source: str = "mvboot",
                   camera_type: str = "hd") -> None:
    """Write `calibration_<seq>.json`; names of the form PP_NN give panel and node, others get panel 0."""
    cams = []
    for i, cam in enumerate(rig):
        m = re.fullmatch(r"(\d+)_(\d+)", cam.name)
        panel, node = (int(m.group(1)), int(m.group(2))) if m else (0, i)
        cams.append({
            "name": cam.name or f"{panel:02d}_{node:02d}", "type": camera_type,
            "resolution": [cam.width, cam.height], "panel": panel, "node": node,
            "K": cam.K.tolist(), "distCoef": cam.dist.tolist(), "R": cam.R.tolist(),
            "t": cam.t.reshape(3, 1).tolist(),
        })
    write_json(path, {"calibDataSource": source, "cameras": cams}, indent=1)


# -- anipose ----------------------------------------------------------------------------------------------
def _natural_key(name: str) -> list:
    return [int(tok) if tok.isdigit() else tok for tok in re.split(r"(\d+)", name)]


def read_anipose(path: str | Path) -> Rig:
    """Cameras of an anipose `calibration.toml`, in numeric order of their sections (cam_0, cam_1, ..., cam_10)."""
    path = Path(path)
    try:
        data = tomllib.loads(path.read_text())
    except FileNotFoundError:
        raise CalibrationError(f"{path}: file not found") from None
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise CalibrationError(f"{path}: not valid TOML: {exc}") from None
    sections = sorted((k for k, v in data.items() if k != "metadata" and isinstance(v, dict)), key=_natural_key)
    cameras = []
    for key in sections:
        c = data[key]
        where = f"[{key}]"
        w, h = _size(path, where, c, "size")
        cam = Camera(K=_field(path, where, c, "matrix", (3, 3)),
                     R=rodrigues_to_matrix(_field(path, where, c, "rotation", (3,))),
                     t=_field(path, where, c, "translation", (3,)), dist=_dist(path, where, c, "distortions"),
                     width=w, height=h, name=str(c.get("name", key)))
        cameras.append(_checked(path, where, cam))
    if not cameras:
        raise CalibrationError(f"{path}: no camera sections")
    return Rig(_unique_names(path, cameras))


def _toml_value(v: Any) -> str:
    if isinstance(v, str):
        return json.dumps(v)
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (list, tuple, np.ndarray)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    return repr(float(v)) if isinstance(v, (float, np.floating)) else str(int(v))


def write_anipose(path: str | Path, rig: Rig | list[Camera]) -> None:
    """Write an anipose `calibration.toml` (sections cam_0..cam_{V-1})."""
    lines = []
    for i, cam in enumerate(rig):
        lines += [f"[cam_{i}]", f"name = {_toml_value(cam.name or str(i))}",
                  f"size = {_toml_value([cam.width, cam.height])}",
                  f"matrix = {_toml_value(cam.K.tolist())}",
                  f"distortions = {_toml_value(cam.dist.tolist())}",
                  f"rotation = {_toml_value(matrix_to_rodrigues(cam.R).tolist())}",
                  f"translation = {_toml_value(cam.t.tolist())}", ""]
    lines += ["[metadata]", "adjusted = false", "error = 0.0", ""]
    write_text(path, "\n".join(lines))


# -- OpenCV-style JSON / YAML -----------------------------------------------------------------------------
# Layout: {"cameras": [{"name", "image_width", "image_height", "camera_matrix", "distortion_coefficients",
#          "rotation" (3x3 matrix or Rodrigues 3-vector; alias "rvec" / "R"), "translation" (alias "tvec" / "T")}]}
# A file holding a single camera's fields at the top level is read as a one-camera rig.
_ROT_KEYS = ("rotation", "R", "rvec", "rotation_matrix")
_T_KEYS = ("translation", "T", "t", "tvec")


def _opencv_camera(path: Path, where: str, c: dict, default_name: str) -> Camera:
    def first(keys):
        return next((k for k in keys if k in c), None)

    K = _field(path, where, c, "camera_matrix", (3, 3))
    rkey, tkey = first(_ROT_KEYS), first(_T_KEYS)
    if rkey is None:
        R = np.eye(3)
    else:
        r = _field(path, where, c, rkey, None)
        arr = np.asarray(r, dtype=np.float64)
        if arr.size == 9:
            R = _field(path, where, c, rkey, (3, 3))
        elif arr.size == 3:
            R = rodrigues_to_matrix(_field(path, where, c, rkey, (3,)))
        else:
            raise CalibrationError(f"{path}: {where} field {rkey!r} must be a 3x3 matrix or a Rodrigues vector")
    t = np.zeros(3) if tkey is None else _field(path, where, c, tkey, (3,))
    if "image_width" in c or "image_height" in c:
        w, h = _checked_size(path, where, "image_width/image_height", float(_field(path, where, c, "image_width", ())),
                             float(_field(path, where, c, "image_height", ())))
    else:
        w, h = _size(path, where, c, "image_size")
    cam = Camera(K=K, R=R, t=t, dist=_dist(path, where, c, "distortion_coefficients"), width=w, height=h,
                 name=str(c.get("name", default_name)))
    return _checked(path, where, cam)


def _opencv_rig(path: Path, data: Any) -> Rig:
    if isinstance(data, dict) and "cameras" in data:
        items = data["cameras"]
        if isinstance(items, dict):  # YAML map keyed by camera name
            items = [dict(v, name=v.get("name", k)) for k, v in items.items()]
        if not isinstance(items, list) or not items:
            raise CalibrationError(f"{path}: field 'cameras' is empty or not a list")
        return Rig(_unique_names(path, [_opencv_camera(path, f"cameras[{i}]", c, str(i))
                                        for i, c in enumerate(items)]))
    if isinstance(data, dict) and "camera_matrix" in data:
        return Rig([_opencv_camera(path, "top level", data, path.stem)])
    raise CalibrationError(f"{path}: no field 'cameras' or 'camera_matrix'")


def read_opencv(path: str | Path) -> Rig:
    """An OpenCV-style calibration in JSON (.json) or cv::FileStorage YAML (.yml / .yaml)."""
    path = Path(path)
    if path.suffix.lower() == ".json":
        return _opencv_rig(path, _load_json(path))
    return _opencv_rig(path, _read_filestorage(path))


def write_opencv(path: str | Path, rig: Rig | list[Camera]) -> None:
    """Write the OpenCV-style layout; YAML goes through cv::FileStorage so OpenCV programs can read it."""
    path = Path(path)
    cams = [{"name": c.name, "image_width": c.width, "image_height": c.height, "camera_matrix": c.K,
             "distortion_coefficients": c.dist, "rotation": c.R, "translation": c.t} for c in rig]
    if path.suffix.lower() == ".json":
        plain = [{k: (v.tolist() if isinstance(v, np.ndarray) else v) for k, v in c.items()} for c in cams]
        write_json(path, {"cameras": plain}, indent=1)
        return
    import cv2

    with atomic_path(path) as tmp:  # same suffix: FileStorage picks YAML or XML by it
        fs = cv2.FileStorage(str(tmp), cv2.FILE_STORAGE_WRITE)
        try:
            fs.startWriteStruct("cameras", cv2.FILE_NODE_SEQ)
            for c in cams:
                fs.startWriteStruct("", cv2.FILE_NODE_MAP)
                for k, v in c.items():
                    if isinstance(v, np.ndarray):
                        fs.write(k, v.reshape(-1, 1) if v.ndim == 1 else v)
                    else:
                        fs.write(k, v)
                fs.endWriteStruct()
            fs.endWriteStruct()
        finally:
            fs.release()


def _read_filestorage(path: Path) -> Any:
    import cv2

    if not path.exists():
        raise CalibrationError(f"{path}: file not found")
    try:
        fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    except cv2.error as exc:
        raise CalibrationError(f"{path}: not a readable OpenCV YAML/XML file: {exc}") from None
    try:
        if not fs.isOpened():
            raise CalibrationError(f"{path}: not a readable OpenCV YAML/XML file")
        return _node_to_python(fs.root())
    finally:
        fs.release()


def _node_to_python(node) -> Any:
    if node.isMap():
        if set(node.keys()) >= {"rows", "cols", "data"}:  # a matrix written without the opencv-matrix tag
            return np.asarray(_node_to_python(node.getNode("data"))).reshape(
                int(node.getNode("rows").real()), int(node.getNode("cols").real()))
        return {k: _node_to_python(node.getNode(k)) for k in node.keys()}
    if node.isSeq():
        return [_node_to_python(node.at(i)) for i in range(node.size())]
    if node.isString():
        return node.string()
    if node.isInt() or node.isReal():
        return node.real()
    return None


def _load_json(path: Path) -> Any:
    return read_json(path, CalibrationError)


# -- dispatch ---------------------------------------------------------------------------------------------
def load_calibration(path: str | Path) -> Rig:
    """Read any supported calibration, choosing the format from the name and contents."""
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix == ".toml":
        return read_anipose(path)
    if suffix == ".json":
        data = _load_json(path)
        if isinstance(data, dict) and isinstance(data.get("cameras"), list) and data["cameras"] \
                and isinstance(data["cameras"][0], dict) and "distCoef" in data["cameras"][0]:
            return read_panoptic(path, camera_type=None if _all_untyped(data) else "hd")
        return _opencv_rig(path, data)
    if suffix in (".yml", ".yaml", ".xml"):
        return read_opencv(path)
    raise CalibrationError(f"{path}: unknown calibration format (expected .json, .toml, .yml/.yaml)")


def _all_untyped(data: dict) -> bool:
    types = {c.get("type") for c in data["cameras"] if isinstance(c, dict)}
    return "hd" not in types


def save_calibration(path: str | Path, rig: Rig | list[Camera], fmt: str | None = None) -> None:
    """Write `rig` as `fmt` in ('panoptic', 'anipose', 'opencv'), or by file suffix when fmt is None."""
    path = Path(path)
    fmt = fmt or {".toml": "anipose", ".yml": "opencv", ".yaml": "opencv"}.get(path.suffix.lower(), "panoptic")
    {"panoptic": write_panoptic, "anipose": write_anipose, "opencv": write_opencv}[fmt](path, rig)
