import os

import numpy as np
import pytest

from core.camera import Camera, Rig, intrinsics, look_at

# The store backends that tests taking `db_url` run against. MVBOOT_TEST_POSTGRES=0 skips PostgreSQL (local runs
# only: CI runs both, and a PostgreSQL server that cannot start fails those tests with one line).
BACKENDS = ("sqlite", "postgresql")
POSTGRES_ENV = "MVBOOT_TEST_POSTGRES"


def ring_rig(V: int, radius: float = 2.5, width: int = 1920, height: int = 1080, focal: float = 1400.0,
             distortion=(-0.1, 0.02, 0.001, -0.001, 0.0), seed: int = 0) -> Rig:
    """V cameras spread over a sphere band around the origin, like a capture dome."""
    rng = np.random.default_rng(seed)
    cams = []
    for i in range(V):
        az = 2 * np.pi * i / V + rng.uniform(-0.1, 0.1)
        el = rng.uniform(-0.3, 0.7)
        eye = radius * np.array([np.cos(az) * np.cos(el), np.sin(az) * np.cos(el), np.sin(el)])
        R, t = look_at(eye, rng.normal(size=3) * 0.02)
        cams.append(Camera(intrinsics(focal, width, height), R, t, distortion, width, height, f"{i:02d}"))
    return Rig(cams)


@pytest.fixture
def rig10() -> Rig:
    return ring_rig(10)


@pytest.fixture(scope="session")
def mediapipe_models() -> dict:
    """MediaPipe's converted checkpoints and `.tflite` files, {name: path} and {name + ".tflite": path}, from the
    cache that `./run.sh` setup fills (`mvboot models fetch mediapipe`; fetched here if the cache lacks them)."""
    from app.models import MEDIAPIPE, fetch_mediapipe, tflite_path

    paths = dict(fetch_mediapipe())
    paths.update({f"{n}.tflite": tflite_path(n) for n in MEDIAPIPE})
    return paths


@pytest.fixture(scope="session")
def hand_views(tmp_path_factory):
    """Real hand views from a small synthetic capture: (images list, boxes (N, 3) test boxes, keypoints (N, 21, 2),
    norm (N,), easy (N,) bool), 60 views of a dome31 capture with the right hand wholly in the image."""
    from core.synth.capture import write_capture

    out = tmp_path_factory.mktemp("hand_views") / "cap"
    write_capture(out, rig="dome31", frames=3, seed=3, width=320, height=240)
    return _views_of(out)


def _views_of(cap, limit: int = 60):
    """Views of a synthetic capture where the right hand is wholly in the image, with test boxes (2.2 × hand size)."""
    from pathlib import Path

    import cv2

    from core.crop import tight_boxes

    cap = Path(cap)
    gt = np.load(cap / "gt" / "hands2d.npz")
    F, V = gt["in_image"].shape[:2]
    names = [str(n) for n in gt["camera_names"]]
    images, boxes, kps, norms, easy = [], [], [], [], []
    for f in range(F):
        for v in range(V):
            if not gt["in_image"][f, v, 0].all() or len(images) == limit:
                continue
            kp = gt["points2d"][f, v, 0].astype(np.float64)
            path = cap / "hdImgs" / names[v] / f"{names[v]}_{int(gt['frames'][f]):08d}.jpg"
            images.append(cv2.cvtColor(cv2.imread(str(path)), cv2.COLOR_BGR2RGB))
            tb = tight_boxes(kp[None])[0]
            size = float(gt["hand_size_px"][f, v, 0])
            boxes.append([(tb[0] + tb[2]) / 2, (tb[1] + tb[3]) / 2, 2.2 * size])
            kps.append(kp)
            norms.append(size)
            easy.append(abs(float(gt["elevation_deg"][f, v, 0])) >= 45)
    return images, np.array(boxes), np.array(kps), np.array(norms), np.array(easy)


@pytest.fixture(scope="session")
def postgres():
    """A throwaway PostgreSQL server for the session (tests/postgres.py), started on first use, removed at the end."""
    from tests.postgres import PostgresServer, PostgresUnavailable

    if os.environ.get(POSTGRES_ENV) == "0":
        pytest.skip(f"${POSTGRES_ENV}=0: PostgreSQL store tests skipped")
    try:
        server, why = PostgresServer.start(), None
    except PostgresUnavailable as exc:
        server, why = None, str(exc)
    if why is not None:  # outside the except: the line alone, no chained traceback
        pytest.fail(f"PostgreSQL test server: {why} (set ${POSTGRES_ENV}=0 to skip locally)", pytrace=False)
    yield server
    server.stop()


@pytest.fixture(params=BACKENDS)
def db_url(request, tmp_path) -> str:
    """The URL of a fresh, empty store on each backend: an SQLite file in tmp_path, or a new PostgreSQL database
    on the session's server (started only when a PostgreSQL case runs)."""
    if request.param == "sqlite":
        return f"sqlite:///{tmp_path / 'm.db'}"
    return request.getfixturevalue("postgres").create_database()
