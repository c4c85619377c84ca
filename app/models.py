"""Pretrained networks from the package registry: MediaPipe's hand models, fetched, checked and converted.

The `.tflite` files ship inside the `mediapipe==0.10.21` wheel (Apache-2.0). `fetch_mediapipe` downloads that wheel
with `pip download --no-deps` (never installing it: it pins numpy < 2), extracts the three models, checks their
sha256, converts each to a graph checkpoint (`core.detector.graph_model`) and keeps both in the cache folder
`$MVBOOT_CACHE` (default `$XDG_CACHE_HOME/mvboot` or `~/.cache/mvboot`), under `mediapipe/`. Every file is written
to a temporary name and renamed into place, so an interrupted fetch leaves nothing half-written.
"""

from __future__ import annotations

import os
import subprocess
import sys
import tempfile
import zipfile
from dataclasses import dataclass
from pathlib import Path

WHEEL = "mediapipe==0.10.21"
# The wheel is the same zip whatever the local interpreter: ask for the one these hashes were taken from.
PIP_TARGET = ["--only-binary=:all:", "--python-version", "3.11", "--platform", "manylinux_2_28_x86_64"]


@dataclass(frozen=True)
class ModelFile:
    name: str  # the spec that names it: --model mediapipe, mediapipe-lite, mediapipe-palm
    member: str  # path inside the wheel
    sha256: str
    task: str


MEDIAPIPE = {m.name: m for m in (
    ModelFile("mediapipe", "mediapipe/modules/hand_landmark/hand_landmark_full.tflite",
              "11c272b891e1a99ab034208e23937a8008388cf11ed2a9d776ed3d01d0ba00e3", "hand_landmark"),
    ModelFile("mediapipe-lite", "mediapipe/modules/hand_landmark/hand_landmark_lite.tflite",
              "048edd3645c9bf7397d19a9f6e3a42957d6e414c9bea6598030a2e9b624156e6", "hand_landmark"),
    ModelFile("mediapipe-palm", "mediapipe/modules/palm_detection/palm_detection_full.tflite",
              "1b14e9422c6ad006cde6581a46c8b90dd573c07ab7f3934b5589e7cea3f89a54", "palm_detection"),
)}


class FetchError(RuntimeError):
    """A model could not be fetched or checked; the message says what failed and what to run."""


def cache_dir() -> Path:
    if os.environ.get("MVBOOT_CACHE"):
        return Path(os.environ["MVBOOT_CACHE"]).expanduser()
    return Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache").expanduser() / "mvboot"


def model_dir(cache: Path | None = None) -> Path:
    return (cache or cache_dir()) / "mediapipe"


def checkpoint_path(name: str, cache: Path | None = None) -> Path:
    return model_dir(cache) / f"{name}.pt"


def tflite_path(name: str, cache: Path | None = None) -> Path:
    return model_dir(cache) / Path(MEDIAPIPE[name].member).name


def _download_wheel(dest: Path, pip_args: list[str]) -> Path:
    cmd = [sys.executable, "-m", "pip", "download", WHEEL, "--no-deps", *PIP_TARGET, "-d", str(dest), "-q",
           "--disable-pip-version-check", *pip_args]
    try:
        res = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    except (OSError, subprocess.TimeoutExpired) as exc:
        raise FetchError(f"pip download {WHEEL} failed ({exc}); when the package registry is reachable, run "
                         f"`mvboot models fetch mediapipe`") from None
    wheels = sorted(dest.glob("mediapipe-*.whl"))
    if res.returncode != 0 or not wheels:
        last = next((ln.strip() for ln in reversed((res.stderr or res.stdout or "").splitlines()) if ln.strip()),
                    "no output")
        raise FetchError(f"pip download {WHEEL} failed ({last}); when the package registry is reachable, run "
                         f"`mvboot models fetch mediapipe`")
    return wheels[0]


