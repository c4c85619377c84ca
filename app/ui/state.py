"""Server-wide state of the UI: the store, caches shared by every browser, per-reviewer sessions and the job runner.

A reviewer is the name their access token carries (a tokens file, app.ui.access), else the name the browser gave
at its login (a shared token), else (loopback, no token) a per-browser id kept in the browser's localStorage; either
way a reload resumes (the store's lease hands the same candidate back to the same
reviewer). Nothing here accepts a path from a browser: images are looked up by the ids the store gives.
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass, field

import numpy as np

from app.ui.frames import FrameData, FrameRenderer, LoadedCapture, load_capture, load_frame
from app.ui.images import ImageCache
from app.ui.retrain import JobRunner
from db.store import LEASE_SECONDS


@dataclass
class ReviewerSession:
    """What survives a reload for one reviewer: verdict timing for frames per minute."""

    reviewer: str
    verdict_times: list[float] = field(default_factory=list)
    shown_at: float = field(default_factory=time.time)

    def frames_per_minute(self) -> float | None:
        t = self.verdict_times[-50:]
        if len(t) < 2:
            return None
        return 60.0 * (len(t) - 1) / max(t[-1] - t[0], 1e-6)


class App:
    def __init__(self, store, *, lease_seconds: float = LEASE_SECONDS, prefetch: int = 3,
                 finish_kwargs: dict | None = None, start_kwargs: dict | None = None,
                 image_cache_bytes: int = 512 << 20, min_dwell_s: float = 0.15):
        self.store = store
        self.read_only = bool(getattr(store, "read_only", False))  # a store this process may not write: browse only
        self.min_dwell_s = float(min_dwell_s)  # verdicts sooner than this after a frame was sent are ignored
        self.lease_seconds = float(lease_seconds)  # a shown frame's claim is renewed every quarter of this
        if self.lease_seconds <= 0:
            raise ValueError(f"lease_seconds must be positive, got {lease_seconds!r}")
        self.n_prefetch = int(prefetch)
        self.prefetch_delay_s = 0.2
        self.images = ImageCache(image_cache_bytes)
        self.renderer = FrameRenderer(self.images)
        self.jobs = JobRunner(store, finish_kwargs=finish_kwargs, start_kwargs=start_kwargs)
        self._caps: dict[int, LoadedCapture] = {}
        self._dets: dict[tuple[int, int, int], tuple[dict[int, int], np.ndarray, np.ndarray]] = {}
        self._sessions: dict[str, ReviewerSession] = {}
        self._sigma: dict[int, float] = {}  # round id -> its inlier threshold
        self._lock = threading.RLock()
        self.timings: list[dict[str, float]] = []  # server-side frame preparation, for the benchmark and tests

    # -- shared caches ----------------------------------------------------------------------------------------------
    def capture(self, capture_id: int) -> LoadedCapture:
        with self._lock:
            cap = self._caps.get(int(capture_id))
        if cap is None:
            cap = load_capture(self.store, int(capture_id))
            with self._lock:
                self._caps[int(capture_id)] = cap
        return cap

    def session(self, reviewer: str) -> ReviewerSession:
        with self._lock:
            return self._sessions.setdefault(reviewer, ReviewerSession(reviewer))

    def current_round(self):
        """The latest round (the one under review), or None."""
        return self.store.get_round()

    def round_sigma(self, round_index: int) -> float:
        """The round's inlier threshold σ (px) from its parameters (the residual colours are relative to it)."""
        with self._lock:
            got = self._sigma.get(int(round_index))
        if got is None:
            rnd = self.store.get_round(int(round_index))
            val = (rnd.params or {}).get("sigma") if rnd is not None else None
            got = float(val) if isinstance(val, int | float) and val > 0 else 4.0
            with self._lock:
                self._sigma[int(round_index)] = got
        return got

    def frame(self, cand) -> FrameData:
        return load_frame(self.store, cand, self.capture(cand.capture_id), sigma=self.round_sigma(cand.round_index))

    def detections(self, fr: FrameData, model_id: int | None) -> np.ndarray | None:
        """Raw detections (V, 21, 2) of the round's input model for this frame (the capture's loaded once)."""
        got = self.detections_and_confidence(fr, model_id)
        return None if got is None else got[0]

    def detections_and_confidence(self, fr: FrameData, model_id: int | None
                                  ) -> tuple[np.ndarray, np.ndarray] | None:
        """Detections (V, 21, 2) and confidences (V, 21) of `model_id` for this frame; None where it has none."""
        if model_id is None:
            return None
        c = fr.candidate
        key = (int(model_id), int(c.capture_id), int(c.hand))
        with self._lock:
            got = self._dets.get(key)
        if got is None:
            det = self.store.get_detections(c.capture_id, int(model_id), hand=int(c.hand))
            kp = np.where(det.found[..., None, None], det.keypoints, np.nan)
            conf = np.where(det.found[..., None], det.confidence, 0.0)
            got = ({int(f): i for i, f in enumerate(det.frame_ids)}, kp, conf)
            with self._lock:
                self._dets[key] = got
        row = got[0].get(int(c.frame_id))
        return None if row is None else (got[1][row], got[2][row])

    def browse_candidate(self, round_index: int, after_id: int | None):
        """Read-only stores: the round's candidate after `after_id` in rank order (the first after the last), open
        ones first; nothing is claimed."""
        cands = [c for c in self.store.candidates(round_index) if c.triangulation_id is not None]
        if not cands:
            return None
        ids = [c.id for c in cands]
        start = ids.index(after_id) + 1 if after_id in ids else 0
        order = cands[start:] + cands[:start]
        return next((c for c in order if c.decision is None), order[0])

    def prefetch_after(self, round_index: int, current_id: int | None) -> None:
        """Decode and crop the next few open candidates nobody holds (what this reviewer will likely get next),
        in a background thread."""
        if self.n_prefetch <= 0:
            return
        threading.Thread(target=self._prefetch, args=(round_index, current_id), daemon=True).start()

    def _prefetch(self, round_index: int, current_id: int | None) -> None:
        # let the browser take the frame just sent first: decoding now would share the cores with it
        time.sleep(self.prefetch_delay_s)
        try:
            todo = [cid for cid, tri in self._next_open(round_index, current_id, self.n_prefetch)
                    if not self.renderer.has(tri)]
            cands = [self.store.get_candidate(cid) for cid in todo]
            self.renderer.prefetch([self.frame(c) for c in cands if c is not None and c.triangulation_id])
        except Exception:  # prefetching is an optimisation only
            pass

    def _next_open(self, round_index: int, current_id: int | None, n: int) -> list[tuple[int, int]]:
        """(candidate id, triangulation id) of the next `n` unreviewed candidates nobody holds, in rank order."""
        return self.store.open_candidates(round_index, n, exclude=current_id)

    def queue_counts(self, round_index: int) -> dict[str, int]:
        """Active candidates of the round by decision."""
        return self.store.queue_counts(round_index)

    def find_images(self, capture_id: int, frame: int | None = None, camera: str = "", limit: int = 500
                    ) -> tuple[list, int, set[int]]:
        """Images of a capture ('ok') matching a frame number and a camera name (substring), unlabelled first (frame
        then view order), then labelled ones: (the first `limit` rows, how many match, ids with a manual label)."""
        labelled = self.store.manually_labelled_image_ids()
        rows = [r for r in self.store.images(capture_id) if r.status in ("ok", "unchecked")
                and (frame is None or r.frame_number == frame) and camera.lower() in (r.camera_name or "").lower()]
        rows = [r for r in rows if r.id not in labelled] + [r for r in rows if r.id in labelled]
        return rows[:limit], len(rows), labelled
