"""`mvboot serve` on a store this process may not write: served read-only with a notice, never a traceback.

The server runs without the capabilities that let root write any file (setpriv), on a store file and folder
without write permission: a genuinely read-only store, as another user's or a read-only mount's would be.
"""
# ruff: noqa: F811 - pytest fixtures imported from tests/test_ui.py are parameters here

from __future__ import annotations

import hashlib
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest

from tests.test_ui import ROOT, browser, capture_dir, free_port, review  # noqa: F401
from tests.test_ui_verify import candidate, open_page

SETPRIV = shutil.which("setpriv")
NO_OVERRIDE = [SETPRIV, "--bounding-set=-dac_override,-dac_read_search,-fowner", "--"] if SETPRIV else []


def _cannot_write(probe: Path) -> bool:
    """Whether a process started through NO_OVERRIDE is refused writing a file without write permission."""
    probe.write_text("x")
    probe.chmod(0o444)
    got = subprocess.run([*NO_OVERRIDE, sys.executable, "-c", f"open({str(probe)!r}, 'a')"], capture_output=True)
    probe.chmod(0o644)
    return got.returncode != 0


@pytest.fixture
def read_only_store(review, tmp_path):
    if not SETPRIV or not _cannot_write(tmp_path / "probe"):
        pytest.skip("no way here to run a process that may not write a file (setpriv without CAP_DAC_OVERRIDE)")
    review["store"].close()
    db = Path(review["db"])
    folder = tmp_path / "ro"
    folder.mkdir()
    target = folder / "ui.db"
    shutil.copyfile(db, target)
    target.chmod(0o444)
    folder.chmod(0o555)
    yield target
    folder.chmod(0o755)
    target.chmod(0o644)


def test_serve_on_a_read_only_store_browses_it_with_a_notice_and_writes_nothing(browser, read_only_store):
    db = read_only_store
    before = hashlib.sha256(db.read_bytes()).hexdigest()
    port = free_port()
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    proc = subprocess.Popen([*NO_OVERRIDE, sys.executable, "-m", "app", "serve", "--db", str(db), "--port",
                             str(port)], cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            text=True)
    out = []
    try:
        for line in proc.stdout:
            out.append(line)
            if "mvboot UI at" in line:
                break
        notice = [ln for ln in out if "serving it read-only" in ln]
        assert len(notice) == 1 and str(db) in notice[0], "".join(out)
        ctx, page = open_page(browser, f"http://127.0.0.1:{port}/")
        try:
            page.get_by_text("Read-only store").first.wait_for(timeout=15_000)
            first = candidate(page)
            assert first not in (None, "none")
            assert page.get_by_role("button", name="Accept (Y)").count() == 0  # no verdict controls
            page.wait_for_timeout(300)
            page.keyboard.press("y")
            page.get_by_text("served read-only").first.wait_for(timeout=10_000)
            page.keyboard.press("k")  # the next frame of the queue
            page.wait_for_function(f"() => document.querySelector('#mvb-grid')?.dataset.candidate !== '{first}'",
                                   timeout=10_000)
            page.get_by_role("button", name="Dashboard").click()
            page.get_by_text("Median residual per camera").wait_for(timeout=15_000)
        finally:
            ctx.close()
        time.sleep(0.5)
    finally:
        proc.terminate()
        rest, _ = proc.communicate(timeout=20)
        out.append(rest)
    log = "".join(out)
    assert "Traceback" not in log, log
    assert hashlib.sha256(db.read_bytes()).hexdigest() == before
    assert sorted(p.name for p in db.parent.iterdir()) == ["ui.db"]  # no -wal or -shm beside it
