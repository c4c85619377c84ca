"""OpenPose JSON for hands (the `--write_json` layout of OpenPose 1.7).

One file per frame, `<name>_{frame:012d}_keypoints.json`:

    {"version": 1.3, "people": [{"person_id": [-1], "pose_keypoints_2d": [], "face_keypoints_2d": [],
      "hand_left_keypoints_2d": [x, y, c] × 21 (63 floats), "hand_right_keypoints_2d": [...],
      "pose_keypoints_3d": [], "face_keypoints_3d": [], "hand_left_keypoints_3d": [], "hand_right_keypoints_3d": []}]}

As in OpenPose, a hand that was not detected (or a keypoint with no value) is written as zeros (x = y = c = 0).
`write_sequence_json` writes the same records as one file: {"version": 1.3, "frames": [{"frame": n, "people": [...]}]}.
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from core.formats.atomic import write_json
from core.formats.json_file import read_json

VERSION = 1.3
HAND_KEYS = {"right": "hand_right_keypoints_2d", "left": "hand_left_keypoints_2d"}
EMPTY_KEYS = ("pose_keypoints_2d", "face_keypoints_2d", "pose_keypoints_3d", "face_keypoints_3d",
              "hand_left_keypoints_3d", "hand_right_keypoints_3d")


def _triples(kp: np.ndarray | None, conf: np.ndarray | None) -> list[float]:
    if kp is None:
        return [0.0] * 63
    k = np.asarray(kp, np.float64).reshape(21, 2)
    c = np.ones(21) if conf is None else np.asarray(conf, np.float64).reshape(21)
    ok = np.all(np.isfinite(k), axis=-1) & np.isfinite(c)
    arr = np.where(ok[:, None], np.concatenate([k, c[:, None]], axis=1), 0.0)
    return [round(float(x), 4) for x in arr.ravel()]


def person_record(right: tuple[np.ndarray, np.ndarray] | None = None,
                  left: tuple[np.ndarray, np.ndarray] | None = None, person_id: int = -1) -> dict:
    """One `people[]` entry from (keypoints (21, 2), confidence (21,)) per hand (None: not detected)."""
    rec: dict = {"person_id": [int(person_id)]}
    for k in EMPTY_KEYS[:2]:
        rec[k] = []
    rec["hand_left_keypoints_2d"] = _triples(*(left if left is not None else (None, None)))
    rec["hand_right_keypoints_2d"] = _triples(*(right if right is not None else (None, None)))
    for k in EMPTY_KEYS[2:]:
        rec[k] = []
    return rec


def frame_filename(name: str, frame: int) -> str:
    return f"{name}_{int(frame):012d}_keypoints.json"


def write_frame_json(path: str | Path, people: list[dict]) -> Path:
    path = Path(path)
    write_json(path, {"version": VERSION, "people": people}, separators=(",", ":"))
    return path


def write_sequence_json(path: str | Path, frames: list[int], people_per_frame: list[list[dict]],
                        **meta) -> Path:
    path = Path(path)
    write_json(path, {"version": VERSION, **meta,
                      "frames": [{"frame": int(n), "people": p}
                                 for n, p in zip(frames, people_per_frame, strict=True)]})
    return path


def parse_people(people: list, where: str = "") -> list[dict[str, tuple[np.ndarray, np.ndarray] | None]]:
    """[{'right': (kp (21, 2), conf (21,)) or None, 'left': ...}] from an OpenPose `people` list.

    An all-zero hand is None; a keypoint with x = y = c = 0 is NaN."""
    out = []
    for i, p in enumerate(people):
        hands = {}
        for hand, key in HAND_KEYS.items():
            vals = p.get(key) if isinstance(p, dict) else None
            if not vals:
                hands[hand] = None
                continue
            a = np.asarray(vals, np.float64)
            if a.size != 63:
                raise ValueError(f"{where}people[{i}].{key} has {a.size} values, expected 63 (21 × x y c)")
            a = a.reshape(21, 3)
            if not a.any():
                hands[hand] = None
                continue
            kp = np.where((a[:, 2:] > 0) | (a[:, :2] != 0).any(-1, keepdims=True), a[:, :2], np.nan)
            hands[hand] = (kp, a[:, 2].copy())
        out.append(hands)
    return out


def read_frame_json(path: str | Path) -> list[dict]:
    path = Path(path)
    data = read_json(path, what="readable OpenPose JSON")
    if not isinstance(data, dict) or not isinstance(data.get("people"), list):
        raise ValueError(f"{path}: no 'people' list")
    return parse_people(data["people"], f"{path}: ")


def read_folder(directory: str | Path) -> dict[int, list[dict]]:
    """{frame: parsed people} from every `<name>_{frame:012d}_keypoints.json` in a folder."""
    rx = re.compile(r".*_(\d{12})_keypoints\.json")
    out = {}
    for p in sorted(Path(directory).iterdir()):
        m = rx.fullmatch(p.name)
        if m:
            out[int(m.group(1))] = read_frame_json(p)
    return out
