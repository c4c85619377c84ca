"""Bad values on the command line that crashed or hung: a --db symlink loop, a read-only SQLite URL the store would
have written anyway, a --host no server can bind (it hung after a warning), and the URL printed for an IPv6
wildcard. Each is one line naming the flag, at once."""

import time

import pytest

from app.ui.access import browser_host, check_host
from tests.test_faults import run_cli


@pytest.fixture
def loop(tmp_path):
    a, b = tmp_path / "loopA", tmp_path / "loopB"
    a.symlink_to(b)
    b.symlink_to(a)
    return a


@pytest.mark.parametrize("argv", [["status"], ["init"], ["review", "--auto"], ["round", "start"]])
def test_a_db_symlink_loop_is_one_line(loop, capsys, argv):
    rc, err = run_cli([*argv, "--db", str(loop)], capsys)
    assert rc == 1 and len(err) == 1 and "cannot be resolved" in err[0] and str(loop) in err[0], err


def test_a_read_only_sqlite_url_is_refused_and_nothing_is_written(tmp_path, capsys):
    db = tmp_path / "m.db"
    assert run_cli(["init", "--db", str(db)], capsys)[0] == 0
    before = db.stat().st_mtime_ns, db.stat().st_size
    rc, err = run_cli(["status", "--db", f"sqlite:///{db}?mode=ro"], capsys)
    assert rc == 1 and len(err) == 1 and "mode=ro" in err[0], err
    assert (db.stat().st_mtime_ns, db.stat().st_size) == before


@pytest.mark.parametrize("host", ["999.1.1.1", "not a host", "a..b", "x-"])
def test_a_host_no_server_can_bind_is_one_line_at_once(tmp_path, capsys, host):
    for argv in (["serve", "--db", str(tmp_path / "m.db")], ["play", str(tmp_path)]):
        t0 = time.perf_counter()
        rc, err = run_cli([*argv, "--host", host], capsys)
        assert rc != 0 and err and "--host" in err[-1] and host in err[-1], err
        assert time.perf_counter() - t0 < 5.0


def test_hosts_that_bind_pass_and_urls_a_browser_can_open():
    for host in ("127.0.0.1", "0.0.0.0", "::", "::1", "localhost"):
        assert check_host(host) == host
    assert browser_host("::") == "[::1]" and browser_host("0.0.0.0") == "127.0.0.1"
    assert browser_host("::1") == "[::1]" and browser_host("10.1.2.3") == "10.1.2.3"


def _coco(tmp_path, mutate):
    import json

    import cv2
    import numpy as np

    folder = tmp_path / "coco"
    folder.mkdir(exist_ok=True)
    cv2.imwrite(str(folder / "hand.jpg"), np.zeros((64, 64, 3), np.uint8))
    kp = np.random.default_rng(2).uniform(5, 60, (21, 2))
    doc = {"images": [{"id": 1, "file_name": "hand.jpg", "width": 64, "height": 64}],
           "annotations": [{"id": 1, "image_id": 1, "category_id": 1, "num_keypoints": 21,
                            "keypoints": np.column_stack([kp, np.full(21, 2)]).ravel().tolist()}],
           "categories": [{"id": 1, "name": "hand", "keypoints": [str(i) for i in range(21)]}]}
    mutate(doc)
    path = folder / "hands.json"
    path.write_text(json.dumps(doc).replace("Infinity", "1e400"))  # JSON has no infinity: 1e400 overflows to it
    return path


def _set(doc, where, key, value):
    (doc["images"][0] if where == "image" else doc["annotations"][0])[key] = value


def _kp(doc, f):
    a = doc["annotations"][0]
    a["keypoints"] = f(a["keypoints"])


COCO_CASES = {
    "images[0].id a list": (lambda d: _set(d, "image", "id", [1]), "images[0].id"),
    "image_id a dict": (lambda d: _set(d, "ann", "image_id", {"a": 1}), "image_id"),
    "width null is unknown": (lambda d: _set(d, "image", "width", None), None),
    "width 1e400": (lambda d: _set(d, "image", "width", float("inf")), "images[0].width"),
    "keypoints nested": (lambda d: _kp(d, lambda k: [k[i:i + 3] for i in range(0, 63, 3)]), "flat list of numbers"),
    "keypoints as strings": (lambda d: _kp(d, lambda k: [str(x) for x in k]), "flat list of numbers"),
    "a coordinate 1e308": (lambda d: _kp(d, lambda k: [1e308, *k[1:]]), "outside"),
    "a negative coordinate": (lambda d: _kp(d, lambda k: [-40.0, *k[1:]]), "outside"),
    "a visibility flag 7": (lambda d: _kp(d, lambda k: [*k[:2], 7, *k[3:]]), "visibility flags"),
}


@pytest.mark.parametrize("case", list(COCO_CASES))
def test_a_coco_field_of_the_wrong_kind_is_one_line_naming_it(tmp_path, capsys, case):
    mutate, expected = COCO_CASES[case]
    path = _coco(tmp_path, mutate)
    db = tmp_path / "c.db"
    rc, err = run_cli(["import", "coco", str(path), "--db", str(db)], capsys)
    if expected is None:
        assert rc == 0, err
    else:
        assert rc == 1 and len(err) == 1 and str(path) in err[0] and expected in err[0], err


def test_a_graph_checkpoint_with_int_weights_is_one_line_in_detect(tmp_path, capsys, mediapipe_models):
    import cv2
    import numpy as np
    import torch

    from core.detector.checkpoint import load_raw

    ckpt = load_raw(mediapipe_models["mediapipe"])
    ckpt["state_dict"] = {name: 3 for name in ckpt["state_dict"]}  # plain ints where tensors belong
    bad = tmp_path / "ints.pt"
    torch.save(ckpt, bad)
    img = tmp_path / "hand.jpg"
    cv2.imwrite(str(img), np.zeros((64, 64, 3), np.uint8))
    rc, err = run_cli(["detect", "--model", str(bad), "--out", str(tmp_path / "out"), str(img)], capsys)
    assert rc == 1 and len(err) == 1 and str(bad) in err[0] and "does not load" in err[0], err
