"""The one progress interface of the loop's long steps (detect, triangulate, train): `progress(stage, done, total)`.

Steps accept any callable of this shape (or None); the command line draws it with tqdm (`app.commands.common`),
the UI as its progress bar.
"""

from __future__ import annotations

from typing import Protocol


class Progress(Protocol):
    def __call__(self, stage: str, done: int, total: int) -> None:
        """`done` of `total` units of `stage` ("detect", "triangulate", "train") are complete."""

