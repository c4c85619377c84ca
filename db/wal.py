"""A damaged or deleted SQLite write-ahead log, found before SQLite opens the store and silently drops what it cannot
read.

SQLite reads a `-wal` file up to its first frame whose salt or running checksum does not match (sqlite.org/wal.html,
"WAL File Format") and treats the rest as never written: after a crash that is the unfinished last transaction,
but when the file was damaged after its commits it is committed work. So, before SQLite touches the file: a header
that is not a WAL header, or a break in the frames followed by frames of the same log that end a transaction
(a commit frame: its "database size" field is set), means committed transactions would be lost; so does a log that
is gone, or shorter, while its index (the `-shm` file) records more committed frames than the database holds. The
store then refuses to open in one line instead of opening without them.
"""

from __future__ import annotations

import struct
from pathlib import Path

MAGIC = (0x377F0682, 0x377F0683)  # low bit: the checksums' byte order (big-endian words when set)
HEADER, FRAME_HEADER = 32, 24


def _checksum(data: bytes, s1: int, s2: int, big_endian: bool) -> tuple[int, int]:
    """SQLite's running WAL checksum over `data` (a multiple of 8 bytes), from (s1, s2)."""
    for x0, x1 in struct.iter_unpack(">2I" if big_endian else "<2I", data):  # the format's own recurrence
        s1 = (s1 + x0 + s2) & 0xFFFFFFFF
        s2 = (s2 + x1 + s1) & 0xFFFFFFFF
    return s1, s2


def index_frames(db_path: str | Path) -> tuple[int, int] | None:
    """(frames the log held at its last commit, frames already copied into the database) from the `-shm` file (the
    log's index, sqlite.org/walformat.html), or None where there is no valid index."""
    try:
        shm = Path(str(db_path) + "-shm").read_bytes()[:136]
    except FileNotFoundError:
        return None
    if len(shm) < 136 or shm[:48] != shm[48:96]:  # the index header is kept twice; unequal: being written
        return None
    for order in "<>":  # the index is in the writer's byte order
        version, _, _, is_init, _, _, mx_frame = struct.unpack(order + "IIIBBHI", shm[:20])
        if version == 3007000 and is_init:
            return mx_frame, struct.unpack(order + "I", shm[96:100])[0]
    return None


def wal_damage(db_path: str | Path) -> str | None:
    """Why the store at `db_path` would lose committed transactions from its `-wal` file, or None (no file, an
    empty one, or one SQLite reads whole up to at most an unfinished last transaction). A log that is gone or
    short while its index says it held commits not yet in the database is damage too."""
    wal = Path(str(db_path) + "-wal")
    index = index_frames(db_path)  # read first: a live log only grows after it
    try:
        data = wal.read_bytes()
    except FileNotFoundError:
        data = b""
    if index is not None and index[0] > index[1]:
        page = struct.unpack(">I", data[8:12])[0] if len(data) >= HEADER else 0
        have = (len(data) - HEADER) // (FRAME_HEADER + page) if page else 0
        if have < index[0]:
            what = "is missing" if not data else f"holds {have} frame(s)"
            return (f"{wal} {what}, but its index {wal.name[:-4]}-shm says {index[0] - index[1]} committed frame(s) "
                    "were not yet in the database: those transactions would be lost")
    if len(data) < HEADER:
        return None  # SQLite writes the header first; a shorter file holds no frame
    magic, _version, page, _seq, salt1, salt2, c1, c2 = struct.unpack(">8I", data[:HEADER])
    frames = (len(data) - HEADER) // (FRAME_HEADER + page) if page in {1 << k for k in range(9, 17)} else 0
    if magic not in MAGIC or not frames:
        return (f"{wal}: not a readable write-ahead log ({len(data)} bytes): the transactions it holds would be "
                "lost" if len(data) > HEADER else None)
    big = bool(magic & 1)
    if _checksum(data[:24], 0, 0, big) != (c1, c2):
        return f"{wal}: its header is damaged: the {frames} frame(s) it holds (committed transactions) would be lost"
    s1, s2 = c1, c2
    size = FRAME_HEADER + page
    for i in range(frames):
        off = HEADER + i * size
        head = data[off:off + FRAME_HEADER]
        _pgno, _commit, f_salt1, f_salt2, f1, f2 = struct.unpack(">6I", head)
        s1, s2 = _checksum(head[:8], s1, s2, big)
        s1, s2 = _checksum(data[off + FRAME_HEADER:off + size], s1, s2, big)
        if (f_salt1, f_salt2) != (salt1, salt2) or (f1, f2) != (s1, s2):
            later = [j for j in range(i + 1, frames) if struct.unpack(">2I", data[
                HEADER + j * size + 8:HEADER + j * size + 16]) == (salt1, salt2) and struct.unpack(
                ">I", data[HEADER + j * size + 4:HEADER + j * size + 8])[0]]
            if later:
                return (f"{wal}: frame {i} of {frames} is damaged and {len(later)} committed transaction(s) after it "
                        "would be lost")
            return None  # an unfinished last transaction: SQLite drops it, as it should
    return None
