"""MediaPipe's hand landmark model as an optional initial detector d0, run in a separate Python environment.

mediapipe 0.10.21 (the last release with the `.tflite` files) pins numpy < 2, so it cannot live in the main
environment. `MediaPipeDetector(python)` starts `bench/mediapipe_detect.py --serve` under that interpreter (e.g.
/work/mpenv/bin/python) on first use and talks JSON lines to it; crops are passed as one `.npy` file per call.

`detect(images, boxes, hands)` has the `core.detector.Detector` signature. Per box:
1. crops of `scales` × the box (default 0.5: our boxes are 2.2 × the hand size, MediaPipe's landmark ROI is about
   1.1 × — the palm box scaled 2.6) at 0°, 90°, 180° and 270° (the landmark model expects the fingers up; MediaPipe's
   own ROI is rotated by the palm detector, which we do not run); the crop with the highest hand presence wins;
2. (`refine`, default on) a second pass re-centred on those landmarks and rotated so wrist → middle MCP points up
   (as MediaPipe's tracking ROI does), kept when its presence is not lower.
Keypoints are mapped back with the exact crop maps of `core.crop`. MediaPipe gives no per-keypoint confidence: every
keypoint gets the hand presence score. Left hands are not mirrored (the model handles both sides).

Measured on 136 ground-truth views of a synthetic dome10 capture (test boxes 2.2 × hand length, centred), PCK@0.2
easy / hard: upright crop of the whole box 0.34 / 0.37; 4 rotations 0.60 / 0.54; scale 0.5 + 4 rotations
0.94 / 0.81; + refine 0.93 / 0.82 (boxes shifted by 0.25 hand length: 0.60 / 0.53 without refine, 0.69 / 0.62 with).
"""

from __future__ import annotations

import atexit
import json
import os
import subprocess
import tempfile
import threading
from pathlib import Path

import numpy as np

from core.crop import check_boxes, crop_images, crop_matrices, crop_to_image

SIZE = 224
ADAPTER = Path(__file__).resolve().parents[1] / "bench" / "mediapipe_detect.py"
DEFAULT_PYTHON = os.environ.get("MVBOOT_MEDIAPIPE_PYTHON", "/work/mpenv/bin/python")


class MediaPipeError(RuntimeError):
    """The MediaPipe environment is missing or its adapter failed; the message says what to do."""


