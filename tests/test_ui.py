"""The browser UI in a real browser: Debian chromium driven by Python playwright (headless, software WebGL).

One tiny synthetic capture (dome10, 12 frames, 240×180) is rendered per session; each test gets its own store with
round 0 queued from noisy ground truth (tests/sample_store.py), so no detector is needed except for the retrain test.
"""

from __future__ import annotations

import os
import signal
import socket
import sqlite3
import statistics
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("playwright")
from tests.browser import ARGS, CHROMIUM, candidate, open_page  # noqa: E402

if not os.path.exists(CHROMIUM):
    pytest.skip("Debian chromium is not installed (./run.sh test installs it)", allow_module_level=True)

from playwright.sync_api import sync_playwright  # noqa: E402

from app.ui.server import UIServer  # noqa: E402
from db.models import RoundStatus  # noqa: E402
from tests.sample_store import build_review_store, make_capture  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def capture_dir(tmp_path_factory):
    return make_capture(tmp_path_factory.mktemp("ui_capture") / "cap", rig="dome10", frames=12, width=240,
                        height=180)


@pytest.fixture
def review(request, tmp_path, capture_dir):
    """Round 0 queued in a fresh store: an SQLite file, or a PostgreSQL database where a test parametrizes
    `review` indirectly with "postgresql" (info["db"]: the file, or the URL)."""
    backend = getattr(request, "param", "sqlite")
    db = tmp_path / "ui.db" if backend == "sqlite" else request.getfixturevalue("postgres").create_database()
    info = build_review_store(db, capture_dir)
    info["db"] = db
    yield info
    info["store"].close()


@pytest.fixture(scope="module")
def browser():
    with sync_playwright() as p:
        b = p.chromium.launch(executable_path=CHROMIUM, headless=True, args=ARGS)
        yield b
        b.close()


@pytest.fixture
def server(review):
    ui = UIServer(review["store"], "127.0.0.1", free_port(), prefetch=3).start()
    yield ui
    ui.stop()


def press_and_wait(page, key: str, timeout: float = 10.0) -> tuple[str, float]:
    """Press a hotkey; wait until the grid shows another candidate. Returns (new candidate, seconds)."""
    before = candidate(page)
    page.wait_for_timeout(200)  # a person looks at the frame first (faster keys are ignored as repeats)
    t0 = time.perf_counter()
    page.keyboard.press(key)
    page.wait_for_function(
        "b => { const g = document.querySelector('#mvb-grid'); return g && g.dataset.candidate !== b; }",
        arg=before, timeout=timeout * 1000)
    return candidate(page), time.perf_counter() - t0


def verdicts(db) -> list[tuple]:
    """The verdict rows, read by a connection of their own (not the server's); `db` a file or a store URL."""
    sql = "SELECT candidate_id, reviewer, decision, rejected_fingers FROM verdict ORDER BY id"
    if "://" in str(db):
        from sqlalchemy import create_engine

        engine = create_engine(str(db))
        try:
            with engine.connect() as conn:
                return [tuple(r) for r in conn.exec_driver_sql(sql)]
        finally:
            engine.dispose()
    con = sqlite3.connect(db)
    try:
        return con.execute(sql).fetchall()
    finally:
        con.close()


# -- review ----------------------------------------------------------------------------------------------------------
ON_EACH_BACKEND = pytest.mark.parametrize("review", ["sqlite", "postgresql"], indirect=True)  # the core flow on each


