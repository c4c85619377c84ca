"""Writing result files whole or not at all.

Every writer goes through `atomic_path`: the content is written to a unique temporary name in the target's folder
(so concurrent writers never share one) and renamed over the target only when complete. A kill or an error while
writing leaves the previous file as it was; an error also removes the temporary file. (No fsync: this guards
against kills and errors, which is what a rerun recovers from, not against power loss.)
"""

from __future__ import annotations

import contextlib
import json
import os
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import Any


@contextlib.contextmanager
def atomic_path(path: str | Path) -> Iterator[Path]:
    """Yield a fresh temporary path next to `path` (same suffix, for writers that choose a format by it); on a clean
    exit it replaces `path`, on an exception it is removed and `path` is untouched."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp_name = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=f".tmp{path.suffix}")
    os.close(fd)
    tmp = Path(tmp_name)
    try:
        yield tmp
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def write_bytes(path: str | Path, data: bytes) -> Path:
    """`path` holding `data`, written atomically."""
    with atomic_path(path) as tmp:
        tmp.write_bytes(data)
    return Path(path)


def write_text(path: str | Path, text: str) -> Path:
    return write_bytes(path, text.encode("utf-8"))


def write_json(path: str | Path, obj: Any, **dumps_kw) -> Path:
    """`obj` as JSON at `path`; the whole document is serialised before anything is written."""
    return write_text(path, json.dumps(obj, **dumps_kw))
