"""Advisory locks held as rows of the store's `meta` table, for work that must not run twice at once (finishing a
round: two trainings of one round would write one checkpoint and register two models).

A lock is the row `lock:<name>` holding the holder's pid, host and start time. It is taken inside one write
transaction (BEGIN IMMEDIATE, so two takers serialise), released when the work ends, and taken over when its holder
is a process on this host that no longer exists (a kill -9 leaves the row behind).
"""

from __future__ import annotations

import json
import os
import socket
from collections.abc import Iterator
from contextlib import contextmanager

from sqlalchemy.exc import IntegrityError

from db.models import Meta, utcnow
from db.store import Store


class LockHeld(RuntimeError):
    """Another live process holds the lock; the message names it."""


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # exists, owned by someone else
        return True
    return True


def _holder_gone(holder: dict, host: str) -> bool:
    """True when the holder is a process of this host that has ended (a lock from another host is never judged)."""
    pid = holder.get("pid")
    return holder.get("host") == host and isinstance(pid, int) and not _pid_alive(pid)


def _take(store: Store, key: str, what: str) -> str:
    me = {"pid": os.getpid(), "host": socket.gethostname(), "since": utcnow().isoformat(timespec="seconds")}
    value = json.dumps(me)
    try:
        return _take_once(store, key, what, me, value)
    except IntegrityError:  # PostgreSQL: another taker inserted the row between our read and our insert
        return _take_once(store, key, what, me, value)  # now the row exists: read it under its lock


def _take_once(store: Store, key: str, what: str, me: dict, value: str) -> str:
    with store.session(write=True) as s:
        row = s.get(Meta, key, with_for_update=True)  # a row lock on PostgreSQL; SQLite's BEGIN IMMEDIATE serialises
        if row is None:
            s.add(Meta(key=key, value=value))
            s.flush()
            return value
        try:
            holder = json.loads(row.value)
        except ValueError:
            holder = {}
        if not isinstance(holder, dict) or not _holder_gone(holder, me["host"]):
            h = holder if isinstance(holder, dict) else {}
            raise LockHeld(f"{what} is already running (process {h.get('pid', '?')} on {h.get('host', '?')}, "
                           f"since {h.get('since', '?')} UTC); wait for it to end")
        row.value = value  # its holder died without releasing it
        return value


def _release(store: Store, key: str, value: str) -> None:
    with store.session(write=True) as s:
        row = s.get(Meta, key)
        if row is not None and row.value == value:  # never release a lock another process took over
            s.delete(row)


@contextmanager
def store_lock(store: Store, name: str, what: str) -> Iterator[None]:
    """Hold the store-wide lock `name` for the block; LockHeld (saying `what` runs where) if a live process has it."""
    key = f"lock:{name}"
    value = _take(store, key, what)
    try:
        yield
    finally:
        _release(store, key, value)