@ON_EACH_BACKEND
def test_review_five_frames_by_hotkey_then_undo(browser, server, review):
    ctx, page = open_page(browser, server.url)
    try:
        seen = [candidate(page)]
        latencies = []
        for i, key in enumerate(["y", "n", "y", "k", "y"]):
            if i == 2:
                page.keyboard.press("2")  # reject the index finger of an accepted frame
                page.wait_for_timeout(300)
            nxt, dt = press_and_wait(page, key)
            seen.append(nxt)
            latencies.append(dt)
        rows = verdicts(review["db"])
        assert [r[2] for r in rows] == ["accept", "reject", "accept", "skip", "accept"]
        assert [str(r[0]) for r in rows] == seen[:5]
        assert len({r[1] for r in rows}) == 1 and rows[0][1].startswith("reviewer-")
        assert "index" in rows[2][3]
        print(f"key -> next frame in the browser: median {statistics.median(latencies):.3f} s, "
              f"max {max(latencies):.3f} s")
        assert statistics.median(latencies) < 1.0
        # R toggles the raw detections on the same frame
        html0 = page.locator("#mvb-grid").inner_html()
        page.keyboard.press("r")
        page.wait_for_function("h => document.querySelector('#mvb-grid').innerHTML !== h", arg=html0, timeout=10_000)
        assert candidate(page) == seen[5]
        # undo: the last verdict is withdrawn and its frame comes back to this reviewer
        back, _ = press_and_wait(page, "u")
        assert back == seen[4]
        rows = verdicts(review["db"])
        assert rows[-1][2] == "undo" and str(rows[-1][0]) == seen[4]
        assert review["store"].get_candidate(int(seen[4])).decision is None
        # a double press (or key repeat) does not judge a frame the browser has not shown yet
        n = len(verdicts(review["db"]))
        before = candidate(page)
        page.wait_for_timeout(300)
        page.keyboard.press("y")
        page.keyboard.press("y")
        page.wait_for_function("b => document.querySelector('#mvb-grid').dataset.candidate !== b", arg=before)
        page.wait_for_timeout(800)
        assert len(verdicts(review["db"])) == n + 1
        prep = [t["total_ms"] for t in server.app.timings[1:]]
        print(f"server-side frame preparation (V=10): median {statistics.median(prep):.1f} ms")
    finally:
        ctx.close()


def test_finger_keys_act_only_in_verify(browser, server, review):
    ctx, page = open_page(browser, server.url)
    try:
        candidate(page)
        ui = next(iter(server.clients.values()))
        page.get_by_role("button", name="Annotate").click()
        page.wait_for_timeout(500)
        for key in "12345":
            page.keyboard.press(key)
        page.wait_for_timeout(500)
        assert not any(cb.value for cb in ui.verify.fingers)  # Annotate's keys left Verify's boxes alone
        page.get_by_role("button", name="Verify").click()
        page.wait_for_timeout(500)
        page.keyboard.press("2")
        deadline = time.time() + 10
        while time.time() < deadline and not ui.verify.fingers[1].value:
            time.sleep(0.1)
        assert [cb.value for cb in ui.verify.fingers] == [False, True, False, False, False]
    finally:
        ctx.close()


@ON_EACH_BACKEND
def test_two_browsers_get_different_frames_and_reload_resumes(browser, server, review):
    ctx1, p1 = open_page(browser, server.url)
    ctx2, p2 = open_page(browser, server.url)
    try:
        c1, c2 = candidate(p1), candidate(p2)
        assert c1 != c2
        leases = {c.id: c.lease_reviewer for c in review["store"].candidates(review["round_index"]) if c.lease_reviewer}
        assert len(set(leases.values())) == 2
        p1.reload()
        p1.wait_for_selector("#mvb-grid[data-candidate]", timeout=30_000)
        assert candidate(p1) == c1  # same reviewer (localStorage), same claim
        n1, _ = press_and_wait(p1, "y")
        assert n1 not in (c1, c2)
        assert candidate(p2) == c2
    finally:
        ctx1.close()
        ctx2.close()


def test_empty_store_says_what_to_do(browser, tmp_path):
    from db.store import Store

    with Store(tmp_path / "empty.db") as store:
        ui = UIServer(store, "127.0.0.1", free_port()).start()
        ctx, page = open_page(browser, ui.url)
        try:
            page.get_by_text("No round yet").wait_for(timeout=10_000)
            assert candidate(page) == "none"
        finally:
            ctx.close()
            ui.stop()


