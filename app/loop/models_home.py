"""Where checkpoints live: the store's `models_dir` setting, so every machine that opens the store (each reviewer's,
the trainer's) writes and finds the same models whatever folder its command ran in.

The setting is a row of the store's `meta` table holding an absolute folder. It is set by
`mvboot init --models-dir DIR`, or by the first command that trains with `--models-dir DIR`; a later `--models-dir`
that names another folder is refused (change the setting with `init`). Without a setting, a SQLite store keeps its
models in `models/` beside the store file; a server database (PostgreSQL) has no such place, so training there
needs the setting. A folder is checked writable (a probe file written and removed) before it is recorded or trained
into.

Checkpoint names carry the store's identity, `meta.store_id` (random, made on first use), so two stores of one name
sharing a folder never write or resume each other's checkpoints.
"""

from __future__ import annotations

import contextlib
import os
import secrets
import tempfile
from pathlib import Path

from app.loop.common import PipelineError
from db.store import Store

MODELS_DIR_KEY = "models_dir"
STORE_ID_KEY = "store_id"


def store_id(store: Store) -> str:
    """The store's own identity: 8 random hex digits kept in `meta` from its first use (a copy of the file keeps
    it; its name tells the copies apart in a folder)."""
    return store.setting_or_make(STORE_ID_KEY, lambda: secrets.token_hex(4))


def check_writable(folder: Path, what: str) -> Path:
    """`folder` once a probe file could be written there and removed (the folders made on the way to a missing
    one are removed again: the check leaves no trace); PipelineError naming `what` and the folder otherwise,
    before anything is trained into it or recorded."""
    made = [p for p in (folder, *folder.parents) if not p.exists()]
    try:
        folder.mkdir(parents=True, exist_ok=True)
        fd, probe = tempfile.mkstemp(dir=folder, prefix=".mvboot-probe-")
        os.close(fd)
        os.unlink(probe)
    except OSError as exc:
        why = exc.strerror or type(exc).__name__
        raise PipelineError(f"{what} {folder}: cannot write there ({why}); give a folder this machine can write "
                            "checkpoints to") from None
    finally:
        for p in made:  # innermost first
            with contextlib.suppress(OSError):  # never made, or filled meanwhile by someone else
                p.rmdir()
    return folder


def stored_models_dir(store: Store) -> Path | None:
    """The store's `models_dir` setting, or None when it has none."""
    value = store.setting(MODELS_DIR_KEY)
    return Path(value) if value else None


def set_models_dir(store: Store, directory: str | os.PathLike) -> Path:
    """Record `directory` (made absolute against the current folder) as the store's models folder, once it is
    known to be writable."""
    folder = check_writable(_absolute_folder(directory), "--models-dir")
    store.set_setting(MODELS_DIR_KEY, str(folder))
    return folder


def default_models_dir(store: Store) -> Path | None:
    """`models/` beside a SQLite store file; None for a store without a file (a server, or in memory)."""
    return store.path.resolve().parent / "models" if store.path is not None else None


def models_dir(store: Store, requested: str | os.PathLike | None = None) -> Path:
    """The folder new checkpoints go to: the store's setting, else `requested` (recorded as the setting: its first
    use), else the default beside a SQLite file. PipelineError when `requested` contradicts the setting or a server
    store has neither."""
    stored = stored_models_dir(store)
    if requested is not None:
        folder = _absolute_folder(requested)
        if stored is not None and stored != folder:
            raise PipelineError(f"--models-dir {requested}: this store keeps its models in {stored}; to move them, "
                                f"run `mvboot init --models-dir {folder}`")
        return stored or set_models_dir(store, folder)
    if stored is not None:
        return stored
    default = default_models_dir(store)
    if default is None:
        raise PipelineError(f"{store.display_url}: this store has no models folder: run `mvboot init --models-dir "
                            "DIR` once, with a folder every machine that opens the store can reach")
    return default


def known_models_dir(store: Store) -> Path | None:
    """The models folder when one is known (the setting or the SQLite default), for finding models by file name."""
    return stored_models_dir(store) or default_models_dir(store)


def checkpoint_file(store: Store, spec: str) -> Path:
    """The file a `--model` path names: as given (relative to the current folder) when it exists there, else a
    relative path inside the store's models folder when it exists there, else as given."""
    path = Path(spec).expanduser()
    if path.is_file() or path.is_absolute():
        return path
    home = known_models_dir(store)
    return home / path if home is not None and (home / path).is_file() else path


def _absolute_folder(directory: str | os.PathLike) -> Path:
    text = str(directory)
    if not text.strip():
        raise PipelineError("--models-dir: give a folder")
    folder = Path(text).expanduser().resolve()
    if folder.exists() and not folder.is_dir():
        raise PipelineError(f"--models-dir {directory}: {folder} is a file, not a folder")
    return folder
