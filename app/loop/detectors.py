"""Which detector a step uses, and the process's detector cache.

A model is named by a store id, a registered name, a checkpoint path (registered on first use) or a pretrained name
(`mediapipe`, `mediapipe-lite`: fetched on first use). Loaded detectors are cached by checkpoint path and
modification time, so a retrained file is loaded afresh; the palm detector is loaded once. A model's file must be
the one registered: its sha256 (recorded by the store at registration) is checked before it is used.
"""

from __future__ import annotations

import logging
import threading
from pathlib import Path
from typing import Any

from app.loop.common import PipelineError
from app.loop.models_home import checkpoint_file
from app.models import FetchError, open_palm, resolve_pretrained
from db.store import Store
from db.store.detections import SHA256_KEY, file_sha256

log = logging.getLogger("mvboot.loop")


class DetectorCache:
    """Detectors by (checkpoint path, modification time), and the palm detector; safe across threads."""

    def __init__(self) -> None:
        self._detectors: dict[tuple[str, float], Any] = {}
        self._digests: dict[tuple, str] = {}  # sha256 by the file's identity and state (hashed once per version)
        self._palm: list = []  # the palm detector (or None), once loaded
        self._lock = threading.Lock()

    def sha256(self, path: Path) -> str:
        st = path.stat()
        key = (str(path.resolve()), st.st_ino, st.st_size, st.st_mtime_ns, st.st_ctime_ns)
        with self._lock:
            if key not in self._digests:
                self._digests[key] = file_sha256(path)
            return self._digests[key]

    def detector(self, path: Path, threads: int | None = None):
        """The detector in checkpoint `path`; PipelineError naming the file when it does not load (a config that
        does not match its weights, a truncated file, ...)."""
        from core.detector.loading import open_detector

        key = (str(path.resolve()), path.stat().st_mtime)
        with self._lock:
            if key not in self._detectors:
                try:
                    self._detectors[key] = open_detector(path, threads=threads)
                except Exception as exc:  # noqa: BLE001 - whatever the loader trips on, the file is the problem
                    why = " ".join(str(exc).split())[:300]
                    raise PipelineError(f"{path}: checkpoint does not load ({type(exc).__name__}: {why})") from None
            return self._detectors[key]

    def palm(self):
        """The palm detector (None where it cannot be fetched: a warning is logged)."""
        with self._lock:
            if not self._palm:
                self._palm.append(open_palm(log=log.warning))
            return self._palm[0]

    def clear(self) -> None:
        with self._lock:
            self._detectors.clear()
            self._digests.clear()
            self._palm.clear()


DETECTORS = DetectorCache()


def load_detector(model_row, threads: int | None = None):
    """The model's detector (CPM or converted landmark network), from the process's cache."""
    if not model_row.path:
        raise PipelineError(f"model {model_row.name!r} has no checkpoint path")
    path = Path(model_row.path)
    if not path.is_file():
        raise PipelineError(f"{path}: checkpoint of model {model_row.name!r} is missing")
    # Rows registered before digests were kept have none: loaded as they are (a Ray worker's spec carries it).
    expected = (getattr(model_row, "training_set", None) or {}).get(SHA256_KEY)
    if expected:
        got = DETECTORS.sha256(path)
        if got != expected:
            raise PipelineError(f"{path}: checkpoint of model {model_row.name!r} changed since it was registered "
                                f"(sha256 {expected[:12]}..., now {got[:12]}...); restore that file, or copy the new "
                                "one to another name and pass it as --model")
    return DETECTORS.detector(path, threads)


def load_palm():
    """The palm detector, loaded once per process (None where it cannot be fetched)."""
    return DETECTORS.palm()


def default_model(store: Store, round_index: int | None):
    """The output model of the round before `round_index`, else the most recently registered model, else MediaPipe's
    converted landmark network (the default d0)."""
    prev = [r for r in store.rounds() if round_index is None or r.index < round_index]
    for r in reversed(prev):
        if r.model_out_id is not None:
            return store.get_model(int(r.model_out_id))
        if r.model_in_id is not None and round_index is None:
            return store.get_model(int(r.model_in_id))
    models = store.models()
    return models[-1] if models else resolve_model(store, "mediapipe")


def resolve_model(store: Store, model: int | str | None, round_index: int | None = None):
    """A model row from an id, a registered name, or a checkpoint path (registered on first use); None: the
    default (`default_model`)."""
    if model is None:
        return default_model(store, round_index)
    m = registered_model(store, model)
    if m is not None:
        return m
    if isinstance(model, int) or str(model).isdigit():
        raise PipelineError(f"no model with id {model}")
    try:
        pretrained = resolve_pretrained(str(model))  # 'mediapipe', 'mediapipe-lite': fetched on first use
    except FetchError as exc:
        raise PipelineError(str(exc)) from None
    path = pretrained or checkpoint_file(store, str(model))
    if not path.is_file():
        raise PipelineError(f"{model}: neither a registered model nor a checkpoint file")
    same = [m for m in store.models() if m.path and Path(m.path) == path.resolve()]
    if same:
        return same[-1]
    return _register_checkpoint(store, path, f"pretrained {model} (converted from mediapipe 0.10.21)"
                                if pretrained else "checkpoint file")


def _register_checkpoint(store: Store, path: Path, source: str):
    """A new model row for a checkpoint file that loads (a file that does not never becomes a model, weights that do
    not fit its configuration included). The network loaded here stays in the process's detector cache, so the
    detection that follows does not load it again."""
    from core.detector.loading import checkpoint_summary

    info = checkpoint_summary(path)  # ValueError naming the file if it is not a hand keypoint detector
    DETECTORS.detector(path)
    name = path.stem
    if store.get_model(name) is not None:  # another file with the same stem
        name = f"{path.stem}-{abs(hash(str(path.resolve()))) % 10**6}"
    return store.add_model(name, path=str(path.resolve()), architecture=info["arch"], training_set={"source": source},
                           metrics=info["metrics"] if isinstance(info["metrics"], dict) else {})


def registered_model(store: Store, model: int | str):
    """The registered model named by an id, a name or a checkpoint path (the latest registered for that file), or
    None; registers nothing (resolve_model does, for a new checkpoint)."""
    if isinstance(model, int) or str(model).isdigit():
        return store.get_model(int(model))
    m = store.get_model(str(model))
    if m is not None:
        return m
    path = checkpoint_file(store, str(model))
    same = [m for m in store.models() if m.path and path.exists() and Path(m.path) == path.resolve()]
    return same[-1] if same else None