# -- kill -9 ---------------------------------------------------------------------------------------------------------
def _spawn(db, port):
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    proc = subprocess.Popen([sys.executable, "-m", "app", "serve", "--db", str(db), "--port", str(port)], cwd=ROOT,
                            env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    deadline = time.time() + 60
    seen = []
    for line in proc.stdout:
        seen.append(line)
        if "mvboot UI at" in line:
            if f":{port}/" not in line:  # viser moved to the next free port
                proc.kill()
                raise RuntimeError(f"port {port} busy: {line}")
            return proc
        if time.time() > deadline:
            break
    proc.kill()
    raise RuntimeError("server did not start:\n" + "".join(seen[-30:]))


def test_kill9_mid_review_loses_no_committed_verdict(browser, review):
    db = review["db"]
    review["store"].close()
    port = free_port()
    proc = _spawn(db, port)
    ctx = browser.new_context(viewport={"width": 1400, "height": 900})
    try:
        _, page = open_page(browser, f"http://127.0.0.1:{port}/", ctx)
        for key in ("y", "n", "y"):
            press_and_wait(page, key)
        current = candidate(page)
        committed = verdicts(db)
        assert len(committed) == 3
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(10)
        for attempt in range(3):  # same origin: the browser's localStorage keeps its reviewer id
            try:
                proc = _spawn(db, port)
                break
            except RuntimeError:  # the killed server's port not free yet
                if attempt == 2:
                    raise
                time.sleep(2)
        assert verdicts(db) == committed
        page.goto(f"http://127.0.0.1:{port}/")
        page.wait_for_selector("#mvb-grid[data-candidate]", timeout=30_000)
        assert candidate(page) == current  # the same browser resumes its claimed frame
        press_and_wait(page, "y")
        assert len(verdicts(db)) == 4
    finally:
        ctx.close()
        proc.kill()
        proc.wait(10)


# -- annotate --------------------------------------------------------------------------------------------------------
def _screen_xy(cam, X, box):
    import viser.transforms as tf

    R = tf.SO3(np.asarray(cam.wxyz)).as_matrix()
    Xc = R.T @ (np.asarray(X, float) - np.asarray(cam.position))
    t = np.tan(cam.fov / 2)
    aspect = box["width"] / box["height"]
    sx = (Xc[0] / Xc[2] / (t * aspect) + 1) / 2 * box["width"] + box["x"]
    sy = (Xc[1] / Xc[2] / t + 1) / 2 * box["height"] + box["y"]
    return sx, sy


def test_annotate_21_clicks_are_stored_within_2px(browser, server, review):
    from app.ui.annotate.geometry import pixel_to_world
    from core.skeleton import KEYPOINT_NAMES

    ctx, page = open_page(browser, server.url)
    try:
        page.get_by_role("button", name="Annotate").click()
        page.get_by_text("0 placed").wait_for(timeout=15_000)
        ui = next(iter(server.clients.values()))
        ann = ui.annotate
        H, W = ann.image.shape[:2]
        cam = ui.client.camera
        deadline = time.time() + 10
        while time.time() < deadline and abs(cam.position[2] - ann.client.camera.position[2]) > 1e-3:
            time.sleep(0.1)
        time.sleep(0.8)  # the browser reports its camera after applying ours
        box = page.locator("canvas").first.bounding_box()
        panel = page.get_by_role("button", name="Save label").bounding_box()
        rng = np.random.default_rng(0)
        targets = []
        while len(targets) < 21:
            px = np.array([rng.uniform(10, W - 10), rng.uniform(10, H - 10)])
            sx, sy = _screen_xy(cam, pixel_to_world(px[0], px[1], ann.render_wh, (W, H)), box)
            if box["x"] + 5 < sx < panel["x"] - 60 and 170 < sy < box["y"] + box["height"] - 5:
                targets.append((px, (sx, sy)))
        image_id = ann.image_id
        for k, (_, (sx, sy)) in enumerate(targets):
            page.mouse.click(sx, sy)
            page.get_by_text(f"{k + 1} placed").wait_for(timeout=10_000)
            if k == 4:  # a label with unset joints is refused
                page.get_by_role("button", name="Save label").click()
                page.get_by_text("Not saved: 16 joint(s) not set").wait_for(timeout=10_000)
                assert not review["store"].labels_for_image(image_id)
        # undo the last click, then place it again
        page.keyboard.press("u")
        page.get_by_text("20 placed").wait_for(timeout=10_000)
        page.mouse.click(*targets[20][1])
        page.get_by_text("21 placed").wait_for(timeout=10_000)
        def pick(joint: str) -> None:  # choose the joint to edit, and let the browser catch up
            ann.joint_dd.value = joint
            page.wait_for_timeout(300)

        # move the wrist: pick it, click elsewhere (where joint 1 is)
        pick("wrist")
        page.mouse.click(*targets[1][1])
        page.wait_for_timeout(500)
        # joint 19 occluded (re-placed with O), joint 20 absent (X)
        pick(KEYPOINT_NAMES[19])
        page.keyboard.press("o")
        page.get_by_text("(occluded)").wait_for(timeout=10_000)
        page.mouse.click(*targets[19][1])
        page.wait_for_timeout(500)
        pick(KEYPOINT_NAMES[20])
        page.keyboard.press("x")
        page.get_by_text("20 placed, 1 absent").wait_for(timeout=10_000)
        page.get_by_role("button", name="Save label").click()
        page.get_by_text("Saved label").wait_for(timeout=10_000)
        labels = review["store"].labels_for_image(image_id)
        assert len(labels) == 1 and labels[0].source == "manual"
        got = np.asarray(labels[0].keypoints)
        want = np.array([t[0] for t in targets])
        want[0] = targets[1][0]
        err = np.linalg.norm(got[:20] - want[:20], axis=1)
        print(f"annotation click error: median {np.median(err):.2f} px, max {err.max():.2f} px")
        assert err.max() < 2.0
        assert np.isnan(got[20]).all() and labels[0].weight[20] == 0 and labels[0].weight[:20].min() == 1
        assert not labels[0].visible[19] and labels[0].visible[:19].all()
        assert labels[0].created_by.startswith("reviewer-")
        ann.joint_dd.value = KEYPOINT_NAMES[7]
        ann.next_image()  # a new image starts at the wrist, whatever joint was selected before
        page.get_by_text("0 placed").wait_for(timeout=10_000)
        assert ann.joint_dd.value == KEYPOINT_NAMES[0] and ann.image_id != image_id
    finally:
        ctx.close()


# -- retrain ---------------------------------------------------------------------------------------------------------
def test_retrain_tiny_model_progress_bar_finishes(browser, review, tmp_path):
    from app.loop.shadow import gt_samples
    from core.detector.toydata import make_stick_singles
    from core.training import TrainConfig, load_singles, train

    store = review["store"]
    cfg = TrainConfig(epochs=1, batch_size=8, threads=1, warmup_steps=2,
                      model={"input_size": 32, "widths": (8, 16, 16), "feature_channels": 32, "stage_channels": 16})
    singles = make_stick_singles(tmp_path / "singles", 16, seed=3, size=64)
    train(load_singles(singles), tmp_path / "d0.pt", cfg)
    d0 = store.add_model("tiny-d0", path=str(tmp_path / "d0.pt"), architecture="cpu")
    rnd = store.get_round(0)
    store.update_round(rnd.index, model_in_id=d0.id)
    for c in store.candidates(rnd.index)[:4]:
        store.add_verdict(c.id, "t", "accept")
    cfg2 = TrainConfig(**{**cfg.__dict__, "epochs": 2})
    ui = UIServer(store, "127.0.0.1", free_port(), finish_kwargs={"config": cfg2, "max_samples": 24,
                                                                  "out_dir": str(tmp_path / "models"),
                                                                  "eval_capture_ids": [review["capture_id"]]},
                  prefetch=0).start()
    ctx, page = open_page(browser, ui.url)
    jobs = ui.app.jobs
    report = jobs._progress

    def paced(stage, done, total):  # one report per 0.6 s, so the browser can see each value reported
        report(stage, done, total)
        time.sleep(0.6)

    jobs._progress = paced
    try:
        page.get_by_role("button", name="Retrain: finish round, train next detector").click()
        bar = page.locator("[role=progressbar]").first
        values = []  # the bar's values in the order the browser showed them
        deadline = time.time() + 120
        while time.time() < deadline:
            v = float(bar.get_attribute("aria-valuenow") or 0)
            if not values or v != values[-1]:
                values.append(v)
            if page.get_by_text("retrain done").count():
                break
            time.sleep(0.1)
        page.get_by_text("PCK@0.2 before").wait_for(timeout=10_000)
        page.get_by_text("validation on held-out labels").wait_for(timeout=10_000)
        assert float(bar.get_attribute("aria-valuenow")) == 100.0
        # the bar moves forward, through the training steps, and never back; a browser under load may miss a
        # value, so two distinct values strictly between 0 and 100 are required (a bar that jumps to the end has one)
        assert values == sorted(values), values
        assert len({v for v in values if 0 < v < 100}) >= 2, values
        r = store.get_round(0)
        assert r.status == "finished" and r.model_out_id is not None
        assert "pck_after" in r.metrics and "without the 4 frame(s) labelled for training" in r.metrics[
            "pck_measured_on"]
        assert r.metrics["pck_after"]["all"]["examples"] < len(gt_samples(store, review["capture_id"]))
        # the dashboard plots PCK per round, and says what it was measured on
        page.get_by_role("button", name="Dashboard").click()
        page.locator("#mvb-pck-plot").wait_for(timeout=20_000)
        assert page.get_by_text("Section 5 prediction").count() == 1
        assert "labelled for training" in page.locator("#mvb-pck-measured-on").inner_text()
        assert page.get_by_text("validation (held-out labels)").count() == 1  # the rounds table's column
        assert page.get_by_text(r.metrics["validation"]["verdict"] + ", PCK@0.2").count() >= 1
        # the next round's queue is offered, and starting it runs in the background too
        page.get_by_role("button", name="Verify").click()
        next_btn = page.get_by_role("button", name="Start next round (new queue)")
        assert next_btn.is_enabled()
        next_btn.click()
        page.get_by_text("next_round done").wait_for(timeout=60_000)
        r1 = store.get_round(1)
        assert r1 is not None and r1.model_in_id == r.model_out_id and r1.status == "review"
    finally:
        ctx.close()
        ui.stop()


# -- no browser ------------------------------------------------------------------------------------------------------
def test_failed_job_reports_error_and_keeps_state(review):
    from app.ui.retrain import JobRunner

    def boom(store, round_index, progress=None, **kw):
        progress("train", 1, 4)
        raise RuntimeError("disk full")

    jobs = JobRunner(review["store"], finish_fn=boom)
    seen = []
    jobs.listeners.append(lambda st: seen.append((st.running, st.error)))
    assert jobs.start("retrain", 0)
    jobs.join(10)
    assert jobs.state.error == "RuntimeError: disk full" and not jobs.state.running
    assert "failed" in jobs.state.summary() and "previous model" in jobs.state.summary()
    assert review["store"].get_round(0).status == RoundStatus.REVIEW
    assert jobs.start("retrain", 0)  # the lock was released
    jobs.join(10)


def test_ray_to_pixel_round_trip():
    import viser.transforms as tf

    from app.ui.annotate.geometry import ray_to_pixel

    rw, W, H = (160.0, 100.0), 480, 300
    wxyz = tf.SO3.from_x_radians(0.3).wxyz
    pos = np.array([10.0, 0.0, 0.0])
    R = tf.SO3(wxyz).as_matrix()
    for px, py in [(0, 0), (240.5, 120.25), (479, 299)]:
        local = np.array([((px + 0.5) / W - 0.5) * rw[0], ((py + 0.5) / H - 0.5) * rw[1], 0.0])
        X = R @ local + pos
        o = X + R @ np.array([0.3, -0.2, -50.0])
        got = ray_to_pixel(o, X - o, wxyz, pos, rw, (W, H))
        assert np.allclose(got, (px, py), atol=1e-6)


def test_public_host_warns(review, capsys):
    from app.ui.server import is_loopback

    assert is_loopback("127.0.0.1") and is_loopback("localhost") and not is_loopback("0.0.0.0")
    UIServer(review["store"], "0.0.0.0", free_port())  # not started
    assert "warning" in capsys.readouterr().err


def test_dashboard_flags_offset_camera(tmp_path, capture_dir):
    from app.ui.dashboard import camera_residuals, dashboard_html
    from app.ui.state import App

    info = build_review_store(tmp_path / "off.db", capture_dir, offset_view=3, offset_px=20.0)
    cr = camera_residuals(info["store"], info["round_index"], info["capture_id"])
    assert cr["flagged"] == [cr["names"][3]]
    html = dashboard_html(App(info["store"]))
    assert "likely calibration fault" in html and "Section 5 prediction" in html
    table = html.split("id='mvb-camera-residuals'", 1)[1].split("</table>", 1)[0]
    assert table.count("<tr") == len(cr["names"]) + 1 and "calibration?" in table  # one row per camera, a header
    assert cr["consistency"][3] > 0.9 and cr["detector"] == []
    info["store"].close()


def test_dashboard_calls_a_camera_the_detector_is_bad_at_a_detector_residual_not_a_calibration_fault(
        tmp_path, capture_dir, browser):
    """A view with large residuals in every direction (the detector is worse there; the calibration is exact) is
    named a high detector residual, never a calibration fault."""
    from app.ui.dashboard import camera_residuals, dashboard_html
    from app.ui.state import App

    info = build_review_store(tmp_path / "noisy.db", capture_dir, noisy_view=3, noisy_px=20.0)
    cr = camera_residuals(info["store"], info["round_index"], info["capture_id"])
    assert cr["detector"] == [cr["names"][3]] and cr["flagged"] == []
    assert cr["consistency"][3] < 0.3
    app = App(info["store"])
    html = dashboard_html(app)
    assert "likely calibration fault" not in html and "high detector residual" in html
    # Section 5 beside it: the detector's PCK within the round's σ, measured on the round's own detections
    from app.ui.dashboard import prediction

    pred = prediction(app, info["store"].get_round(0), info["capture_id"])
    assert pred["sigma"] == 4.0 and 0.5 < pred["pck_known"] < 0.99
    assert f"measured PCK within σ {pred['pck_known']:.2f}" in html and "assumed" not in html
    # and so in the browser's Dashboard
    ui = UIServer(info["store"], "127.0.0.1", free_port(), prefetch=0).start()
    try:
        ctx, page = open_page(browser, ui.url)
        try:
            page.get_by_role("button", name="Dashboard").click()
            page.locator("#mvb-detector-flag").wait_for(timeout=20_000)
            assert cr["names"][3] in page.locator("#mvb-detector-flag").inner_text()
            assert page.locator("#mvb-calib-flag").count() == 0
            theory = page.locator("#mvb-theory-head").inner_text()
            assert "σ = 4 px (the round's)" in theory and "measured on the round's detections" in theory
        finally:
            ctx.close()
    finally:
        ui.stop()
        info["store"].close()


def test_store_strings_reaching_html_never_run_script(browser, review):
    """Capture, camera and model names with an `<img onerror>` payload: the Verify grid and the Dashboard show
    them as text and no script runs."""
    payload = '<img src=x onerror="window.__mvb_xss=1">'
    con = sqlite3.connect(review["db"])
    try:
        con.execute("UPDATE capture SET name = ?", (f"cap{payload}",))
        con.execute("UPDATE camera SET name = ? WHERE id = (SELECT min(id) FROM camera)", (f"c{payload}",))
        con.execute("UPDATE model SET name = 'm' || id || ?", (payload,))
        con.commit()
    finally:
        con.close()
    srv = UIServer(review["store"], "127.0.0.1", free_port()).start()
    ctx, page = open_page(browser, srv.url)
    try:
        candidate(page)
        page.wait_for_timeout(1500)
        page.get_by_role("button", name="Dashboard").click()
        page.get_by_text("Rounds").first.wait_for(timeout=15_000)
        page.wait_for_timeout(1500)
        assert page.evaluate("window.__mvb_xss") is None
        ui = next(iter(srv.clients.values()))
        assert "&lt;img src=x onerror" in ui.dash.content or "&lt;img src=x onerror" in ui.verify.grid.content
    finally:
        ctx.close()
        srv.stop()


def test_a_closed_tab_releases_its_claim(browser, server, review):
    ctx, page = open_page(browser, server.url)
    cid = int(candidate(page))
    store = review["store"]
    held = [c for c in store.candidates(review["round_index"]) if c.id == cid][0]
    assert held.lease_reviewer is not None
    ctx.close()
    deadline = time.time() + 15
    while time.time() < deadline:
        c = [c for c in store.candidates(review["round_index"]) if c.id == cid][0]
        if c.lease_reviewer is None:
            break
        time.sleep(0.2)
    assert c.lease_reviewer is None and c.decision is None  # back in the queue, unjudged


def test_verify_shows_the_finger_legend_and_names_untriangulated_fingers(browser, server, review):
    from app.ui.verify_panel import untriangulated_fingers

    pts = np.zeros((21, 3))
    pts[[1, 2]] = np.nan  # two thumb joints
    pts[20] = np.nan  # the little fingertip
    assert untriangulated_fingers(pts) == ["thumb (2 of 4 joints)", "little (1 of 4 joints)"]
    assert untriangulated_fingers(np.zeros((21, 3))) == []
    ctx, page = open_page(browser, server.url)
    try:
        candidate(page)
        legend = page.locator("#mvb-finger-legend").inner_text()
        assert all(f"{i + 1} {n}" in legend for i, n in enumerate(["thumb", "index", "middle", "ring", "little"]))
    finally:
        ctx.close()


def test_annotate_finds_images_by_frame_and_camera_unlabelled_first(review):
    from app.ui.state import App

    store, cid = review["store"], review["capture_id"]
    app = App(store)
    all_rows, total, _ = app.find_images(cid, limit=5)
    assert len(all_rows) == 5 and total == len(store.images(cid)) > 5  # beyond the listed first ones
    frame = all_rows[0].frame_number
    rows, n, _ = app.find_images(cid, frame=frame)
    assert n == len(rows) > 1 and {r.frame_number for r in rows} == {frame}
    cam = rows[1].camera_name
    one, n1, _ = app.find_images(cid, frame=frame, camera=cam)
    assert n1 == 1 and one[0].camera_name == cam
    kp = np.full((1, 21, 2), 5.0, np.float32)
    store.add_labels([rows[0].id], kp, np.ones((1, 21), np.float32), np.ones((1, 21), bool), source="manual")
    again, _, labelled = app.find_images(cid, frame=frame)
    assert again[-1].id == rows[0].id and rows[0].id in labelled  # labelled ones come last
