"""Background jobs of the UI: finish the round and retrain (app.loop.finish.finish_round), or start the next
round (app.loop.start.start_round). One job at a time (a lock); progress and ETA go to every listener (each
browser's bar). A failed job leaves the store as the loop leaves it (the previous model stays active) and reports
the error."""

from __future__ import annotations

import html
import re
import threading
import time
import traceback
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

# Where each stage of a job sits on its bar (by name prefix): training is most of a retrain, then validation of
# d_{i+1} on held-out labels and, on captures with ground truth, its evaluation.
STAGE_SPANS: dict[str, list[tuple[str, float, float]]] = {
    "retrain": [("train", 0.0, 0.85), ("validate", 0.85, 0.93), ("evaluate", 0.93, 0.99)],
    "next_round": [("detect", 0.0, 0.95), ("triangulate", 0.95, 0.99)],
}


def stage_span(kind: str, stage: str) -> tuple[float, float]:
    for prefix, lo, hi in STAGE_SPANS.get(kind, []):
        if stage.startswith(prefix):
            return lo, hi
    return 0.0, 0.99


@dataclass
class JobState:
    kind: str = ""  # 'retrain' | 'next_round'
    running: bool = False
    stage: str = ""
    done: int = 0
    total: int = 0
    started: float = 0.0
    stage_started: float = 0.0
    finished: float = 0.0
    error: str | None = None
    result: dict[str, Any] = field(default_factory=dict)

    floor: float = 0.0  # the bar never moves back

    @property
    def fraction(self) -> float:
        """The job's share done: each named stage fills its own span of the bar (`STAGE_SPANS`), so the bar moves
        forward through training, validation and evaluation; 100 % only once the job returned."""
        if not self.running:
            return 1.0 if self.finished and self.error is None else 0.0
        lo, hi = stage_span(self.kind, self.stage)
        f = lo + (hi - lo) * min(1.0, self.done / self.total) if self.total else lo
        self.floor = max(self.floor, min(0.99, f))
        return self.floor

    @property
    def rate(self) -> float | None:
        """Units of the current stage per second, measured since the stage began."""
        el = time.time() - self.stage_started
        return self.done / el if self.running and self.done > 0 and el > 0 else None

    @property
    def eta_s(self) -> float | None:
        """Seconds left in the current stage at its measured rate."""
        r = self.rate
        return max(0.0, (self.total - self.done) / r) if r and self.total else None

    def summary(self) -> str:
        if self.running:
            eta, rate = self.eta_s, self.rate
            parts = []
            if self.total:
                parts.append(f"{self.done}/{self.total}")
            if rate is not None:
                parts.append(f"{rate:.1f}/s")
            if eta is not None:
                parts.append(f"about {eta:.0f} s left in this stage")
            detail = f" ({', '.join(parts)})" if parts else ""
            return f"**{self.kind}** running: {self.stage}{detail}; {time.time() - self.started:.0f} s elapsed"
        if self.error:
            # Escaped, not in backticks: the error quotes paths and names from the store, and a backtick in
            # them would end a code span and let the rest through as HTML into every browser.
            return f"**{self.kind} failed** (the previous model stays active): {markdown_text(self.error)}"
        if self.finished:
            return f"**{self.kind} done** in {self.finished - self.started:.1f} s"
        return "idle"


class JobRunner:
    """Runs one job at a time in a daemon thread; `listeners` get the JobState (throttled to ~5 Hz)."""

    def __init__(self, store, *, finish_kwargs: dict | None = None, start_kwargs: dict | None = None,
                 finish_fn: Callable | None = None, start_fn: Callable | None = None):
        self.store = store
        self.finish_kwargs = dict(finish_kwargs or {})
        self.start_kwargs = dict(start_kwargs or {})
        self._finish_fn = finish_fn
        self._start_fn = start_fn
        self.state = JobState()
        self._lock = threading.Lock()
        self._thread: threading.Thread | None = None
        self.listeners: list[Callable[[JobState], None]] = []
        self._last_push = 0.0
        self.on_done: list[Callable[[JobState], None]] = []

    @property
    def busy(self) -> bool:
        return self.state.running

    def _push(self, force: bool = False) -> None:
        now = time.time()
        if not force and now - self._last_push < 0.2:
            return
        self._last_push = now
        for fn in list(self.listeners):
            try:
                fn(self.state)
            except Exception:  # a closed browser
                pass

    def _progress(self, stage: str, done: int, total: int) -> None:
        st = self.state
        if stage != st.stage:
            st.stage, st.stage_started = stage, time.time()
        st.done, st.total = int(done), int(total)
        self._push()

    def start(self, kind: str, round_index: int | None = None) -> bool:
        """Start a job ('retrain' or 'next_round'); False if one is running."""
        if not self._lock.acquire(blocking=False):
            return False
        now = time.time()
        self.state = JobState(kind=kind, running=True, stage="starting", started=now, stage_started=now)
        self._push(force=True)
        self._thread = threading.Thread(target=self._run, args=(kind, round_index), daemon=True,
                                        name=f"mvboot-{kind}")
        self._thread.start()
        threading.Thread(target=self._tick, args=(self.state,), daemon=True, name="mvboot-job-tick").start()
        return True

    def _tick(self, st: JobState) -> None:
        """Refresh elapsed time and ETA every second, also through stages that report no progress."""
        while st.running:
            time.sleep(1.0)
            if st.running:
                self._push(force=True)

    def _run(self, kind: str, round_index: int | None) -> None:
        from app.loop.finish import finish_round  # torch: loaded with the first job
        from app.loop.start import start_round

        st = self.state
        try:
            if kind == "retrain":
                fn = self._finish_fn or finish_round
                rnd = fn(self.store, round_index, progress=self._progress, **self.finish_kwargs)
            elif kind == "next_round":
                fn = self._start_fn or start_round
                prev = self.store.get_round()
                kw = {"params": dict(prev.params or {})} if prev is not None else {}  # same W, N, thresholds
                rnd = fn(self.store, progress=self._progress, **{**kw, **self.start_kwargs})
            else:  # pragma: no cover
                raise ValueError(kind)
            st.result = {"round_index": rnd.index, "status": rnd.status, "metrics": dict(rnd.metrics or {}),
                         "model_out_id": rnd.model_out_id}
        except Exception as exc:  # shown in every browser; the pipeline keeps the previous model
            st.error = f"{type(exc).__name__}: {exc}"
            traceback.print_exc()
        finally:
            st.running = False
            st.finished = time.time()
            self._lock.release()
            self._push(force=True)
            for fn in list(self.on_done):
                try:
                    fn(st)
                except Exception:
                    traceback.print_exc()

    def join(self, timeout: float | None = None) -> None:
        if self._thread is not None:
            self._thread.join(timeout)


def markdown_text(text: str) -> str:
    """Plain text for a markdown element: HTML escaped, and markdown's punctuation backslash-escaped, so names
    from the store are shown as they are and never become markup."""
    return re.sub(r"([\\`*_{}\[\]()#+!|<>~-])", r"\\\1", html.escape(str(text), quote=False))


def pck_of(metrics: dict, key: str) -> float | None:
    """PCK@0.2 (all views) from a round's metrics['pck_before'|'pck_after'], if present."""
    m = (metrics or {}).get(key) or {}
    m = m.get("all", m) if isinstance(m, dict) else {}
    v = m.get("pck@0.2") if isinstance(m, dict) else None
    return None if v is None else float(v)