def _extract(wheel: Path, files: list[ModelFile], cache: Path) -> None:
    from core.detector.graph_model import sha256_of

    try:
        with zipfile.ZipFile(wheel) as z:
            for m in files:
                data = z.read(m.member)
                if sha256_of(data) != m.sha256:
                    raise FetchError(f"{wheel.name}: {m.member} has sha256 {sha256_of(data)[:12]}…, expected "
                                     f"{m.sha256[:12]}… (a different or tampered wheel); not used")
                dst = tflite_path(m.name, cache)
                tmp = dst.with_name(dst.name + ".tmp")
                tmp.write_bytes(data)
                os.replace(tmp, dst)
    except (zipfile.BadZipFile, KeyError) as exc:
        raise FetchError(f"{wheel.name}: not the expected wheel ({exc})") from None


def fetch_mediapipe(names: list[str] | None = None, cache: Path | None = None, force: bool = False,
                    pip_args: list[str] | None = None, log=None) -> dict[str, Path]:
    """Checkpoints `{name: path}` of MediaPipe's models, fetching and converting what the cache lacks.

    A cached `.tflite` whose sha256 differs is an error naming it (pass `force` to download it again)."""
    from core.detector.graph_model import convert_tflite, sha256_of

    cache = cache or cache_dir()
    files = [MEDIAPIPE[n] for n in (names or list(MEDIAPIPE))]
    out = {m.name: checkpoint_path(m.name, cache) for m in files}
    if not force and all(p.is_file() for p in out.values()):
        return out
    model_dir(cache).mkdir(parents=True, exist_ok=True)
    # One download serves every file the cache lacks, not only the ones asked for.
    missing = [m for m in MEDIAPIPE.values() if force or not tflite_path(m.name, cache).is_file()]
    if any(m in missing for m in files):
        with tempfile.TemporaryDirectory(dir=model_dir(cache), prefix=".download-") as tmp:
            if log:
                log(f"downloading {WHEEL} (about 36 MB, not installed) to extract {len(missing)} model file(s) ...")
            _extract(_download_wheel(Path(tmp), list(pip_args or [])), missing, cache)
    for m in files:
        src = tflite_path(m.name, cache)
        if sha256_of(src.read_bytes()) != m.sha256:
            raise FetchError(f"{src}: sha256 does not match the file from {WHEEL} (truncated or tampered); run "
                             f"`mvboot models fetch mediapipe --force`")
        if force or not out[m.name].is_file():
            convert_tflite(src, out[m.name], m.task, m.name, expected_sha256=m.sha256)
            if log:
                log(f"converted {src.name} -> {out[m.name]}")
    return out


def resolve_pretrained(spec: str, log=None) -> Path | None:
    """The checkpoint for a pretrained model's name ('mediapipe', 'mediapipe-lite', 'mediapipe-palm'), fetched on
    first use; None if `spec` names none."""
    if spec not in MEDIAPIPE:
        return None
    return fetch_mediapipe([spec], log=log)[spec]


def open_model(spec: str, threads: int | None = None):
    """The detector named by `spec`: a pretrained name ('mediapipe', 'mediapipe-lite') or a checkpoint file.
    ValueError naming `spec` when it is neither (callers with a store try its model names next)."""
    from core.detector.loading import open_detector

    try:
        path = resolve_pretrained(spec)
    except FetchError as exc:
        raise ValueError(str(exc)) from None
    path = path or Path(spec).expanduser()
    if not path.is_file():
        raise FileNotFoundError(f"{spec}: neither a pretrained detector (mediapipe, mediapipe-lite) nor a checkpoint "
                                "file")
    try:
        return open_detector(path, threads=threads)
    except Exception as exc:  # noqa: BLE001 - whatever the loader trips on (int weights, a wrong config), the file is
        why = " ".join(str(exc).split())[:300]  # the problem: one line naming it, as `round start` gives
        raise ValueError(f"{path}: checkpoint does not load ({type(exc).__name__}: {why})") from None


def open_palm(threads: int | None = None, log=None):
    """MediaPipe's palm detector (fetched on first use), or None with a logged reason when it cannot be had: the
    palm detector only adds boxes, so its absence must not stop a detection run."""
    from core.detector.loading import open_palm_detector

    try:
        return open_palm_detector(resolve_pretrained("mediapipe-palm"), threads=threads)
    except (FetchError, ValueError, OSError) as exc:
        if log:
            log(f"no palm detector ({exc}); boxes come from the body, the track or the whole image only")
        return None
