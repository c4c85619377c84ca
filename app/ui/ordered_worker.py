"""A worker that runs submitted calls one at a time in submission order."""

from __future__ import annotations

import threading
import traceback
from collections import deque
from concurrent.futures import Future


class OrderedWorker:
    """Runs submitted calls one at a time in submission order, on a thread that exists only while work is pending.
    `after_batch` runs once after each burst of calls (to send one update for several clicks)."""

    def __init__(self, after_batch=None):
        self._items: deque = deque()
        self._lock = threading.Lock()
        self._thread: threading.Thread | None = None
        self.after_batch = after_batch

    def submit(self, fn, *args) -> Future:
        fut: Future = Future()
        with self._lock:  # held for an append only: safe to call from viser's event loop
            self._items.append((fn, args, fut))
            if self._thread is None:
                self._thread = threading.Thread(target=self._drain, name="annotate-actions", daemon=True)
                self._thread.start()
        return fut

    def on_worker(self) -> bool:
        return threading.current_thread() is self._thread

    def _drain(self) -> None:
        while True:
            with self._lock:
                if not self._items:
                    self._thread = None
                    return
                batch = list(self._items)
                self._items.clear()
            for fn, args, fut in batch:
                try:
                    fut.set_result(fn(*args))
                except Exception as exc:  # noqa: BLE001 - reported, and the next actions still run
                    traceback.print_exc()
                    fut.set_exception(exc)
            if self.after_batch is not None:
                try:
                    self.after_batch()
                except Exception:  # noqa: BLE001
                    traceback.print_exc()
