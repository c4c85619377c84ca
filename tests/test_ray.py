"""Detection on Ray actors (`--ray`) against the single-process run: the same keypoints, confidences and store rows;
a killed worker's chunk retried; a rerun after a partial run doing only what is left; bad `--ray` input in one line.

One local Ray instance (2 CPUs) serves the module; a pool of 2 actors is shared by the tests that can share it."""

import functools
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from sqlalchemy import select

from app.cluster.work import DetectorSpec
from app.loop.detect import detect_capture
from app.loop.detectors import resolve_model
from core.params import BootstrapParams
from core.synth.capture import write_capture, write_singles
from core.training import TrainConfig, load_singles, train
from db.models import Detection
from db.panoptic import import_panoptic
from db.store import Store

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    """A store file holding a 6-frame, 10-view capture (with bodies) and a tiny CPM trained for real."""
    root = tmp_path_factory.mktemp("ray")
    cap = write_capture(root / "cap", rig="dome10", frames=6, seed=3, width=240, height=180)
    d0 = root / "d0.pt"
    train(load_singles(write_singles(root / "singles", count=24, seed=4, size=96)), d0,
          TrainConfig(epochs=1, batch_size=8, augment=None, model={"input_size": 64}))
    db = root / "base.db"
    with Store(db) as store:
        cid = import_panoptic(store, cap).capture_id
        resolve_model(store, str(d0))
    return root, db, cid, d0


def copy_store(world, path: Path) -> Path:
    shutil.copyfile(world[1], path)
    return path


def detection_rows(store: Store) -> list[tuple]:
    """Every stored detection as (model, image, person, hand, keypoints, confidence, box bytes), by image."""
    with store.session() as s:
        rows = s.execute(select(Detection).order_by(Detection.model_id, Detection.image_id, Detection.hand)).scalars()
        return [(d.model_id, d.image_id, d.person, d.hand, d.keypoints.tobytes(), d.confidence.tobytes(),
                 d.box.tobytes()) for d in rows]


def created_at(store: Store) -> dict[int, object]:
    with store.session() as s:
        return dict(s.execute(select(Detection.image_id, Detection.created_at)).all())


@pytest.fixture(scope="module")
def single(world, tmp_path_factory):
    """The single-process run's stored detections (and how many images it detected)."""
    db = copy_store(world, tmp_path_factory.mktemp("single") / "s.db")
    with Store(db) as store:
        n = detect_capture(store, resolve_model(store, str(world[3])), world[2], BootstrapParams())
        return n, detection_rows(store)


@pytest.fixture(scope="module")
def ray_local():
    ray = pytest.importorskip("ray")
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    ray.cloudpickle.register_pickle_by_value(sys.modules[__name__])  # the test's detector stand-ins reach the actors
    yield ray
    ray.shutdown()


def pool(spec: DetectorSpec):
    """2 actors of half a CPU (the shared pool and one more fit the 2 CPUs); 40 images (4 frames) per call."""
    from app.cluster.ray_pool import RayBackend

    return RayBackend(spec, None, workers=2, cpus=0.5, chunk=8)


@pytest.fixture(scope="module")
def shared_pool(world, ray_local):
    with pool(DetectorSpec("d0", str(world[3]))) as p:
        yield p


def test_ray_detection_equals_the_single_process_run(world, single, shared_pool, tmp_path):
    with Store(copy_store(world, tmp_path / "r.db")) as store:
        model = resolve_model(store, str(world[3]))
        n = detect_capture(store, model, world[2], BootstrapParams(), backend=shared_pool)
        assert n == single[0] == store.image_grid(world[2]).ok.sum()
        assert detection_rows(store) == single[1]
        assert detect_capture(store, model, world[2], BootstrapParams(), backend=shared_pool) == 0


def test_an_unreadable_image_is_marked_corrupt_as_in_process(world, shared_pool, tmp_path):
    runs = []
    with Store(world[1]) as store:
        broken = Path(store.image_grid(world[2]).paths[2][3])
    keep = broken.read_bytes()
    try:
        broken.write_bytes(b"\xff\xd8 not really a jpeg")  # corrupted after import: only reading finds out
        for name, backend in (("one", None), ("ray", shared_pool)):
            with Store(copy_store(world, tmp_path / f"{name}.db")) as store:
                n = detect_capture(store, resolve_model(store, str(world[3])), world[2], BootstrapParams(),
                                   backend=backend)
                runs.append((n, detection_rows(store), store.image_grid(world[2]).status))
    finally:
        broken.write_bytes(keep)
    assert runs[0] == runs[1]
    n, _, status = runs[1]
    assert n == 59 and status[2][3] == "corrupt" and sum(s == "corrupt" for row in status for s in row) == 1


# -- workers that die or stop: stand-ins around the real detector, sent to the actors by value ----------------------
class DiesOnce:
    """The real detector, but its first call anywhere kills the process it runs in (a lost node, an OOM kill)."""

    def __init__(self, detector, marker: Path):
        self.detector, self.marker = detector, marker

    def detect(self, images, boxes, hands):
        try:
            fd = os.open(self.marker, os.O_CREAT | os.O_EXCL | os.O_WRONLY)
        except FileExistsError:
            return self.detector.detect(images, boxes, hands)
        os.write(fd, str(os.getpid()).encode())
        os.close(fd)
        os._exit(1)


class StopsOnFlag:
    """The real detector, raising once `flag` exists (the driver interrupted mid-round)."""

    def __init__(self, detector, flag: Path):
        self.detector, self.flag = detector, flag

    def detect(self, images, boxes, hands):
        if self.flag.exists():
            raise RuntimeError("stopped mid-round")
        return self.detector.detect(images, boxes, hands)


