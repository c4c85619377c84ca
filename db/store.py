"""The mvboot store: one SQLAlchemy engine, a session per call, numpy in and out.

    store = Store.open(args.db)            # --db PATH, else $MVBOOT_DB (a URL or path), else ./mvboot.db
    rig = store.rig(capture_id)            # core.camera.Rig in view order V
    grid = store.image_grid(capture_id)    # (F, V) image ids, paths, status
    store.bulk_add_detections(model_id, image_ids, keypoints, confidence, boxes)
    det = store.get_detections(capture_id, model_id)   # det.keypoints (F, V, 21, 2) NaN where missing

Every public method runs in its own transaction and commits before it returns, so it is safe to call from
several threads (the viser UI) and processes. On SQLite: WAL journal, foreign keys on, busy_timeout, and
writes take the write lock up front (BEGIN IMMEDIATE) so concurrent claims serialise instead of failing.
Nothing is ever deleted (see db.models).
"""

from __future__ import annotations

import os
from collections.abc import Callable, Iterable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field
from datetime import datetime, timedelta
from pathlib import Path
from typing import Any

import numpy as np
from sqlalchemy import Connection, func, inspect, select, tuple_, update
from sqlalchemy.exc import DBAPIError
from sqlalchemy.orm import Session, sessionmaker

from core.camera import Camera as CoreCamera
from core.camera import Rig
from core.skeleton import FINGER_NAMES
from db.arrays import NDArray, decode_many, encode_many, raw
from db.engine import (  # noqa: F401 - the store's errors and URL rules, also importable from here
    DEFAULT_DB,
    ENV_VAR,
    LeaseError,
    SchemaVersionError,
    StaleVerdictError,
    StoreError,
    _make_engine,
    database_url,
    resolve_url,
)
from db.models import (
    DECISIONS,
    IMAGE_STATUSES,
    LABEL_SOURCES,
    SCHEMA_VERSION,
    UNDO,
    Base,
    Body3D,
    Camera,
    Candidate,
    Capture,
    Detection,
    Frame,
    Hand2DGT,
    Hand3D,
    Image,
    Label,
    Meta,
    Model,
    P,
    Round,
    Triangulation,
    Verdict,
    utcnow,
)

_CHUNK = 500  # ids per IN (...) list
# A claim lasts this long without a heartbeat (`renew_lease`); a closed or frozen tab frees its frame soon after.
LEASE_SECONDS = 60.0

# Schema migrations: MIGRATIONS[v](connection) upgrades a database from version v to v + 1 (run in one
# transaction on open). A version with no path to SCHEMA_VERSION raises SchemaVersionError.
def _labels_name_their_producing_round(conn: Connection) -> None:
    """1 → 2: a bootstrap label's round_index held the training-set index (producing round + 1); it now names the
    round that produced it, read from the label's triangulation."""
    conn.exec_driver_sql(
        'UPDATE label SET round_index = (SELECT r."index" FROM triangulation t JOIN "round" r '
        "ON r.id = t.round_id WHERE t.id = label.triangulation_id) "
        "WHERE source = 'bootstrap' AND triangulation_id IS NOT NULL")


MIGRATIONS: dict[int, Callable[[Connection], None]] = {1: _labels_name_their_producing_round}



def _set_fields(row, scalars: dict[str, Any], dicts: dict[str, dict[str, Any] | None], merge: bool) -> None:
    """Set the given (non-None) columns of an ORM row; JSON dicts are merged into the stored ones unless not merge."""
    for attr, value in scalars.items():
        if value is not None:
            setattr(row, attr, value)
    for attr, value in dicts.items():
        if value is not None:
            setattr(row, attr, {**(getattr(row, attr) if merge else {}), **_jsonable(value)})

@dataclass
class ImageGrid:
    """The images of a capture on its (F, V) grid. `image_ids` is -1 where no row exists."""

    frame_ids: np.ndarray  # (F,)
    frame_numbers: np.ndarray  # (F,)
    camera_names: list[str]  # (V,)
    image_ids: np.ndarray  # (F, V) int64
    ok: np.ndarray  # (F, V) bool: status 'ok'
    paths: list[list[str | None]]  # [F][V] absolute paths
    status: list[list[str | None]]  # [F][V]


@dataclass
class ImageRow:
    id: int
    capture_id: int
    frame_id: int | None
    frame_number: int | None
    camera_index: int | None
    camera_name: str | None
    path: str  # absolute
    width: int | None
    height: int | None
    status: str
    message: str | None
    extra: dict[str, Any] = field(default_factory=dict)


@dataclass
class DetectionArrays:
    """Detections of one model on a capture's (F, V) grid; NaN keypoints/boxes and 0 confidence where missing."""

    frame_ids: np.ndarray  # (F,)
    frame_numbers: np.ndarray  # (F,)
    image_ids: np.ndarray  # (F, V), -1 where no image row
    keypoints: np.ndarray  # (F, V, 21, 2) float32
    confidence: np.ndarray  # (F, V, 21) float32
    boxes: np.ndarray  # (F, V, 4) float32
    found: np.ndarray  # (F, V) bool: a detection row exists


@dataclass
class TriangulationArrays:
    ids: np.ndarray  # (N,)
    frame_ids: np.ndarray  # (N,)
    frame_numbers: np.ndarray  # (N,)
    capture_ids: np.ndarray  # (N,)
    persons: np.ndarray  # (N,)
    hands: np.ndarray  # (N,)
    points: np.ndarray  # (N, 21, 3)
    inliers: np.ndarray  # (N, V, 21) bool
    reproj_error: np.ndarray  # (N, 21)
    residuals: np.ndarray  # (N, V, 21), NaN where not stored
    scores: np.ndarray  # (N,)
    passed: np.ndarray  # (N,) bool
    filters: list[dict[str, Any]]


@dataclass
class CandidateInfo:
    id: int
    round_id: int
    round_index: int
    capture_id: int
    frame_id: int
    frame_number: int
    person: int
    hand: int
    rank: int
    triangulation_id: int | None
    decision: str | None
    lease_reviewer: str | None
    lease_expires_at: datetime | None
    verdict_id: int | None = None  # head of the verdict chain (undo rows included): the state a verdict is based on


@dataclass
class EffectiveVerdict:
    verdict_id: int
    candidate_id: int
    frame_id: int
    person: int
    hand: int
    triangulation_id: int | None
    decision: str
    rejected_fingers: dict[str, Any]
    reason: str | None
    reviewer: str
    seconds: float | None
    created_at: datetime


@dataclass
class LabelArrays:
    """Training labels (not superseded, on 'ok' images)."""

    label_ids: np.ndarray  # (N,)
    image_ids: np.ndarray  # (N,)
    paths: list[str]  # absolute
    sizes: np.ndarray  # (N, 2) width, height
    persons: np.ndarray
    hands: np.ndarray
    keypoints: np.ndarray  # (N, 21, 2)
    weight: np.ndarray  # (N, 21)
    visible: np.ndarray  # (N, 21) bool
    sources: list[str]
    round_index: np.ndarray  # (N,), -1 for manual labels
    triangulation_ids: np.ndarray  # (N,), -1 where none
    verdict_ids: np.ndarray  # (N,), -1 where none
    camera_names: list[str | None] = field(default_factory=list)


def _jsonable(obj: Any) -> Any:
    """JSON-safe copy of dicts/lists holding numpy scalars or arrays."""
    if isinstance(obj, dict):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return _jsonable(obj.tolist())
    if isinstance(obj, np.bool_):
        return bool(obj)
    if isinstance(obj, np.integer):
        return int(obj)
    if isinstance(obj, np.floating | float):
        f = float(obj)
        return f if np.isfinite(f) else None
    return obj


def _per_row(value: int | Sequence[int] | np.ndarray | None, n: int, default: int = 0) -> np.ndarray:
    if value is None:
        return np.full(n, default, dtype=np.int64)
    arr = np.asarray(value, dtype=np.int64)
    if arr.ndim == 0:
        return np.full(n, int(arr), dtype=np.int64)
    if arr.shape != (n,):
        raise StoreError(f"expected {n} values, got shape {arr.shape}")
    return arr


def _opt_ids(value: Sequence[int | None] | np.ndarray | None, n: int) -> list[int | None]:
    if value is None:
        return [None] * n
    out = [None if v is None or (isinstance(v, int | np.integer) and v < 0) else int(v) for v in value]
    if len(out) != n:
        raise StoreError(f"expected {n} ids, got {len(out)}")
    return out


def _chunks(seq: Sequence, size: int = _CHUNK) -> Iterator[Sequence]:
    for i in range(0, len(seq), size):
        yield seq[i:i + size]


def _check_shape(name: str, arr: np.ndarray, shape: tuple[int | None, ...]) -> None:
    if arr.ndim != len(shape) or any(s is not None and s != a for s, a in zip(shape, arr.shape, strict=True)):
        want = "(" + ", ".join("N" if s is None else str(s) for s in shape) + ")"
        raise StoreError(f"{name} has shape {arr.shape}, expected {want}")