class MediaPipeDetector:
    num_keypoints = 21
    input_size = SIZE

    def __init__(self, python: str | Path = DEFAULT_PYTHON, *, variant: str = "full", refine: bool = True,
                 rotations: tuple[float, ...] = (0.0, 90.0, 180.0, 270.0), scales: tuple[float, ...] = (0.5,)):
        self.python = str(python)
        self.variant = variant
        self.refine = refine
        self.rotations = tuple(rotations)
        self.scales = tuple(scales)
        self.source = f"mediapipe:{self.python}"
        self._proc: subprocess.Popen | None = None
        self._lock = threading.Lock()
        self._tmp = tempfile.TemporaryDirectory(prefix="mvboot-mediapipe-")
        atexit.register(self.close)

    @classmethod
    def from_spec(cls, spec: str) -> MediaPipeDetector:
        """'mediapipe', 'mediapipe:/path/to/python' or 'mediapipe-lite:/path/to/python'."""
        head, _, python = spec.partition(":")
        if head not in ("mediapipe", "mediapipe-lite"):
            raise ValueError(f"{spec!r}: expected mediapipe[:PYTHON] or mediapipe-lite[:PYTHON]")
        return cls(python or DEFAULT_PYTHON, variant="lite" if head.endswith("lite") else "full")

    # -- the subprocess ------------------------------------------------------------------------------------------
    def _start(self) -> subprocess.Popen:
        if self._proc is not None and self._proc.poll() is None:
            return self._proc
        if not Path(self.python).exists():
            raise MediaPipeError(f"{self.python}: no such interpreter; create the environment with "
                                 f"`python3 -m venv /work/mpenv && /work/mpenv/bin/pip install mediapipe==0.10.21`")
        args = [self.python, str(ADAPTER), "--serve"] + (["--lite"] if self.variant == "lite" else [])
        log = open(Path(self._tmp.name) / "adapter.log", "wb")  # noqa: SIM115 - lives as long as the process
        self._proc = subprocess.Popen(args, stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=log, text=True,
                                      bufsize=1)
        line = self._proc.stdout.readline()
        if not line or not json.loads(line).get("ready"):
            err = (Path(self._tmp.name) / "adapter.log").read_text(errors="replace")[-800:]
            self.close()
            raise MediaPipeError(f"the MediaPipe adapter did not start under {self.python}: {err}")
        return self._proc

    def run_crops(self, crops: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Landmarks (N, 21, 2) in crop pixels, presence (N,) and right-handedness (N,) for RGB crops (N, S, S, 3)."""
        n = len(crops)
        if n == 0:
            return np.zeros((0, 21, 2)), np.zeros(0), np.zeros(0)
        with self._lock:
            proc = self._start()
            path = Path(self._tmp.name) / "crops.npy"
            np.save(path, np.ascontiguousarray(crops, dtype=np.uint8))
            proc.stdin.write(json.dumps({"crops": str(path)}) + "\n")
            proc.stdin.flush()
            line = proc.stdout.readline()
        if not line:
            raise MediaPipeError("the MediaPipe adapter exited: "
                                 + (Path(self._tmp.name) / "adapter.log").read_text(errors="replace")[-800:])
        res = json.loads(line)
        if "error" in res:
            raise MediaPipeError(f"MediaPipe adapter: {res['error']}")
        return (np.asarray(res["keypoints"], np.float64).reshape(n, 21, 2), np.asarray(res["presence"], np.float64),
                np.asarray(res["handedness"], np.float64))

    def close(self) -> None:
        p, self._proc = self._proc, None
        if p is not None and p.poll() is None:
            try:
                p.stdin.close()
                p.wait(timeout=5)
            except Exception:  # noqa: BLE001 - best effort at exit
                p.kill()

    # -- Detector interface --------------------------------------------------------------------------------------
    def detect(self, images, boxes, hands=None) -> tuple[np.ndarray, np.ndarray]:
        b = np.atleast_2d(np.asarray(boxes, dtype=np.float64))
        n = len(b)
        imgs = [images] * n if isinstance(images, np.ndarray) and images.ndim == 3 else list(images)
        if len(imgs) != n:
            raise ValueError(f"detect: {len(imgs)} images for {n} boxes")
        if n == 0:
            return np.zeros((0, 21, 2)), np.zeros((0, 21))
        check_boxes(b, [(im.shape[1], im.shape[0]) for im in imgs])
        rs = [(r, k) for k in self.scales for r in self.rotations]
        R = len(rs)
        bb = np.repeat(b, R, axis=0)
        bb[:, 2] *= np.tile([k for _, k in rs], n)
        ang = np.tile(np.asarray([r for r, _ in rs], float), n)
        M = crop_matrices(bb, SIZE, angle_deg=ang)
        crops = crop_images([im for im in imgs for _ in range(R)], M, SIZE)
        lm, pres, _ = self.run_crops(crops)
        kp_all = crop_to_image(lm, M).reshape(n, R, 21, 2)
        pres = pres.reshape(n, R)
        best = np.argmax(pres, axis=1)
        kp = kp_all[np.arange(n), best]
        p = pres[np.arange(n), best]
        side = bb[:, 2].reshape(n, R)[np.arange(n), best]
        if self.refine:
            d = kp[:, 9] - kp[:, 0]
            a2 = np.degrees(np.arctan2(d[:, 0], -d[:, 1]))  # rotation that puts wrist → middle MCP up
            lo, hi = kp.min(axis=1), kp.max(axis=1)
            b2 = np.concatenate([(lo + hi) / 2, side[:, None]], axis=1)
            ok = np.all(np.isfinite(b2), axis=1)
            if ok.any():
                M2 = crop_matrices(b2[ok], SIZE, angle_deg=a2[ok])
                lm2, p2, _ = self.run_crops(crop_images([imgs[i] for i in np.flatnonzero(ok)], M2, SIZE))
                kp2 = crop_to_image(lm2, M2)
                idx = np.flatnonzero(ok)
                better = p2 >= p[idx]
                kp[idx[better]] = kp2[better]
                p[idx[better]] = p2[better]
        return kp, np.repeat(p[:, None], 21, axis=1)
