"""The mvboot store: one SQLAlchemy engine, numpy in and out, its methods grouped by area.

    store = Store.open(args.db)            # --db PATH, else $MVBOOT_DB (a URL or path), else ./mvboot.db
    rig = store.rig(capture_id)            # core.camera.Rig in view order V
    grid = store.image_grid(capture_id)    # (F, V) image ids, paths, status
    store.bulk_add_detections(model_id, image_ids, keypoints, confidence, boxes)
    det = store.get_detections(capture_id, model_id)   # det.keypoints (F, V, 21, 2) NaN where missing
    with store.transaction():              # one write transaction: every call inside joins it
        cap = store.add_capture(...)
        store.add_images(cap.id, ...)

Outside `transaction()` every public method runs in its own transaction and commits before it returns, so one
Store is safe to share between threads (the viser UI) and processes. Areas, one module each:

    db/store/base.py        StoreCore: engine, sessions, transaction(), the schema check on open
    db/store/captures.py    captures, cameras (the rig), frames, images
    db/store/truth.py       a capture's 3D hands, bodies, synthetic 2D truth
    db/store/detections.py  models and detections
    db/store/rounds.py      rounds, triangulations, candidates (the review queue)
    db/store/review.py      leases, verdicts, undo
    db/store/labels.py      labels
    db/store/status.py      counts for `mvboot status`
    db/store/records.py     the plain results (ImageGrid, DetectionArrays, StoredTriangulations, CandidateInfo, ...)
"""

from sqlalchemy.exc import DBAPIError as DatabaseError  # a database fault the store did not foresee

from db.engine import (
    DEFAULT_DB,
    ENV_VAR,
    LeaseError,
    ReadOnlyStoreError,
    SchemaVersionError,
    StaleVerdictError,
    StoreError,
    database_url,
    not_writable,
    resolve_url,
)
from db.models import ROUND_SOURCES, RoundStatus
from db.store.captures import CapturesArea
from db.store.detections import DetectionsArea
from db.store.labels import LabelsArea
from db.store.records import (
    CandidateInfo,
    CaptureInfo,
    DetectionArrays,
    ImageGrid,
    ImageRow,
    LabelArrays,
    ModelInfo,
    RoundInfo,
    StandingVerdict,
    StoredCorrection,
    StoredTriangulations,
)
from db.store.review import LEASE_SECONDS, ReviewArea
from db.store.rounds import RoundsArea
from db.store.status import StatusArea
from db.store.truth import TruthArea


class Store(TruthArea, DetectionsArea, CapturesArea, RoundsArea, ReviewArea, LabelsArea, StatusArea):
    """The store API. Open with `Store.open(db)` or `Store(url_or_path)`; see the area modules for the methods."""


__all__ = [
    "DEFAULT_DB", "DatabaseError", "ENV_VAR", "LEASE_SECONDS", "ROUND_SOURCES", "RoundStatus", "CandidateInfo",
    "CaptureInfo", "ModelInfo", "RoundInfo", "DetectionArrays", "StandingVerdict", "ImageGrid", "ImageRow",
    "LabelArrays", "LeaseError", "ReadOnlyStoreError", "SchemaVersionError", "StaleVerdictError", "Store",
    "StoreError", "StoredCorrection", "StoredTriangulations", "database_url", "not_writable", "resolve_url",
]
