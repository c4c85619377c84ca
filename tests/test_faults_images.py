"""Image files that must not be read as they are: a FIFO (blocks the reader), a link to /dev/zero (never ends), a
PNG whose header claims 60000 × 60000 pixels (aborts or exhausts a decoder). Each is refused in one line or marked
and skipped, at import, detection and training alike, and the run goes on."""

import os
import struct
import threading
import zlib

import pytest

from app.loop.detect import detect_capture, read_rgb
from app.loop.detectors import resolve_model
from core.formats.images import MAX_IMAGE_PIXELS, probe_image_bytes
from core.params import BootstrapParams
from core.samples import ImageReadError, image_problem, load_image
from db.panoptic import import_panoptic, probe_image
from db.store import Store
from tests.test_pipeline import world  # noqa: F401 - the module's capture fixture


def png(w: int, h: int) -> bytes:
    """A structurally valid PNG whose header says w × h."""
    def chunk(kind, body):
        return struct.pack(">I", len(body)) + kind + body + struct.pack(">I", zlib.crc32(kind + body))

    return (b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, 8, 2, 0, 0, 0))
            + chunk(b"IDAT", zlib.compress(b"\0" * 16)) + chunk(b"IEND", b""))


def within(seconds, fn, *args):
    """fn(*args) in a thread; fails the test if it has not returned in `seconds` (a reader blocked on a FIFO)."""
    out = {}

    def run():
        try:
            out["v"] = fn(*args)
        except BaseException as exc:  # noqa: BLE001 - raised again in the test's thread
            out["e"] = exc

    t = threading.Thread(target=run, daemon=True)
    t.start()
    t.join(seconds)
    assert not t.is_alive(), f"{fn.__name__} still blocked after {seconds} s"
    if "e" in out:
        raise out["e"]
    return out.get("v")


@pytest.fixture
def odd_files(tmp_path):
    fifo = tmp_path / "fifo.jpg"
    os.mkfifo(fifo)
    zero = tmp_path / "zero.jpg"
    zero.symlink_to("/dev/zero")
    huge = tmp_path / "huge.png"
    huge.write_bytes(png(60000, 60000))
    return fifo, zero, huge


def test_probes_and_readers_refuse_them_at_once(odd_files):
    fifo, zero, huge = odd_files
    for path in (fifo, zero):
        status, _, _, why = within(5, probe_image, path)
        assert status == "corrupt" and "not a regular file" in why
        assert within(5, read_rgb, str(path)) is None
        assert within(5, image_problem, path)[0] == "corrupt"
        with pytest.raises(ImageReadError, match="not a regular file"):
            within(5, load_image, path)
    status, w, h, why = probe_image(huge)
    assert (status, w, h) == ("corrupt", 60000, 60000) and str(MAX_IMAGE_PIXELS) in why
    assert read_rgb(str(huge)) is None
    with pytest.raises(ImageReadError, match="60000x60000"):
        load_image(huge)
    assert probe_image_bytes(png(640, 480))[0] == "ok"  # an ordinary header passes


def test_a_capture_image_that_turns_odd_after_import_is_marked_and_detection_goes_on(world, tmp_path):  # noqa: F811
    root, cap, _, d0 = world
    with Store(tmp_path / "f.db") as store:
        cid = import_panoptic(store, cap).capture_id
        model = resolve_model(store, str(d0))
        grid = store.image_grid(cid)
        victims = [grid.paths[2][1], grid.paths[4][3], grid.paths[6][0]]
        saved = [open(p, "rb").read() for p in victims]
        try:
            os.remove(victims[0])
            os.mkfifo(victims[0])  # a FIFO in place of an image
            os.remove(victims[1])
            os.symlink("/dev/zero", victims[1])
            with open(victims[2], "wb") as fh:
                fh.write(png(60000, 60000))
            n = within(120, detect_capture, store, model, cid, BootstrapParams())
            assert n == grid.ok.sum() - 3
            status = store.image_grid(cid).status
            assert [status[2][1], status[4][3], status[6][0]] == ["corrupt"] * 3
            # the capture imported again: the three are recorded as not usable, the rest as before
            rep = within(60, import_panoptic, store, cap)
            assert rep.images_by_status.get("corrupt", 0) >= 3
        finally:
            for p, data in zip(victims, saved, strict=True):
                if os.path.lexists(p):
                    os.remove(p)
                with open(p, "wb") as fh:
                    fh.write(data)
