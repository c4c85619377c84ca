"""The one progress interface of the long steps (detect, triangulate, train, render, import, calibrate):
`progress(stage, done, total)`.

Steps accept any callable of this shape (or None); the command line draws it with tqdm (`app.commands.common`),
the UI as its progress bar. A step that works through an iterable reports with `tracked`.
"""

from __future__ import annotations

from collections.abc import Iterable, Iterator
from typing import Protocol, TypeVar

T = TypeVar("T")


class Progress(Protocol):
    def __call__(self, stage: str, done: int, total: int) -> None:
        """`done` of `total` units of `stage` ("detect", "triangulate", "train") are complete."""



def tracked(items: Iterable[T], total: int, stage: str, progress: Progress | None) -> Iterator[T]:
    """`items`, reporting `progress(stage, done, total)` before the first and after each one is dealt with (when the
    next is asked for); no calls without a `progress`."""
    if progress is None:
        yield from items
        return
    progress(stage, 0, total)
    done = 0
    for item in items:
        yield item
        done += 1
        progress(stage, done, total)
