"""Advisory locks held as rows of the store's `meta` table, for work that must not run twice at once (finishing a
round: two trainings of one round would write one checkpoint and register two models).

A lock is the row `lock:<name>` holding the holder's pid, host, start time, last heartbeat and a token of its own.
It is taken inside one write transaction (BEGIN IMMEDIATE, so two takers serialise), released when the work ends,
and taken over when its holder is gone: a process of this host that no longer exists (a kill -9 leaves the row
behind), or a holder on another host that has not heartbeated for `STALE_SECONDS` (this process cannot see
another host's processes; a live holder heartbeats every `HEARTBEAT_SECONDS` from a thread of its own).
`clear_lock` removes one by hand (`mvboot round unlock`).
"""

from __future__ import annotations

import json
import logging
import os
import secrets
import socket
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from datetime import datetime

from sqlalchemy import text
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session

from db.models import Meta, utcnow
from db.store.base import StoreCore as Store

log = logging.getLogger("mvboot.locks")

HEARTBEAT_SECONDS = 30.0
# Ten missed heartbeats: a busy database or a stalled disk delays a heartbeat, it does not stop it for minutes.
STALE_SECONDS = 300.0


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


def _now(s: Session) -> datetime:
    """The time heartbeats are written and judged by: the server's clock on PostgreSQL (holders on several hosts
    whose clocks differ agree on it), this machine's for a SQLite file."""
    if s.get_bind().dialect.name == "postgresql":
        return s.execute(text("SELECT timezone('UTC', clock_timestamp())")).scalar_one()
    return utcnow()


def _stamp(t: datetime) -> str:
    return t.isoformat(timespec="seconds")


def _silent_seconds(holder: dict, now: datetime) -> float | None:
    """Seconds since the holder's last heartbeat; None when it has none that can be read (an mvboot without
    heartbeats wrote it: never judged by age)."""
    try:
        return (now - datetime.fromisoformat(str(holder["heartbeat"]))).total_seconds()
    except (KeyError, ValueError, TypeError):
        return None


def _gone_why(holder: dict, host: str, now: datetime) -> str | None:
    """Why the holder is gone (the lock may be taken over), or None while it may still be working."""
    pid = holder.get("pid")
    if holder.get("host") == host:
        return "that process has ended" if isinstance(pid, int) and not _pid_alive(pid) else None
    silent = _silent_seconds(holder, now)
    if silent is not None and silent > STALE_SECONDS:
        return f"no heartbeat for {silent:.0f} s, more than {STALE_SECONDS:g} s"
    return None


def describe(holder: dict, now: datetime | None = None) -> str:
    """'process N on HOST, since T UTC, last heartbeat S s ago' (what is known of it)."""
    out = f"process {holder.get('pid', '?')} on {holder.get('host', '?')}, since {holder.get('since', '?')} UTC"
    silent = None if now is None else _silent_seconds(holder, now)
    if silent is not None:
        out += f", last heartbeat {max(silent, 0):.0f} s ago"
    return out


def _unlock_hint(name: str) -> str:
    kind, _, arg = name.partition(":")
    if kind != "round_finish":
        return ""
    return (f"; a holder on another host is taken over after {STALE_SECONDS:g} s without a heartbeat, or clear it "
            f"by hand with `mvboot round unlock --round {arg}`")


def _read(row: Meta | None) -> dict | None:
    if row is None:
        return None
    try:
        holder = json.loads(row.value)
    except ValueError:
        return {}
    return holder if isinstance(holder, dict) else {}


def _take(store: Store, name: str, what: str) -> str:
    try:
        return _take_once(store, name, what)
    except IntegrityError:  # PostgreSQL: another taker inserted the row between our read and our insert
        return _take_once(store, name, what)  # now the row exists: read it under its lock


def _take_once(store: Store, name: str, what: str) -> str:
    key = f"lock:{name}"
    with store.session(write=True) as s:
        now = _now(s)
        token = secrets.token_hex(8)
        me = {"pid": os.getpid(), "host": socket.gethostname(), "since": _stamp(now), "heartbeat": _stamp(now),
              "token": token}
        row = s.get(Meta, key, with_for_update=True)  # a row lock on PostgreSQL; SQLite's BEGIN IMMEDIATE serialises
        if row is None:
            s.add(Meta(key=key, value=json.dumps(me)))
            s.flush()
            return token
        holder = _read(row)
        why = _gone_why(holder, me["host"], now)
        if why is None:
            raise LockHeld(f"{what} is already running ({describe(holder, now)}); wait for it to end"
                           + _unlock_hint(name))
        log.warning("%s: took over the lock of %s (%s)", what, describe(holder, now), why)
        row.value = json.dumps(me)
        return token


def _mine(row: Meta | None, token: str) -> bool:
    holder = _read(row)
    return bool(holder) and holder.get("token") == token


def _beat(store: Store, key: str, token: str) -> bool:
    """One heartbeat; False when the lock is no longer ours (taken over, or cleared by hand)."""
    with store.session(write=True) as s:
        row = s.get(Meta, key, with_for_update=True)
        if not _mine(row, token):
            return False
        row.value = json.dumps({**_read(row), "heartbeat": _stamp(_now(s))})
        return True


def _heartbeat(store: Store, key: str, token: str, what: str, stop: threading.Event) -> None:
    while not stop.wait(HEARTBEAT_SECONDS):
        try:
            if not _beat(store, key, token):
                log.warning("%s: this process no longer holds its lock (taken over or cleared by hand)", what)
                return
        except Exception as exc:  # noqa: BLE001 - a missed heartbeat is retried; the work goes on
            log.warning("%s: heartbeat of its lock failed (%s); retrying", what, " ".join(str(exc).split())[:200])


def _release(store: Store, key: str, token: str) -> None:
    with store.session(write=True) as s:
        row = s.get(Meta, key, with_for_update=True)
        if _mine(row, token):  # never release a lock another process took over
            s.delete(row)


@contextmanager
def store_lock(store: Store, name: str, what: str) -> Iterator[None]:
    """Hold the store-wide lock `name` for the block, heartbeating; LockHeld (saying `what` runs where) if a live
    process has it."""
    key = f"lock:{name}"
    token = _take(store, name, what)
    stop = threading.Event()
    beat = None
    if not (store.engine.dialect.name == "sqlite" and store.path is None):  # `:memory:`: one connection, one thread
        beat = threading.Thread(target=_heartbeat, args=(store, key, token, what, stop), daemon=True,
                                name=f"mvboot-lock-{name}")
        beat.start()
    try:
        yield
    finally:
        stop.set()
        if beat is not None:
            beat.join()
        _release(store, key, token)


def lock_holder(store: Store, name: str) -> tuple[dict, datetime] | None:
    """(the holder of lock `name`, the time it is judged at), or None when nobody holds it."""
    with store.session() as s:
        holder = _read(s.get(Meta, f"lock:{name}"))
        return None if holder is None else (holder, _now(s))


def live_local_holder(holder: dict) -> bool:
    """Whether the holder is a process of this host that still runs (one that must not be unlocked under it)."""
    pid = holder.get("pid")
    return holder.get("host") == socket.gethostname() and isinstance(pid, int) and _pid_alive(pid)


def clear_lock(store: Store, name: str, holder: dict) -> bool:
    """Remove lock `name` by hand when it is still held by `holder` (as shown to the person who confirmed);
    False when it changed meanwhile. Joins the caller's transaction."""
    with store.session(write=True) as s:
        row = s.get(Meta, f"lock:{name}", with_for_update=True)
        if row is None or _read(row) != holder:
            return False
        s.delete(row)
        return True