def open_wrapped(wrapper, path: Path, spec: DetectorSpec):
    from core.detector.loading import open_detector

    return wrapper(open_detector(spec.path, threads=spec.threads), path)


def test_a_killed_workers_chunk_is_retried_and_the_result_still_equals(world, single, ray_local, tmp_path, caplog):
    marker = tmp_path / "killed.pid"
    spec = DetectorSpec("d0", str(world[3]), loader=functools.partial(open_wrapped, DiesOnce, marker))
    with pool(spec) as dying, Store(copy_store(world, tmp_path / "k.db")) as store:
        n = detect_capture(store, resolve_model(store, str(world[3])), world[2], BootstrapParams(), backend=dying)
        assert n == single[0] and detection_rows(store) == single[1]
    assert int(marker.read_text()) != os.getpid()  # an actor's process died, not this one
    assert "a worker died" in caplog.text


def test_a_rerun_after_a_partial_run_detects_only_what_is_left(world, single, ray_local, shared_pool, tmp_path):
    flag = tmp_path / "stop"
    spec = DetectorSpec("d0", str(world[3]), loader=functools.partial(open_wrapped, StopsOnFlag, flag))

    def stop_after_first_call(stage, done, total):
        flag.touch()

    with Store(copy_store(world, tmp_path / "p.db")) as store:
        model = resolve_model(store, str(world[3]))
        with pool(spec) as stopping, pytest.raises(RuntimeError, match="stopped mid-round"):
            detect_capture(store, model, world[2], BootstrapParams(), backend=stopping,
                           progress=stop_after_first_call)
        first = created_at(store)
        assert 0 < len(first) < single[0]
        n = detect_capture(store, model, world[2], BootstrapParams(), backend=shared_pool)
        assert n == single[0] - len(first)  # finished chunks were not redone ...
        assert {i: t for i, t in created_at(store).items() if i in first} == first  # ... nor rewritten
        assert detection_rows(store) == single[1]


def test_round_start_with_ray_queues_what_the_single_process_run_queues(world, ray_local, tmp_path, capsys):
    from app.cli import main

    queues = []
    for name, extra in (("one", []), ("ray", ["--ray", "auto", "--ray-workers", "1"])):
        db = copy_store(world, tmp_path / f"{name}.db")
        assert main(["round", "start", "--db", str(db), "--model", str(world[3]), "--no-progress", *extra]) == 0
        with Store(db) as store:
            rnd = store.get_round()
            queues.append((detection_rows(store), [(c.frame_id, c.rank) for c in store.candidates(rnd.index)]))
    assert queues[0] == queues[1] and queues[0][0]
    assert ray_local.is_initialized()  # joined this process's instance, and left it running
    db = str(copy_store(world, tmp_path / "many.db"))
    assert main(["round", "start", "--db", db, "--model", str(world[3]), "--ray", "auto", "--ray-workers", "9"]) == 1
    err = capsys.readouterr().err
    assert "--ray-workers 9: the Ray cluster has 2 CPUs" in err and err.count("\n") == 1, err
    with Store(db) as store:
        assert store.get_round() is None  # refused before the round was written


def test_mocap_with_ray_tracks_what_the_single_process_run_tracks(world, ray_local, tmp_path, capsys):
    from app.cli import main

    tracks = []
    for name, extra in (("one", []), ("ray", ["--ray", "auto", "--ray-workers", "1"])):
        db, out = copy_store(world, tmp_path / f"{name}.db"), tmp_path / f"{name}-out"
        assert main(["mocap", "--db", str(db), "--model", str(world[3]), "--out", str(out), "--no-glb",
                     "--no-progress", *extra]) == 0
        with Store(db) as store:
            with np.load(out / "tracks.npz") as npz:
                tracks.append((detection_rows(store), {k: npz[k] for k in npz.files}))
    assert "detected 60 images now" in capsys.readouterr().out
    (rows_one, npz_one), (rows_ray, npz_ray) = tracks
    assert rows_one == rows_ray and rows_one and npz_one.keys() == npz_ray.keys()
    for k in npz_one:
        assert np.array_equal(npz_one[k], npz_ray[k], equal_nan=npz_one[k].dtype.kind == "f"), k


def test_bad_ray_input_gives_one_line(world, tmp_path, capsys, monkeypatch):
    from app.cli import main

    db = str(copy_store(world, tmp_path / "b.db"))
    for ray_flag, says in (("127.0.0.1:1", "no Ray cluster answers at 127.0.0.1:1"),
                           ("host:port", "--ray host:port: not an address")):
        assert main(["round", "start", "--db", db, "--model", str(world[3]), "--ray", ray_flag]) == 1
        err = capsys.readouterr().err
        assert says in err and err.count("\n") == 1, err
    monkeypatch.setitem(sys.modules, "ray", None)  # as on a base install without the cluster extra
    assert main(["round", "start", "--db", db, "--model", str(world[3]), "--ray", "auto"]) == 1
    err = capsys.readouterr().err
    assert "pip install 'mvboot[cluster]'" in err and err.count("\n") == 1, err
    with Store(db) as store:
        assert store.get_round() is None  # refused before any work


def test_commands_run_without_ray_importable(tmp_path):
    code = ("import sys; sys.modules['ray'] = None\n"
            "from app.cli import main\n"
            "import app.cluster.options, app.cluster.backends, app.cluster.ray_pool\n"
            f"sys.exit(main(['init', '--db', {str(tmp_path / 'n.db')!r}]))\n")
    run = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert run.returncode == 0, run.stderr