class Store:
    """The store API. Open with `Store.open(db)` or `Store(url_or_path)`."""

    def __init__(self, db: str | os.PathLike | None = None, create: bool = True):
        url, self.path = database_url(db)
        self.url = resolve_url(db)
        if not create and self.path is not None and not self.path.exists():
            raise StoreError(f"{self.path}: no mvboot store here (create one with `mvboot init --db {self.path}`, "
                             "or check the path)")
        if create and self.path is not None and not self.path.parent.is_dir():
            raise StoreError(f"{self.path}: cannot open the database: folder {self.path.parent} does not exist")
        self.engine = _make_engine(url, self.path)
        self._read = sessionmaker(bind=self.engine, expire_on_commit=False)
        self._write = sessionmaker(bind=self.engine.execution_options(mvboot_write=True), expire_on_commit=False)
        try:
            self._check_schema(create)
        except DBAPIError as exc:
            self.engine.dispose()
            raise StoreError(f"{self.url}: cannot open the database: {exc.orig}") from None
        except BaseException:
            self.engine.dispose()
            raise

    @classmethod
    def open(cls, db: str | os.PathLike | None = None, create: bool = True) -> Store:
        """The store at `db`; with create=False a missing one is a StoreError naming `mvboot init`."""
        return cls(db, create=create)

    def close(self) -> None:
        self.engine.dispose()

    def __enter__(self) -> Store:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"Store({self.url!r})"

    @contextmanager
    def session(self, write: bool = False) -> Iterator[Session]:
        """One transaction: committed on success, rolled back on any exception."""
        maker = self._write if write else self._read
        with maker() as s, s.begin():
            yield s

    # -- schema -------------------------------------------------------------------------------------------
    def _check_schema(self, create: bool) -> None:
        tables = set(inspect(self.engine).get_table_names())
        if "meta" not in tables:
            if tables:
                raise StoreError(f"{self.url}: not an mvboot database (it has tables {sorted(tables)[:5]} "
                                 "but no 'meta' table)")
            if not create:
                raise StoreError(f"{self.url}: no mvboot database here (run `mvboot init`)")
            with self.session(write=True) as s:
                Base.metadata.create_all(s.connection())
                if s.get(Meta, "schema_version") is None:
                    s.add(Meta(key="schema_version", value=str(SCHEMA_VERSION)))
                    s.add(Meta(key="created_at", value=utcnow().isoformat()))
            return
        version = self.schema_version()
        if version is not None and version < SCHEMA_VERSION and all(v in MIGRATIONS
                                                                    for v in range(version, SCHEMA_VERSION)):
            with self.session(write=True) as s:  # one transaction: all steps or none
                current = int(s.get(Meta, "schema_version").value)
                for v in range(current, SCHEMA_VERSION):
                    MIGRATIONS[v](s.connection())
                s.get(Meta, "schema_version").value = str(SCHEMA_VERSION)
            version = self.schema_version()
        if version != SCHEMA_VERSION:
            raise SchemaVersionError(
                f"{self.url}: database schema version {version} but this mvboot uses version {SCHEMA_VERSION}; "
                "no migration is known between them (use a matching mvboot, or a new --db)")
        self._check_tables()

    def _check_tables(self) -> None:
        """StoreError naming what is missing when a table or column of the schema is gone (a damaged store)."""
        insp = inspect(self.engine)
        have = set(insp.get_table_names())
        missing = sorted(set(Base.metadata.tables) - have)
        if missing:
            raise StoreError(f"{self.url}: damaged mvboot database: table(s) {', '.join(missing)} missing "
                             "(restore a backup, or start a new store with another --db)")
        for name, table in Base.metadata.tables.items():
            cols = {c["name"] for c in insp.get_columns(name)}
            lost = [c.name for c in table.columns if c.name not in cols]
            if lost:
                raise StoreError(f"{self.url}: damaged mvboot database: table {name} lacks column(s) "
                                 f"{', '.join(lost)} (restore a backup, or start a new store with another --db)")

    def schema_version(self) -> int | None:
        with self.session() as s:
            row = s.get(Meta, "schema_version")
            if row is None:
                return None
            try:
                return int(row.value)
            except ValueError:
                raise SchemaVersionError(f"{self.url}: unreadable schema version {row.value!r}") from None

    def journal_mode(self) -> str:
        with self.engine.connect() as conn:
            if self.engine.dialect.name != "sqlite":
                return ""
            return str(conn.exec_driver_sql("PRAGMA journal_mode").scalar())

    # -- captures, cameras, frames, images ---------------------------------------------------------------
    def add_capture(self, name: str, root: str | os.PathLike, kind: str = "panoptic", *, unit: str = "cm",
                    unit_m: float = 0.01, calibration_file: str | None = None,
                    meta: dict[str, Any] | None = None) -> Capture:
        """Get or create the capture keyed by its absolute `root`; updates name/kind/unit/meta."""
        root = str(Path(root).resolve())
        with self.session(write=True) as s:
            return self._upsert_capture(s, name, root, kind, unit, unit_m, calibration_file, meta)

    @staticmethod
    def _upsert_capture(s: Session, name, root, kind, unit, unit_m, calibration_file, meta) -> Capture:
        cap = s.scalar(select(Capture).where(Capture.root == root))
        if cap is None:
            cap = Capture(name=name, root=root, kind=kind, unit=unit, unit_m=unit_m,
                          calibration_file=calibration_file, meta=_jsonable(meta or {}))
            s.add(cap)
        else:
            cap.name, cap.kind, cap.unit, cap.unit_m = name, kind, unit, unit_m
            cap.calibration_file = calibration_file
            if meta is not None:
                cap.meta = _jsonable(meta)
        s.flush()
        return cap

    def get_capture(self, key: int | str) -> Capture | None:
        """By id, by absolute root path, or by name (the first one with that name)."""
        with self.session() as s:
            if isinstance(key, int):
                return s.get(Capture, key)
            root = str(Path(key).resolve()) if os.sep in key or Path(key).exists() else None
            cap = s.scalar(select(Capture).where(Capture.root == root)) if root else None
            return cap or s.scalar(select(Capture).where(Capture.name == key).order_by(Capture.id))

    def captures(self) -> list[Capture]:
        with self.session() as s:
            return list(s.scalars(select(Capture).order_by(Capture.id)))

    def _capture_id(self, s: Session, capture: int | Capture) -> int:
        cid = capture.id if isinstance(capture, Capture) else int(capture)
        if s.get(Capture, cid) is None:
            raise StoreError(f"no capture with id {cid}")
        return cid

    def set_cameras(self, capture_id: int, rig: Rig, types: Sequence[str] | None = None) -> list[int]:
        """Store the rig of a capture (first time), or check it is unchanged (later): ids in view order."""
        with self.session(write=True) as s:
            return self._set_cameras(s, capture_id, rig, types)

    @staticmethod
    def _set_cameras(s: Session, capture_id: int, rig: Rig, types: Sequence[str] | None = None) -> list[int]:
        existing = list(s.scalars(select(Camera).where(Camera.capture_id == capture_id).order_by(Camera.index)))
        if existing:
            problems = []
            if [c.name for c in existing] != rig.names:
                problems.append(f"camera names {[c.name for c in existing][:4]}... vs {rig.names[:4]}...")
            else:
                for row, cam in zip(existing, rig, strict=True):
                    same = (row.width == cam.width and row.height == cam.height and np.allclose(row.K, cam.K)
                            and np.allclose(row.R, cam.R) and np.allclose(row.t, cam.t)
                            and np.allclose(row.dist, cam.dist))
                    if not same:
                        problems.append(f"camera {cam.name} differs")
            if problems:
                raise StoreError(f"capture {capture_id}: the calibration changed since it was imported "
                                 f"({'; '.join(problems[:3])}); import it as a new capture instead")
            return [c.id for c in existing]
        rows = []
        for i, cam in enumerate(rig):
            rows.append(Camera(capture_id=capture_id, index=i, name=cam.name or f"{i:02d}",
                               type=types[i] if types else "hd", width=cam.width, height=cam.height,
                               K=cam.K, R=cam.R, t=cam.t, dist=cam.dist))
        s.add_all(rows)
        s.flush()
        return [r.id for r in rows]

    def rig(self, capture_id: int) -> Rig:
        """The capture's cameras as a core.camera.Rig, in view order (the V axis of every array)."""
        with self.session() as s:
            rows = list(s.scalars(select(Camera).where(Camera.capture_id == capture_id).order_by(Camera.index)))
        if not rows:
            raise StoreError(f"capture {capture_id} has no cameras")
        return Rig(CoreCamera(K=r.K, R=r.R, t=r.t, dist=r.dist, width=r.width, height=r.height, name=r.name)
                   for r in rows)

    def camera_ids(self, capture_id: int) -> list[int]:
        with self.session() as s:
            return list(s.scalars(select(Camera.id).where(Camera.capture_id == capture_id).order_by(Camera.index)))

    def add_frames(self, capture_id: int, numbers: Iterable[int]) -> dict[int, int]:
        """Get or create frames by number: {number: frame id}."""
        with self.session(write=True) as s:
            return self._add_frames(s, capture_id, numbers)

    @staticmethod
    def _add_frames(s: Session, capture_id: int, numbers: Iterable[int]) -> dict[int, int]:
        numbers = sorted({int(n) for n in numbers})
        have = dict(s.execute(select(Frame.number, Frame.id).where(Frame.capture_id == capture_id)).all())
        new = [{"capture_id": capture_id, "number": n} for n in numbers if n not in have]
        if new:
            s.execute(Frame.__table__.insert(), new)
            have = dict(s.execute(select(Frame.number, Frame.id).where(Frame.capture_id == capture_id)).all())
        return {n: have[n] for n in numbers}

    def frames(self, capture_id: int) -> tuple[np.ndarray, np.ndarray]:
        """(frame ids (F,), frame numbers (F,)) in frame-number order (the F axis of every array)."""
        with self.session() as s:
            rows = s.execute(select(Frame.id, Frame.number).where(Frame.capture_id == capture_id)
                             .order_by(Frame.number)).all()
        arr = np.array([tuple(r) for r in rows], dtype=np.int64).reshape(-1, 2)
        return arr[:, 0].copy(), arr[:, 1].copy()

    def add_images(self, capture_id: int, paths: Sequence[str], *, frame_ids: Sequence[int | None] | None = None,
                   camera_ids: Sequence[int | None] | None = None, widths: Sequence[int | None] | None = None,
                   heights: Sequence[int | None] | None = None, statuses: Sequence[str] | None = None,
                   messages: Sequence[str | None] | None = None) -> list[int]:
        """Upsert images by (capture, path relative to the capture root); returns their ids in input order."""
        with self.session(write=True) as s:
            return self._add_images(s, capture_id, paths, frame_ids, camera_ids, widths, heights, statuses, messages)

    @staticmethod
    def _add_images(s: Session, capture_id, paths, frame_ids, camera_ids, widths, heights, statuses,
                    messages) -> list[int]:
        n = len(paths)
        frame_ids = list(frame_ids) if frame_ids is not None else [None] * n
        camera_ids = list(camera_ids) if camera_ids is not None else [None] * n
        widths = list(widths) if widths is not None else [None] * n
        heights = list(heights) if heights is not None else [None] * n
        statuses = list(statuses) if statuses is not None else ["unchecked"] * n
        messages = list(messages) if messages is not None else [None] * n
        for st in set(statuses):
            if st not in IMAGE_STATUSES:
                raise StoreError(f"unknown image status {st!r} (one of {IMAGE_STATUSES})")
        now = utcnow()
        rows = [{"capture_id": capture_id, "frame_id": frame_ids[i], "camera_id": camera_ids[i], "path": str(paths[i]),
                 "width": widths[i], "height": heights[i], "status": statuses[i], "message": messages[i],
                 "checked_at": now if statuses[i] != "unchecked" else None} for i in range(n)]
        _upsert(s, Image, rows, ["capture_id", "path"],
                ["frame_id", "camera_id", "width", "height", "status", "message", "checked_at"])
        ids = dict(s.execute(select(Image.path, Image.id).where(Image.capture_id == capture_id)).all())
        return [ids[str(p)] for p in paths]

    def mark_image(self, image_id: int, status: str, message: str | None = None) -> None:
        """Record that an image is missing/corrupt (e.g. cv2.imread failed during detection), or ok again."""
        if status not in IMAGE_STATUSES:
            raise StoreError(f"unknown image status {status!r} (one of {IMAGE_STATUSES})")
        with self.session(write=True) as s:
            img = s.get(Image, image_id)
            if img is None:
                raise StoreError(f"no image with id {image_id}")
            img.status, img.message, img.checked_at = status, message, utcnow()

    def image_grid(self, capture_id: int) -> ImageGrid:
        """Every frame × camera of the capture: image ids, absolute paths, status."""
        frame_ids, numbers = self.frames(capture_id)
        with self.session() as s:
            cap = s.get(Capture, capture_id)
            if cap is None:
                raise StoreError(f"no capture with id {capture_id}")
            cams = s.execute(select(Camera.id, Camera.index, Camera.name).where(Camera.capture_id == capture_id)
                             .order_by(Camera.index)).all()
            rows = s.execute(select(Image.id, Image.frame_id, Image.camera_id, Image.path, Image.status)
                             .where(Image.capture_id == capture_id, Image.frame_id.is_not(None),
                                    Image.camera_id.is_not(None))).all()
        F, V = len(frame_ids), len(cams)
        f_of = {int(f): i for i, f in enumerate(frame_ids)}
        v_of = {c.id: c.index for c in cams}
        ids = np.full((F, V), -1, dtype=np.int64)
        ok = np.zeros((F, V), dtype=bool)
        paths: list[list[str | None]] = [[None] * V for _ in range(F)]
        status: list[list[str | None]] = [[None] * V for _ in range(F)]
        root = cap.root.rstrip("/\\") + os.sep
        for r in rows:
            f, v = f_of[r.frame_id], v_of[r.camera_id]
            ids[f, v] = r.id
            ok[f, v] = r.status == "ok"
            paths[f][v] = root + r.path
            status[f][v] = r.status
        return ImageGrid(frame_ids, numbers, [c.name for c in cams], ids, ok, paths, status)

    def _id_grid(self, capture_id: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(frame ids (F,), frame numbers (F,), image ids (F, V) with -1 where none), vectorised."""
        frame_ids, numbers = self.frames(capture_id)
        with self.session() as s:
            V = s.scalar(select(func.count()).select_from(Camera).where(Camera.capture_id == capture_id)) or 0
            rows = s.execute(select(Image.id, Image.frame_id, Camera.index).join(Camera, Camera.id == Image.camera_id)
                             .where(Image.capture_id == capture_id, Image.frame_id.is_not(None))).all()
        ids = np.full((len(frame_ids), V), -1, dtype=np.int64)
        if rows:
            a = np.array([tuple(r) for r in rows], dtype=np.int64)
            order = np.argsort(frame_ids)
            ids[order[np.searchsorted(frame_ids, a[:, 1], sorter=order)], a[:, 2]] = a[:, 0]
        return frame_ids, numbers, ids

    def images(self, capture_id: int | None = None, *, status: str | None = None,
               frame_ids: Sequence[int] | None = None, image_ids: Sequence[int] | None = None) -> list[ImageRow]:
        """Image rows with absolute paths, ordered by frame number then view."""
        q = (select(Image, Frame.number, Camera.index, Camera.name, Capture.root)
             .join(Capture, Capture.id == Image.capture_id)
             .outerjoin(Frame, Frame.id == Image.frame_id).outerjoin(Camera, Camera.id == Image.camera_id))
        if capture_id is not None:
            q = q.where(Image.capture_id == capture_id)
        if status is not None:
            q = q.where(Image.status == status)
        if frame_ids is not None:
            q = q.where(Image.frame_id.in_([int(f) for f in frame_ids]))
        if image_ids is not None:
            q = q.where(Image.id.in_([int(i) for i in image_ids]))
        q = q.order_by(Image.capture_id, Frame.number, Camera.index, Image.path)
        with self.session() as s:
            out = []
            for img, number, cidx, cname, root in s.execute(q):
                out.append(ImageRow(img.id, img.capture_id, img.frame_id, number, cidx, cname,
                                    str(Path(root) / img.path), img.width, img.height, img.status, img.message,
                                    dict(img.extra or {})))
        return out

    # -- capture ground truth and body joints --------------------------------------------------------------
    def get_hands3d(self, capture_id: int, person: int = 0, source: str | None = None
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(frame ids (F,), points (F, 2, 21, 3) NaN where absent, score (F, 2, 21) NaN where absent) for the
        capture's frames (hand axis 0 right, 1 left), from the capture's own 3D hand files."""
        frame_ids, _ = self.frames(capture_id)
        f_of = {int(f): i for i, f in enumerate(frame_ids)}
        pts = np.full((len(frame_ids), 2, P, 3), np.nan)
        score = np.full((len(frame_ids), 2, P), np.nan, dtype=np.float32)
        q = (select(Hand3D.frame_id, Hand3D.hand, raw(Hand3D.points), raw(Hand3D.score))
             .join(Frame, Frame.id == Hand3D.frame_id)
             .where(Frame.capture_id == capture_id, Hand3D.person == person))
        if source is not None:
            q = q.where(Hand3D.source == source)
        with self.session() as s:
            rows = s.execute(q).all()
        if rows:
            fi = np.array([f_of[r[0]] for r in rows])
            hi = np.array([r[1] for r in rows])
            pts[fi, hi] = decode_many([r[2] for r in rows], "<f8", (P, 3))
            have = [i for i, r in enumerate(rows) if r[3] is not None]
            if have:
                score[fi[have], hi[have]] = decode_many([rows[i][3] for i in have], "<f4", (P,))
        return frame_ids, pts, score

    def get_bodies(self, capture_id: int) -> dict[int, tuple[np.ndarray, np.ndarray]]:
        """{frame id: (body ids (B,), joints (B, 19, 4) x y z confidence)} for frames with body files."""
        with self.session() as s:
            rows = s.execute(select(Body3D.frame_id, Body3D.body_id, raw(Body3D.joints))
                             .join(Frame, Frame.id == Body3D.frame_id).where(Frame.capture_id == capture_id)
                             .order_by(Body3D.frame_id, Body3D.body_id)).all()
        out: dict[int, tuple[list, list]] = {}
        for fid, bid, blob in rows:
            out.setdefault(fid, ([], []))
            out[fid][0].append(bid)
            out[fid][1].append(blob)
        return {f: (np.array(b, dtype=np.int64), decode_many(j, "<f4", (19, 4))) for f, (b, j) in out.items()}

    def get_gt_hands2d(self, capture_id: int) -> dict[str, np.ndarray]:
        """Synthetic 2D ground truth on the (F, V) grid: points (F, V, 2, 21, 2) NaN where absent, visible and
        in_image (F, V, 2, 21) bool, azimuth_deg, elevation_deg and hand_size_px (F, V, 2), has (F, V, 2) bool,
        frame_ids (F,)."""
        grid = self.image_grid(capture_id)
        F, V = grid.image_ids.shape
        pos = {int(i): (f, v) for (f, v), i in np.ndenumerate(grid.image_ids) if i >= 0}
        out = {"frame_ids": grid.frame_ids, "points": np.full((F, V, 2, P, 2), np.nan, dtype=np.float32),
               "visible": np.zeros((F, V, 2, P), bool), "in_image": np.zeros((F, V, 2, P), bool),
               "azimuth_deg": np.full((F, V, 2), np.nan), "elevation_deg": np.full((F, V, 2), np.nan),
               "hand_size_px": np.full((F, V, 2), np.nan),
               "has": np.zeros((F, V, 2), bool)}
        with self.session() as s:
            rows = s.execute(select(Hand2DGT.image_id, Hand2DGT.hand, raw(Hand2DGT.points), raw(Hand2DGT.visible),
                                    raw(Hand2DGT.in_image), Hand2DGT.azimuth_deg, Hand2DGT.elevation_deg,
                                    Hand2DGT.hand_size_px)
                             .join(Image, Image.id == Hand2DGT.image_id).where(Image.capture_id == capture_id)).all()
        if rows:
            fv = np.array([pos[r[0]] for r in rows])
            h = np.array([r[1] for r in rows])
            idx = (fv[:, 0], fv[:, 1], h)
            out["points"][idx] = decode_many([r[2] for r in rows], "<f4", (P, 2))
            out["visible"][idx] = decode_many([r[3] for r in rows], "|b1", (P,))
            out["in_image"][idx] = decode_many([r[4] for r in rows], "|b1", (P,))
            out["azimuth_deg"][idx] = np.array([np.nan if r[5] is None else r[5] for r in rows])
            out["elevation_deg"][idx] = np.array([np.nan if r[6] is None else r[6] for r in rows])
            out["hand_size_px"][idx] = np.array([np.nan if r[7] is None else r[7] for r in rows])
            out["has"][idx] = True
        return out

    # -- models -------------------------------------------------------------------------------------------
    def add_model(self, name: str, *, path: str | None = None, architecture: str | None = None,
                  parent_id: int | None = None, training_set: dict[str, Any] | None = None,
                  metrics: dict[str, Any] | None = None, exist_ok: bool = True) -> Model:
        """Register a detector checkpoint. With exist_ok, an existing model of that name is returned unchanged."""
        with self.session(write=True) as s:
            m = s.scalar(select(Model).where(Model.name == name))
            if m is not None:
                if not exist_ok:
                    raise StoreError(f"a model named {name!r} exists (id {m.id})")
                return m
            m = Model(name=name, path=path, architecture=architecture, parent_id=parent_id,
                      training_set=_jsonable(training_set or {}), metrics=_jsonable(metrics or {}))
            s.add(m)
            s.flush()
            return m

    def get_model(self, key: int | str) -> Model | None:
        with self.session() as s:
            if isinstance(key, int):
                return s.get(Model, key)
            return s.scalar(select(Model).where(Model.name == key))

    def models(self) -> list[Model]:
        with self.session() as s:
            return list(s.scalars(select(Model).order_by(Model.id)))

    def update_model(self, model_id: int, *, path: str | None = None, architecture: str | None = None,
                     training_set: dict[str, Any] | None = None, metrics: dict[str, Any] | None = None,
                     merge: bool = True) -> Model:
        """Set the given fields; dicts are merged into the stored ones unless merge=False."""
        with self.session(write=True) as s:
            m = s.get(Model, model_id)
            if m is None:
                raise StoreError(f"no model with id {model_id}")
            _set_fields(m, {"path": path, "architecture": architecture},
                        {"training_set": training_set, "metrics": metrics}, merge)
            s.flush()
            return m

    # -- rounds -------------------------------------------------------------------------------------------
    def add_round(self, index: int, *, model_in_id: int | None = None, params: dict[str, Any] | None = None,
                  exist_ok: bool = True) -> Round:
        """Create round `index` (or return the existing one, unchanged, with exist_ok)."""
        with self.session(write=True) as s:
            r = s.scalar(select(Round).where(Round.index == index))
            if r is not None:
                if not exist_ok:
                    raise StoreError(f"round {index} exists (id {r.id}, status {r.status})")
                return r
            r = Round(index=index, model_in_id=model_in_id, params=_jsonable(params or {}))
            s.add(r)
            s.flush()
            return r

    def get_round(self, index: int | None = None, *, id: int | None = None) -> Round | None:
        """By index, by id, or (neither) the latest round."""
        with self.session() as s:
            if id is not None:
                return s.get(Round, id)
            if index is not None:
                return s.scalar(select(Round).where(Round.index == index))
            return s.scalar(select(Round).order_by(Round.index.desc()).limit(1))

    def rounds(self) -> list[Round]:
        with self.session() as s:
            return list(s.scalars(select(Round).order_by(Round.index)))

    def update_round(self, round_id: int, *, status: str | None = None, model_in_id: int | None = None,
                     model_out_id: int | None = None, params: dict[str, Any] | None = None,
                     counts: dict[str, Any] | None = None, metrics: dict[str, Any] | None = None,
                     merge: bool = True) -> Round:
        """Set the given fields; dicts are merged into the stored ones unless merge=False."""
        with self.session(write=True) as s:
            r = s.get(Round, round_id)
            if r is None:
                raise StoreError(f"no round with id {round_id}")
            _set_fields(r, {"status": status, "model_in_id": model_in_id, "model_out_id": model_out_id},
                        {"params": params, "counts": counts, "metrics": metrics}, merge)
            s.flush()
            return r

    # -- detections ---------------------------------------------------------------------------------------
    def bulk_add_detections(self, model_id: int, image_ids: Sequence[int] | np.ndarray, keypoints: np.ndarray,
                            confidence: np.ndarray, boxes: np.ndarray | None = None, *,
                            hands: int | Sequence[int] = 0, persons: int | Sequence[int] = 0,
                            replace: bool = True) -> int:
        """Store N detections at once: keypoints (N, 21, 2) full-image pixels, confidence (N, 21), boxes (N, 4)
        crop boxes x0 y0 x1 y1. One transaction. An existing (model, image, person, hand) row is overwritten
        when replace, else kept. Returns N."""
        image_ids = np.asarray(image_ids, dtype=np.int64).ravel()
        n = len(image_ids)
        kp = np.asarray(keypoints, dtype=np.float32)
        cf = np.asarray(confidence, dtype=np.float32)
        _check_shape("keypoints", kp, (n, P, 2))
        _check_shape("confidence", cf, (n, P))
        bx = None if boxes is None else np.asarray(boxes, dtype=np.float32)
        if bx is not None:
            _check_shape("boxes", bx, (n, 4))
        if n == 0:
            return 0
        hands_a, persons_a = _per_row(hands, n), _per_row(persons, n)
        kb, cb = encode_many(kp, "<f4"), encode_many(cf, "<f4")
        bb = encode_many(bx, "<f4") if bx is not None else [None] * n
        now = utcnow()
        rows = [{"model_id": model_id, "image_id": int(image_ids[i]), "person": int(persons_a[i]),
                 "hand": int(hands_a[i]), "keypoints": kb[i], "confidence": cb[i], "box": bb[i], "created_at": now}
                for i in range(n)]
        with self.session(write=True) as s:
            _upsert(s, Detection, rows, ["model_id", "image_id", "person", "hand"],
                    ["keypoints", "confidence", "box", "created_at"] if replace else [])
        return n

    def detected_image_ids(self, model_id: int, capture_id: int | None = None, *, hand: int | None = None,
                           person: int | None = None) -> set[int]:
        """Images that already have a detection by this model (to resume an interrupted detection pass)."""
        q = select(Detection.image_id).where(Detection.model_id == model_id)
        if capture_id is not None:
            q = q.join(Image, Image.id == Detection.image_id).where(Image.capture_id == capture_id)
        if hand is not None:
            q = q.where(Detection.hand == hand)
        if person is not None:
            q = q.where(Detection.person == person)
        with self.session() as s:
            return set(s.scalars(q.distinct()))

    def get_detections(self, capture_id: int, model_id: int, *, hand: int = 0, person: int = 0,
                       frame_ids: Sequence[int] | None = None) -> DetectionArrays:
        """Detections on the capture's (F, V) grid (F in frame-number order, or `frame_ids` order)."""
        fids, numbers, ids = self._id_grid(capture_id)
        if frame_ids is not None:
            row_of = {int(f): i for i, f in enumerate(fids)}
            try:
                sel = np.array([row_of[int(f)] for f in frame_ids], dtype=np.int64)
            except KeyError as exc:
                raise StoreError(f"frame id {exc.args[0]} is not in capture {capture_id}") from None
            ids, fids, numbers = ids[sel], fids[sel], numbers[sel]
        F, V = ids.shape
        kp = np.full((F, V, P, 2), np.nan, dtype=np.float32)
        cf = np.zeros((F, V, P), dtype=np.float32)
        bx = np.full((F, V, 4), np.nan, dtype=np.float32)
        found = np.zeros((F, V), dtype=bool)
        q = (select(Detection.image_id, raw(Detection.keypoints), raw(Detection.confidence), raw(Detection.box))
             .join(Image, Image.id == Detection.image_id)
             .where(Image.capture_id == capture_id, Detection.model_id == model_id, Detection.hand == hand,
                    Detection.person == person))
        with self.session() as s:
            rows = s.execute(q).all()
        if rows:
            flat = ids.ravel()
            order = np.argsort(flat, kind="stable")
            img = np.array([r[0] for r in rows], dtype=np.int64)
            pos = np.searchsorted(flat[order], img)
            pos = np.clip(pos, 0, len(flat) - 1)
            hit = flat[order][pos] == img
            rows = [r for r, h in zip(rows, hit, strict=True) if h]
            where = order[pos[hit]]
            fi, vi = np.unravel_index(where, (F, V))
            if rows:
                kp[fi, vi] = decode_many([r[1] for r in rows], "<f4", (P, 2))
                cf[fi, vi] = decode_many([r[2] for r in rows], "<f4", (P,))
                with_box = [i for i, r in enumerate(rows) if r[3] is not None]
                if with_box:
                    bx[fi[with_box], vi[with_box]] = decode_many([rows[i][3] for i in with_box], "<f4", (4,))
                found[fi, vi] = True
        return DetectionArrays(fids, numbers, ids, kp, cf, bx, found)

    # -- triangulations -----------------------------------------------------------------------------------
    def add_triangulations(self, round_id: int, frame_ids: Sequence[int] | np.ndarray, points: np.ndarray,
                           inliers: np.ndarray, reproj_error: np.ndarray, scores: Sequence[float] | np.ndarray,
                           passed: Sequence[bool] | np.ndarray, filters: Sequence[dict[str, Any]] | None = None, *,
                           residuals: np.ndarray | None = None, hands: int | Sequence[int] = 0,
                           persons: int | Sequence[int] = 0, replace: bool = True) -> list[int]:
        """Store N triangulated hands of a round: points (N, 21, 3) world units, inliers (N, V, 21) bool,
        reproj_error (N, 21) px, residuals (N, V, 21) px, scores (N,), passed (N,), filters: per row
        {filter name: {"ok": bool, "value": number, "reason": str}}. Returns ids in input order.

        An existing row for (round, frame, person, hand) is overwritten when `replace` (refused when that
        frame's candidate already has a verdict: start a new round instead), else kept."""
        frame_ids = np.asarray(frame_ids, dtype=np.int64).ravel()
        n = len(frame_ids)
        pts = np.asarray(points, dtype=np.float64)
        inl = np.asarray(inliers, dtype=bool)
        err = np.asarray(reproj_error, dtype=np.float32)
        sc = np.asarray(scores, dtype=np.float64).ravel()
        ok = np.asarray(passed, dtype=bool).ravel()
        _check_shape("points", pts, (n, P, 3))
        _check_shape("inliers", inl, (n, None, P))
        _check_shape("reproj_error", err, (n, P))
        if sc.shape != (n,) or ok.shape != (n,):
            raise StoreError(f"scores and passed need {n} values")
        res = None if residuals is None else np.asarray(residuals, dtype=np.float32)
        if res is not None:
            _check_shape("residuals", res, inl.shape)
        filters = list(filters) if filters is not None else [{} for _ in range(n)]
        if len(filters) != n:
            raise StoreError(f"filters needs {n} entries")
        hands_a, persons_a = _per_row(hands, n), _per_row(persons, n)
        pb, ib, eb = encode_many(pts, "<f8"), encode_many(inl, "|b1"), encode_many(err, "<f4")
        rb = encode_many(res, "<f4") if res is not None else [None] * n
        now = utcnow()
        rows = [{"round_id": round_id, "frame_id": int(frame_ids[i]), "person": int(persons_a[i]),
                 "hand": int(hands_a[i]), "points": pb[i], "inliers": ib[i], "reproj_error": eb[i],
                 "residuals": rb[i], "score": float(sc[i]), "passed": bool(ok[i]), "filters": _jsonable(filters[i]),
                 "created_at": now} for i in range(n)]
        keys = [(int(frame_ids[i]), int(persons_a[i]), int(hands_a[i])) for i in range(n)]
        with self.session(write=True) as s:
            if replace:
                reviewed = set()
                for chunk in _chunks(keys):
                    reviewed |= set(s.execute(
                        select(Candidate.frame_id, Candidate.person, Candidate.hand)
                        .where(Candidate.round_id == round_id,
                               tuple_(Candidate.frame_id, Candidate.person, Candidate.hand).in_(chunk),
                               Candidate.id.in_(select(Verdict.candidate_id)))).all())
                if reviewed:
                    raise StoreError(f"round {round_id}: {len(reviewed)} of these frames already have verdicts "
                                     f"(e.g. frame id {next(iter(reviewed))[0]}); their triangulations are kept. "
                                     "Start a new round, or pass replace=False")
            _upsert(s, Triangulation, rows, ["round_id", "frame_id", "person", "hand"],
                    ["points", "inliers", "reproj_error", "residuals", "score", "passed", "filters", "created_at"]
                    if replace else [])
            have = {}
            for chunk in _chunks(keys):
                have.update({(f, p, h): i for i, f, p, h in s.execute(
                    select(Triangulation.id, Triangulation.frame_id, Triangulation.person, Triangulation.hand)
                    .where(Triangulation.round_id == round_id,
                           tuple_(Triangulation.frame_id, Triangulation.person, Triangulation.hand).in_(chunk)))})
        return [have[k] for k in keys]

    def get_triangulations(self, round_id: int, *, capture_id: int | None = None, ids: Sequence[int] | None = None,
                           passed_only: bool = False) -> TriangulationArrays:
        """A round's triangulations (optionally of one capture, or by id), ordered by capture, frame, person, hand.
        All rows must share the view count V (true within one capture)."""
        q = (select(Triangulation.id, Triangulation.frame_id, Frame.number, Frame.capture_id, Triangulation.person,
                    Triangulation.hand, raw(Triangulation.points), raw(Triangulation.inliers),
                    raw(Triangulation.reproj_error), raw(Triangulation.residuals), Triangulation.score,
                    Triangulation.passed, Triangulation.filters)
             .join(Frame, Frame.id == Triangulation.frame_id).where(Triangulation.round_id == round_id))
        if capture_id is not None:
            q = q.where(Frame.capture_id == capture_id)
        if ids is not None:
            q = q.where(Triangulation.id.in_([int(i) for i in ids]))
        if passed_only:
            q = q.where(Triangulation.passed.is_(True))
        q = q.order_by(Frame.capture_id, Frame.number, Triangulation.person, Triangulation.hand)
        with self.session() as s:
            rows = s.execute(q).all()
        n = len(rows)
        lens = {len(r[7]) for r in rows}
        if len(lens) > 1:
            raise StoreError(f"round {round_id}: triangulations with different view counts; pass capture_id")
        V = lens.pop() // P if lens else 0
        res = np.full((n, V, P), np.nan, dtype=np.float32)
        with_res = [i for i, r in enumerate(rows) if r[9] is not None]
        if with_res:
            res[with_res] = decode_many([rows[i][9] for i in with_res], "<f4", (V, P))
        col = lambda k, dt: np.array([r[k] for r in rows], dtype=dt)  # noqa: E731
        return TriangulationArrays(
            ids=col(0, np.int64), frame_ids=col(1, np.int64), frame_numbers=col(2, np.int64),
            capture_ids=col(3, np.int64), persons=col(4, np.int64), hands=col(5, np.int64),
            points=decode_many([r[6] for r in rows], "<f8", (P, 3)),
            inliers=decode_many([r[7] for r in rows], "|b1", (V, P)),
            reproj_error=decode_many([r[8] for r in rows], "<f4", (P,)), residuals=res,
            scores=col(10, np.float64), passed=col(11, bool), filters=[r[12] for r in rows])

    def get_triangulation(self, triangulation_id: int) -> Triangulation | None:
        """One triangulation (ORM row with decoded arrays), e.g. for the review UI."""
        with self.session() as s:
            return s.get(Triangulation, triangulation_id)

    # -- candidates and leases ----------------------------------------------------------------------------
    def set_candidates(self, round_id: int, frame_ids: Sequence[int] | np.ndarray,
                       ranks: Sequence[int] | np.ndarray | None = None, *, hands: int | Sequence[int] = 0,
                       persons: int | Sequence[int] = 0,
                       triangulation_ids: Sequence[int | None] | None = None) -> list[int]:
        """Make these (frame, person, hand) the round's review queue (rank 0 first; default input order).

        Idempotent: existing candidates keep their id, verdicts and lease and get the new rank; unreviewed
        candidates not in the list are withdrawn (active = False, never deleted). Returns ids in input order."""
        frame_ids = np.asarray(frame_ids, dtype=np.int64).ravel()
        n = len(frame_ids)
        ranks_a = np.arange(n) if ranks is None else np.asarray(ranks, dtype=np.int64).ravel()
        if ranks_a.shape != (n,):
            raise StoreError(f"ranks needs {n} values")
        hands_a, persons_a = _per_row(hands, n), _per_row(persons, n)
        tri = _opt_ids(triangulation_ids, n)
        keys = [(int(frame_ids[i]), int(persons_a[i]), int(hands_a[i])) for i in range(n)]
        if len(set(keys)) != n:
            raise StoreError("set_candidates: a (frame, person, hand) appears twice")
        rows = [{"round_id": round_id, "frame_id": k[0], "person": k[1], "hand": k[2], "rank": int(ranks_a[i]),
                 "triangulation_id": tri[i], "active": True, "created_at": utcnow()} for i, k in enumerate(keys)]
        with self.session(write=True) as s:
            if s.get(Round, round_id) is None:
                raise StoreError(f"no round with id {round_id}")
            existing = {(f, p, h): i for i, f, p, h in s.execute(
                select(Candidate.id, Candidate.frame_id, Candidate.person, Candidate.hand)
                .where(Candidate.round_id == round_id))}
            withdraw = [cid for k, cid in existing.items() if k not in set(keys)]
            for chunk in _chunks(withdraw):
                s.execute(update(Candidate).where(Candidate.id.in_(chunk), Candidate.decision.is_(None))
                          .values(active=False, lease_reviewer=None, lease_expires_at=None))
            _upsert(s, Candidate, rows, ["round_id", "frame_id", "person", "hand"],
                    ["rank", "triangulation_id", "active"])
            have = {(f, p, h): i for i, f, p, h in s.execute(
                select(Candidate.id, Candidate.frame_id, Candidate.person, Candidate.hand)
                .where(Candidate.round_id == round_id))}
        return [have[k] for k in keys]

    @staticmethod
    def _verdict_head(s: Session, candidate_id: int) -> int | None:
        return s.scalar(select(func.max(Verdict.id)).where(Verdict.candidate_id == candidate_id))

    def _candidate_info(self, s: Session, cand: Candidate, head: int | None | object = ...) -> CandidateInfo:
        fr = s.get(Frame, cand.frame_id)
        rd = s.get(Round, cand.round_id)
        if head is ...:
            head = self._verdict_head(s, cand.id)
        return CandidateInfo(cand.id, cand.round_id, rd.index, fr.capture_id, cand.frame_id, fr.number,
                             cand.person, cand.hand, cand.rank, cand.triangulation_id, cand.decision,
                             cand.lease_reviewer, cand.lease_expires_at, head)

    def candidates(self, round_id: int, *, active_only: bool = True) -> list[CandidateInfo]:
        """The round's queue in rank order, with decision, lease and verdict head."""
        with self.session() as s:
            q = select(Candidate).where(Candidate.round_id == round_id)
            if active_only:
                q = q.where(Candidate.active.is_(True))
            heads = dict(s.execute(select(Verdict.candidate_id, func.max(Verdict.id))
                                   .join(Candidate, Candidate.id == Verdict.candidate_id)
                                   .where(Candidate.round_id == round_id).group_by(Verdict.candidate_id)).all())
            return [self._candidate_info(s, c, heads.get(c.id))
                    for c in s.scalars(q.order_by(Candidate.rank, Candidate.id))]

    def get_candidate(self, candidate_id: int) -> CandidateInfo | None:
        with self.session() as s:
            c = s.get(Candidate, candidate_id)
            return None if c is None else self._candidate_info(s, c)

    def next_candidate(self, round_id: int, reviewer: str, lease_seconds: float = LEASE_SECONDS
                       ) -> CandidateInfo | None:
        """Claim the best-ranked unreviewed candidate for `reviewer` (atomic; renews the lease); once none is left,
        the skipped ones come back, best-ranked first (a skip defers a frame, it does not judge it).

        A reviewer who already holds a claim gets that same candidate back (a page reload resumes it).
        Candidates leased to someone else are passed over until their lease expires (a client keeps its lease
        alive with `renew_lease`). None when the queue is done."""
        if not reviewer:
            raise StoreError("next_candidate needs a reviewer id")
        reviewable = Candidate.decision.is_(None) | (Candidate.decision == "skip")
        order = (Candidate.decision.is_not(None), Candidate.rank, Candidate.id)  # unreviewed first, then skipped
        for _ in range(20):
            with self.session(write=True) as s:
                now = utcnow()
                expires = now + timedelta(seconds=lease_seconds)
                open_q = select(Candidate).where(Candidate.round_id == round_id, Candidate.active.is_(True),
                                                 reviewable)
                mine = s.scalar(open_q.where(Candidate.lease_reviewer == reviewer).order_by(*order).limit(1))
                if mine is not None:
                    mine.lease_expires_at = expires
                    s.flush()
                    return self._candidate_info(s, mine)
                free = ((Candidate.lease_reviewer.is_(None)) | (Candidate.lease_expires_at.is_(None))
                        | (Candidate.lease_expires_at <= now))
                q = open_q.where(free).order_by(*order).limit(1)
                if s.get_bind().dialect.name == "postgresql":
                    q = q.with_for_update(skip_locked=True)
                cand = s.scalar(q)
                if cand is None:
                    return None
                got = s.execute(update(Candidate).where(Candidate.id == cand.id, reviewable, free)
                                .values(lease_reviewer=reviewer, lease_expires_at=expires)
                                .execution_options(synchronize_session=False)).rowcount
                if got == 1:
                    s.refresh(cand)
                    return self._candidate_info(s, cand)
        raise StoreError(f"round {round_id}: could not claim a candidate for {reviewer!r} (contention)")

    def renew_lease(self, candidate_id: int, reviewer: str, lease_seconds: float = LEASE_SECONDS) -> bool:
        """Heartbeat: extend `reviewer`'s claim on an undecided candidate. False when the claim is gone (it
        expired and someone else took it, or the candidate was decided meanwhile)."""
        reviewable = Candidate.decision.is_(None) | (Candidate.decision == "skip")
        with self.session(write=True) as s:
            expires = utcnow() + timedelta(seconds=lease_seconds)
            return s.execute(update(Candidate).where(Candidate.id == candidate_id, Candidate.lease_reviewer == reviewer,
                                                     reviewable)
                             .values(lease_expires_at=expires)).rowcount == 1

    def release_candidate(self, candidate_id: int, reviewer: str) -> bool:
        """Give back a claim without a verdict (e.g. the reviewer closed the page). True if it was theirs."""
        with self.session(write=True) as s:
            return s.execute(update(Candidate).where(Candidate.id == candidate_id,
                                                     Candidate.lease_reviewer == reviewer)
                             .values(lease_reviewer=None, lease_expires_at=None)).rowcount == 1

    # -- verdicts -----------------------------------------------------------------------------------------
    def add_verdict(self, candidate_id: int, reviewer: str, decision: str, *,
                    rejected_fingers: dict[str, str] | Sequence[str] | None = None, reason: str | None = None,
                    seconds: float | None = None, ignore_lease: bool = False,
                    based_on: int | None | object = ...) -> Verdict:
        """Record and commit a verdict ('accept', 'reject' or 'skip') before returning.

        `based_on`: the candidate's `verdict_id` when the reviewer saw it (None: no verdict yet). When given, the
        verdict is refused with StaleVerdictError if the chain moved on meanwhile (another tab or reviewer decided,
        or an undo), checked inside the write transaction.
        `rejected_fingers` ({finger name: reason} or a list of names; names from core.skeleton.FINGER_NAMES)
        marks fingers as wrong; with 'accept' the rest of the hand is accepted. A verdict on a candidate that
        already has one supersedes it. Refused while another reviewer holds an unexpired lease on it, unless
        ignore_lease. Clears the lease."""
        if decision not in DECISIONS:
            raise StoreError(f"unknown decision {decision!r} (one of {DECISIONS})")
        fingers: dict[str, Any] = {}
        if rejected_fingers:
            fingers = (dict(rejected_fingers) if isinstance(rejected_fingers, dict)
                       else {f: "" for f in rejected_fingers})
            bad = [f for f in fingers if f not in FINGER_NAMES]
            if bad:
                raise StoreError(f"unknown finger(s) {bad} (one of {FINGER_NAMES})")
        with self.session(write=True) as s:
            cand = s.get(Candidate, candidate_id)
            if cand is None:
                raise StoreError(f"no candidate with id {candidate_id}")
            now = utcnow()
            if (not ignore_lease and cand.lease_reviewer not in (None, reviewer) and cand.lease_expires_at
                    and cand.lease_expires_at > now):
                raise LeaseError(f"candidate {candidate_id} is leased to {cand.lease_reviewer!r} until "
                                 f"{cand.lease_expires_at.isoformat()}Z")
            head = self._verdict_head(s, candidate_id)
            if based_on is not ... and head != based_on:
                latest = s.get(Verdict, head) if head is not None else None
                said = (f"{latest.decision} by {latest.reviewer} at {latest.created_at:%H:%M:%S}" if latest
                        else "its verdict was withdrawn")
                raise StaleVerdictError(f"candidate {candidate_id} changed since it was shown ({said}); "
                                        "this verdict was not stored")
            v = Verdict(candidate_id=candidate_id, reviewer=reviewer, decision=decision,
                        rejected_fingers=_jsonable(fingers), reason=reason,
                        seconds=None if seconds is None else float(seconds), supersedes_id=head, created_at=now)
            s.add(v)
            cand.decision = decision
            cand.lease_reviewer, cand.lease_expires_at = None, None
            s.flush()
            return v

    def add_verdicts(self, candidate_ids: Sequence[int], reviewer: str, decisions: Sequence[str], *,
                     reasons: Sequence[str | None] | None = None,
                     rejected_fingers: Sequence[dict[str, str] | None] | None = None,
                     only_open: bool = False) -> list[int]:
        """Many verdicts in one transaction (for `review --auto`); same rules as add_verdict, leases ignored.

        `only_open`: candidates that have a verdict by the time the transaction holds the write lock (a person's,
        or another run's) are skipped, never overridden; the ids returned are those of the verdicts written."""
        n = len(candidate_ids)
        if len(decisions) != n:
            raise StoreError(f"decisions needs {n} values")
        bad = set(decisions) - set(DECISIONS)
        if bad:
            raise StoreError(f"unknown decision(s) {sorted(bad)} (one of {DECISIONS})")
        reasons = list(reasons) if reasons is not None else [None] * n
        fingers = list(rejected_fingers) if rejected_fingers is not None else [None] * n
        now = utcnow()
        out = []
        with self.session(write=True) as s:
            heads = {}
            for chunk in _chunks([int(c) for c in candidate_ids]):
                heads.update(dict(s.execute(select(Verdict.candidate_id, func.max(Verdict.id))
                                            .where(Verdict.candidate_id.in_(chunk))
                                            .group_by(Verdict.candidate_id)).all()))
            for i, cid in enumerate(candidate_ids):
                cand = s.get(Candidate, int(cid))
                if cand is None:
                    raise StoreError(f"no candidate with id {cid}")
                if only_open and cand.decision is not None:
                    continue
                v = Verdict(candidate_id=int(cid), reviewer=reviewer, decision=decisions[i],
                            rejected_fingers=_jsonable(fingers[i] or {}), reason=reasons[i],
                            supersedes_id=heads.get(int(cid)), created_at=now)
                s.add(v)
                s.flush()
                heads[int(cid)] = v.id
                cand.decision = decisions[i]
                cand.lease_reviewer, cand.lease_expires_at = None, None
                out.append(v.id)
        return out

    def undo_last_verdict(self, reviewer: str, round_id: int | None = None,
                          lease_seconds: float = LEASE_SECONDS) -> Verdict | None:
        """Withdraw `reviewer`'s latest standing verdict with a new 'undo' row that supersedes it. The candidate
        goes back to the queue, leased to `reviewer` (so their next_candidate returns it). Repeated undos walk
        further back. Returns the undo row, or None when there is nothing to undo."""
        with self.session(write=True) as s:
            superseding = select(Verdict.supersedes_id).where(Verdict.supersedes_id.is_not(None))
            q = select(Verdict).where(Verdict.reviewer == reviewer, Verdict.decision != UNDO,
                                      Verdict.id.not_in(superseding))
            if round_id is not None:
                q = q.join(Candidate, Candidate.id == Verdict.candidate_id).where(Candidate.round_id == round_id)
            last = s.scalar(q.order_by(Verdict.id.desc()).limit(1))
            if last is None:
                return None
            now = utcnow()
            undo = Verdict(candidate_id=last.candidate_id, reviewer=reviewer, decision=UNDO,
                           reason=f"undo of verdict {last.id}", supersedes_id=last.id, created_at=now)
            s.add(undo)
            cand = s.get(Candidate, last.candidate_id)
            # one claim per reviewer: the frame they were on goes back to the queue
            s.execute(update(Candidate).where(Candidate.lease_reviewer == reviewer, Candidate.id != cand.id,
                                              Candidate.decision.is_(None))
                      .values(lease_reviewer=None, lease_expires_at=None).execution_options(synchronize_session=False))
            cand.decision = None
            cand.lease_reviewer, cand.lease_expires_at = reviewer, now + timedelta(seconds=lease_seconds)
            s.flush()
            return undo

    def effective_verdicts(self, round_id: int, decisions: Sequence[str] | None = None) -> list[EffectiveVerdict]:
        """The standing verdict of each reviewed candidate of the round (the latest row of its chain, when that
        is not an undo), in candidate rank order."""
        latest = (select(func.max(Verdict.id).label("vid")).join(Candidate, Candidate.id == Verdict.candidate_id)
                  .where(Candidate.round_id == round_id).group_by(Verdict.candidate_id).subquery())
        q = (select(Verdict, Candidate).join(latest, latest.c.vid == Verdict.id)
             .join(Candidate, Candidate.id == Verdict.candidate_id).where(Verdict.decision != UNDO)
             .order_by(Candidate.rank, Candidate.id))
        if decisions is not None:
            q = q.where(Verdict.decision.in_(list(decisions)))
        with self.session() as s:
            return [EffectiveVerdict(v.id, c.id, c.frame_id, c.person, c.hand, c.triangulation_id, v.decision,
                                     dict(v.rejected_fingers or {}), v.reason, v.reviewer, v.seconds, v.created_at)
                    for v, c in s.execute(q)]

    def verdict_history(self, candidate_id: int) -> list[Verdict]:
        """Every verdict row of a candidate, oldest first (the audit trail)."""
        with self.session() as s:
            return list(s.scalars(select(Verdict).where(Verdict.candidate_id == candidate_id).order_by(Verdict.id)))

    # -- labels -------------------------------------------------------------------------------------------
    def add_labels(self, image_ids: Sequence[int] | np.ndarray, keypoints: np.ndarray, weights: np.ndarray,
                   visible: np.ndarray | None = None, *, source: str, round_index: int | None = None,
                   triangulation_ids: Sequence[int | None] | None = None,
                   verdict_ids: Sequence[int | None] | None = None, created_by: str | None = None,
                   hands: int | Sequence[int] = 0, persons: int | Sequence[int] = 0) -> list[int]:
        """Add N labels: keypoints (N, 21, 2) pixels, weights (N, 21), visible (N, 21) (default weights > 0).

        source 'manual' (T0) or 'bootstrap' (with round_index k). A standing label of the same image, person,
        hand, source and round is superseded by the new one (kept, flagged); an identical one is reused, so
        rerunning a step adds nothing. One transaction. Returns label ids in input order."""
        args = self._label_args(image_ids, keypoints, weights, visible, source, round_index, triangulation_ids,
                                verdict_ids, created_by, hands, persons)
        with self.session(write=True) as s:
            return self._add_labels(s, *args)

    @staticmethod
    def _label_args(image_ids, keypoints, weights, visible, source, round_index, triangulation_ids, verdict_ids,
                    created_by, hands, persons) -> tuple:
        if source not in LABEL_SOURCES:
            raise StoreError(f"unknown label source {source!r} (one of {LABEL_SOURCES})")
        if source == "bootstrap" and round_index is None:
            raise StoreError("bootstrap labels need round_index")
        image_ids = np.asarray(image_ids, dtype=np.int64).ravel()
        n = len(image_ids)
        kp = np.asarray(keypoints, dtype=np.float32)
        w = np.asarray(weights, dtype=np.float32)
        _check_shape("keypoints", kp, (n, P, 2))
        _check_shape("weights", w, (n, P))
        vis = w > 0 if visible is None else np.asarray(visible, dtype=bool)
        _check_shape("visible", vis, (n, P))
        hands_a, persons_a = _per_row(hands, n), _per_row(persons, n)
        tri, ver = _opt_ids(triangulation_ids, n), _opt_ids(verdict_ids, n)
        keys = [(int(image_ids[i]), int(persons_a[i]), int(hands_a[i])) for i in range(n)]
        if len(set(keys)) != n:
            raise StoreError("add_labels: an (image, person, hand) appears twice")
        return keys, kp, w, vis, source, round_index, tri, ver, created_by

    @staticmethod
    def _add_labels(s: Session, keys, kp, w, vis, source, round_index, tri, ver, created_by) -> list[int]:
        now = utcnow()
        standing: dict[tuple[int, int, int], Label] = {}
        for chunk in _chunks(sorted({k[0] for k in keys})):
            q = select(Label).where(Label.image_id.in_(chunk), Label.superseded.is_(False), Label.source == source)
            q = q.where(Label.round_index.is_(None) if round_index is None else Label.round_index == round_index)
            standing.update({(lb.image_id, lb.person, lb.hand): lb for lb in s.scalars(q)})
        out: list[Label] = []
        replaced: list[tuple[Label, Label]] = []
        for i, key in enumerate(keys):
            old = standing.get(key)
            if old is not None and (np.array_equal(old.keypoints, kp[i], equal_nan=True)
                                    and np.array_equal(old.weight, w[i]) and np.array_equal(old.visible, vis[i])
                                    and old.triangulation_id == tri[i] and old.verdict_id == ver[i]):
                out.append(old)
                continue
            new = Label(image_id=key[0], person=key[1], hand=key[2], keypoints=kp[i], weight=w[i], visible=vis[i],
                        source=source, round_index=round_index, triangulation_id=tri[i], verdict_id=ver[i],
                        created_by=created_by, created_at=now, supersedes_id=old.id if old is not None else None,
                        superseded=False)
            s.add(new)
            out.append(new)
            if old is not None:
                replaced.append((old, new))
        s.flush()
        for old, new in replaced:
            old.superseded = True
            old.superseded_reason = f"superseded by label {new.id}"
        s.flush()
        return [lb.id for lb in out]

    def retire_stale_bootstrap_labels(self, round_index: int, standing_verdict_ids: Iterable[int]) -> int:
        """Retire (keep, flag superseded) the standing bootstrap labels round `round_index` made whose verdict no longer
        stands — the frame was rejected, undone or judged again since the labels were built. Checked and written in
        one transaction; returns how many were retired."""
        keep = {int(v) for v in standing_verdict_ids}
        n = 0
        with self.session(write=True) as s:
            rows = s.execute(select(Label.id, Label.verdict_id).where(
                Label.superseded.is_(False), Label.source == "bootstrap", Label.round_index == int(round_index))).all()
            stale: dict[int, list[int]] = {}
            for lid, vid in rows:
                if vid is not None and int(vid) not in keep:
                    stale.setdefault(int(vid), []).append(int(lid))
            for vid, ids in stale.items():
                for chunk in _chunks(ids):
                    n += s.execute(update(Label).where(Label.id.in_(chunk)).values(
                        superseded=True, superseded_reason=f"verdict {vid} no longer stands")).rowcount
        return n

    def retire_labels(self, label_ids: Sequence[int], reason: str) -> int:
        """Take labels out of training without a replacement (kept, flagged superseded with `reason`)."""
        with self.session(write=True) as s:
            n = 0
            for chunk in _chunks([int(i) for i in label_ids]):
                n += s.execute(update(Label).where(Label.id.in_(chunk), Label.superseded.is_(False))
                               .values(superseded=True, superseded_reason=reason)).rowcount
            return n

    def labels_for_image(self, image_id: int, include_superseded: bool = False) -> list[Label]:
        with self.session() as s:
            q = select(Label).where(Label.image_id == image_id)
            if not include_superseded:
                q = q.where(Label.superseded.is_(False))
            return list(s.scalars(q.order_by(Label.id)))

    def training_labels(self, rounds: Iterable[int] = (), *, manual: bool = True,
                        capture_ids: Sequence[int] | None = None) -> LabelArrays:
        """T0 (manual labels, when `manual`) ∪ bootstrap labels of the given round indices; standing labels on
        'ok' images only. Ordered by label id."""
        rounds = [int(r) for r in rounds]
        conds = []
        if manual:
            conds.append(Label.source == "manual")
        if rounds:
            conds.append((Label.source == "bootstrap") & Label.round_index.in_(rounds))
        if not conds:
            return _empty_labels()
        cond = conds[0] if len(conds) == 1 else conds[0] | conds[1]
        q = (select(Label.id, Label.image_id, Capture.root, Image.path, Image.width, Image.height, Label.person,
                    Label.hand, raw(Label.keypoints), raw(Label.weight), raw(Label.visible), Label.source,
                    Label.round_index, Label.triangulation_id, Label.verdict_id, Camera.name)
             .join(Image, Image.id == Label.image_id).join(Capture, Capture.id == Image.capture_id)
             .outerjoin(Camera, Camera.id == Image.camera_id)
             .where(Label.superseded.is_(False), Image.status == "ok", cond).order_by(Label.id))
        if capture_ids is not None:
            q = q.where(Image.capture_id.in_([int(c) for c in capture_ids]))
        with self.session() as s:
            rows = s.execute(q).all()
        if not rows:
            return _empty_labels()
        col = lambda k, dt, none=-1: np.array([none if r[k] is None else r[k] for r in rows], dtype=dt)  # noqa: E731
        return LabelArrays(
            label_ids=col(0, np.int64), image_ids=col(1, np.int64), paths=[str(Path(r[2]) / r[3]) for r in rows],
            sizes=np.array([[r[4] or 0, r[5] or 0] for r in rows], dtype=np.int64), persons=col(6, np.int64),
            hands=col(7, np.int64), keypoints=decode_many([r[8] for r in rows], "<f4", (P, 2)),
            weight=decode_many([r[9] for r in rows], "<f4", (P,)),
            visible=decode_many([r[10] for r in rows], "|b1", (P,)), sources=[r[11] for r in rows],
            round_index=col(12, np.int64), triangulation_ids=col(13, np.int64), verdict_ids=col(14, np.int64),
            camera_names=[r[15] for r in rows])

    # -- status -------------------------------------------------------------------------------------------
    def status(self) -> dict[str, Any]:
        """Counts for `mvboot status`: per capture, per model, per round, per label source."""
        with self.session() as s:
            def count(q) -> int:
                return int(s.scalar(q) or 0)

            caps = []
            for cap in s.scalars(select(Capture).order_by(Capture.id)):
                img_status = dict(s.execute(select(Image.status, func.count()).where(Image.capture_id == cap.id)
                                            .group_by(Image.status)).all())
                caps.append({
                    "id": cap.id, "name": cap.name, "kind": cap.kind, "root": cap.root, "unit": cap.unit,
                    "cameras": count(select(func.count()).select_from(Camera).where(Camera.capture_id == cap.id)),
                    "frames": count(select(func.count()).select_from(Frame).where(Frame.capture_id == cap.id)),
                    "images": sum(img_status.values()), "images_by_status": img_status,
                    "hands3d": count(select(func.count()).select_from(Hand3D).join(Frame)
                                     .where(Frame.capture_id == cap.id)),
                    "bodies3d": count(select(func.count()).select_from(Body3D).join(Frame)
                                      .where(Frame.capture_id == cap.id)),
                    "hands2d_gt": count(select(func.count()).select_from(Hand2DGT).join(Image)
                                        .where(Image.capture_id == cap.id)),
                })
            models = []
            for m in s.scalars(select(Model).order_by(Model.id)):
                models.append({"id": m.id, "name": m.name, "architecture": m.architecture, "parent_id": m.parent_id,
                               "path": m.path, "metrics": m.metrics,
                               "detections": count(select(func.count()).select_from(Detection)
                                                   .where(Detection.model_id == m.id))})
            rounds = []
            for r in s.scalars(select(Round).order_by(Round.index)):
                cand_by = dict(s.execute(select(func.coalesce(Candidate.decision, "open"), func.count())
                                         .where(Candidate.round_id == r.id, Candidate.active.is_(True))
                                         .group_by(func.coalesce(Candidate.decision, "open"))).all())
                now = utcnow()
                leased = count(select(func.count()).select_from(Candidate).where(
                    Candidate.round_id == r.id, Candidate.decision.is_(None), Candidate.lease_expires_at > now))
                rounds.append({
                    "id": r.id, "index": r.index, "status": r.status, "model_in_id": r.model_in_id,
                    "model_out_id": r.model_out_id,
                    "triangulations": count(select(func.count()).select_from(Triangulation)
                                            .where(Triangulation.round_id == r.id)),
                    "passed": count(select(func.count()).select_from(Triangulation)
                                    .where(Triangulation.round_id == r.id, Triangulation.passed.is_(True))),
                    "candidates": sum(cand_by.values()), "by_decision": cand_by, "leased": leased,
                    "verdict_rows": count(select(func.count()).select_from(Verdict).join(Candidate)
                                          .where(Candidate.round_id == r.id)),
                    "labels": count(select(func.count()).select_from(Label).where(
                        Label.source == "bootstrap", Label.round_index == r.index, Label.superseded.is_(False))),
                    "counts": r.counts, "metrics": r.metrics})
            labels = []
            for src, rnd, sup, n in s.execute(select(Label.source, Label.round_index, Label.superseded, func.count())
                                              .group_by(Label.source, Label.round_index, Label.superseded)
                                              .order_by(Label.source, Label.round_index)):
                labels.append({"source": src, "round_index": rnd, "superseded": bool(sup), "count": int(n)})
            return {"db": self.url, "schema_version": SCHEMA_VERSION, "captures": caps, "models": models,
                    "rounds": rounds, "labels": labels}


def _empty_labels() -> LabelArrays:
    z = np.zeros(0, dtype=np.int64)
    return LabelArrays(z, z, [], np.zeros((0, 2), np.int64), z, z, np.zeros((0, P, 2), np.float32),
                       np.zeros((0, P), np.float32), np.zeros((0, P), bool), [], z, z, z, [])


def _upsert(s: Session, model: type[Base], rows: list[dict[str, Any]], keys: list[str], update_cols: list[str]) -> None:
    """INSERT ... ON CONFLICT (keys) DO UPDATE/NOTHING as one driver-level executemany (SQLite, PostgreSQL).

    Values go through each column's bind processor once per value, except pre-encoded array bytes
    (db.arrays.encode_many), which go straight to the driver; Python-side column defaults are filled in."""
    if not rows:
        return
    conn = s.connection()
    dialect = conn.dialect
    if dialect.name not in ("sqlite", "postgresql"):  # pragma: no cover
        raise StoreError(f"upsert is not implemented for {dialect.name}")
    table = model.__table__
    cols = [c for c in table.columns if c.name in rows[0] or (c.default is not None and not c.primary_key)]
    procs = []
    for c in cols:
        if isinstance(c.type, NDArray):
            nd = c.type
            procs.append(lambda v, nd=nd: v if v is None or isinstance(v, bytes) else nd.process_bind_param(v, None))
        else:
            procs.append(c.type.dialect_impl(dialect).bind_processor(dialect))
    defaults = {}
    for c in cols:
        if c.default is not None and not c.primary_key:
            defaults[c.name] = c.default
    names = [c.name for c in cols]
    quote = dialect.identifier_preparer.quote
    if dialect.paramstyle == "qmark":
        marks = ", ".join("?" for _ in names)
    elif dialect.paramstyle in ("pyformat", "format"):
        marks = ", ".join("%s" for _ in names)
    else:  # pragma: no cover
        raise StoreError(f"unsupported driver paramstyle {dialect.paramstyle}")
    sql = (f"INSERT INTO {quote(table.name)} ({', '.join(quote(n) for n in names)}) VALUES ({marks}) "
           f"ON CONFLICT ({', '.join(quote(k) for k in keys)}) ")
    sql += ("DO UPDATE SET " + ", ".join(f"{quote(c)} = excluded.{quote(c)}" for c in update_cols)
            if update_cols else "DO NOTHING")
    columns = []  # column-wise: one pass per column, then zip into row tuples
    for name, proc in zip(names, procs, strict=True):
        if name in rows[0]:
            vals = [r[name] for r in rows]
        else:  # a Python-side default, evaluated once for the whole batch
            d = defaults[name]
            vals = [d.arg(None) if d.is_callable else d.arg] * len(rows)
        if proc is not None:
            last_in: Any = object()
            last_out: Any = None
            out = []
            for v in vals:
                if v is None:
                    out.append(None)
                    continue
                if v is not last_in:  # shared values (one `now`, one {}) are processed once
                    last_in, last_out = v, proc(v)
                out.append(last_out)
            vals = out
        columns.append(vals)
    params = list(zip(*columns, strict=True))
    for chunk in _chunks(params, 5000):
        conn.exec_driver_sql(sql, list(chunk))
