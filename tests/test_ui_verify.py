"""Verify in a real browser: verdict integrity (stale verdicts refused, lease heartbeat), fingers pre-marked by the
checks, residual colours, the enlarged view, key → next frame over the whole queue; and the Dashboard's observed
rates beside the theory's FDR. Helpers and fixtures come from tests/test_ui.py."""
# ruff: noqa: F811 - pytest fixtures imported from tests/test_ui.py are parameters here

from __future__ import annotations

import json
import os
import signal
import sqlite3
import statistics
import subprocess
import sys
import time

import numpy as np

from app.ui.server import UIServer
from tests.test_ui import (  # noqa: F401 - fixtures used by name
    ROOT,
    browser,
    build_review_store,
    candidate,
    capture_dir,
    free_port,
    open_page,
    press_and_wait,
    review,
    server,
    verdicts,
)


def wait_until(fn, timeout: float = 10.0, step: float = 0.1):
    deadline = time.time() + timeout
    while time.time() < deadline:
        got = fn()
        if got:
            return got
        time.sleep(step)
    return fn()


def lease_of(store, cid: int):
    return store.get_candidate(cid).lease_reviewer, store.get_candidate(cid).lease_expires_at


def sql(db, statement: str, args: tuple = ()) -> None:
    con = sqlite3.connect(db)
    try:
        con.execute(statement, args)
        con.commit()
    finally:
        con.close()


# -- stale verdicts --------------------------------------------------------------------------------------------------
def test_same_reviewer_second_tab_verdict_is_refused_and_moves_on(browser, server, review):
    """Two tabs of one browser (one localStorage: one reviewer id) show the same frame; the first verdict stands,
    the second is refused with a notice and that tab moves on."""
    ctx, p1 = open_page(browser, server.url)
    try:
        _, p2 = open_page(browser, server.url, ctx)
        c = candidate(p1)
        assert candidate(p2) == c  # same reviewer: the store hands back the same claim
        press_and_wait(p1, "y")
        after, _ = press_and_wait(p2, "n")
        p2.get_by_text("your verdict was not stored").wait_for(timeout=10_000)
        assert "in another tab" in p2.get_by_text("your verdict was not stored").inner_text()
        assert after != c
        hist = review["store"].verdict_history(int(c))
        assert [v.decision for v in hist] == ["accept"]
        assert [r[2] for r in verdicts(review["db"])] == ["accept"]
    finally:
        ctx.close()


def test_verdict_on_a_frame_another_reviewer_decided_is_refused(browser, server, review):
    ctx, page = open_page(browser, server.url)
    try:
        c = int(candidate(page))
        review["store"].add_verdict(c, "reviewer-other", "reject", ignore_lease=True)  # e.g. a second server
        after, _ = press_and_wait(page, "y")
        note = page.get_by_text("your verdict was not stored")
        note.wait_for(timeout=10_000)
        assert "by reviewer-other" in note.inner_text()
        assert int(after) != c
        assert [(v.reviewer, v.decision) for v in review["store"].verdict_history(c)] == [("reviewer-other",
                                                                                           "reject")]
    finally:
        ctx.close()


# -- leases ----------------------------------------------------------------------------------------------------------
def test_lease_is_renewed_while_connected_and_expires_after_kill9(browser, review):
    """Process 1 (`mvboot serve --lease 2`) shows frame C in context A and keeps its claim alive; context B on
    process 2 (this one) gets another frame. After kill -9 of process 1 (no release, no heartbeat) the claim
    lapses and B's next frame is C."""
    db, store = review["db"], review["store"]
    port = free_port()
    proc = _spawn_with(db, port, ["--lease", "2"])
    srv2 = UIServer(store, "127.0.0.1", free_port(), lease_seconds=2.0, prefetch=0).start()
    ctx_a = browser.new_context(viewport={"width": 1400, "height": 900})
    ctx_b = browser.new_context(viewport={"width": 1400, "height": 900})
    try:
        _, pa = open_page(browser, f"http://127.0.0.1:{port}/", ctx_a)
        c = int(candidate(pa))
        who, first = lease_of(store, c)
        time.sleep(3.5)  # longer than the lease: only the heartbeat keeps it
        who2, later = lease_of(store, c)
        assert who2 == who and later > first
        _, pb = open_page(browser, srv2.url, ctx_b)
        assert int(candidate(pb)) != c  # still claimed by A
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(10)
        time.sleep(2.5)
        nxt, _ = press_and_wait(pb, "y")
        assert int(nxt) == c
    finally:
        ctx_a.close()
        ctx_b.close()
        srv2.stop()
        proc.kill()
        proc.wait(10)


def _spawn_with(db, port, extra: list[str]) -> subprocess.Popen:
    """`python -m app serve` on `db` in its own process, with extra flags; returns once it serves."""
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    proc = subprocess.Popen([sys.executable, "-m", "app", "serve", "--db", str(db), "--port", str(port), *extra],
                            cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    seen = []
    for line in proc.stdout:
        seen.append(line)
        if "mvboot UI at" in line and f":{port}/" in line:
            return proc
    proc.kill()
    raise RuntimeError("server did not start:\n" + "".join(seen[-30:]))


def test_a_lost_claim_is_reported_and_the_tab_moves_on(browser, review):
    srv = UIServer(review["store"], "127.0.0.1", free_port(), lease_seconds=2.0, prefetch=0).start()
    ctx, page = open_page(browser, srv.url)
    try:
        c = int(candidate(page))
        sql(review["db"], "UPDATE candidate SET lease_reviewer = 'reviewer-thief' WHERE id = ?", (c,))
        page.wait_for_function("c => document.querySelector('#mvb-grid').dataset.candidate !== c", arg=str(c),
                               timeout=10_000)
        page.get_by_text("is now claimed by reviewer-thief").wait_for(timeout=10_000)
        assert review["store"].get_candidate(c).lease_reviewer == "reviewer-thief"
    finally:
        ctx.close()
        srv.stop()


def test_default_lease_follows_the_store():
    import argparse

    from app.commands import serve
    from app.ui.state import App
    from db.store import LEASE_SECONDS

    ap = argparse.ArgumentParser()
    serve.register(ap.add_subparsers())
    assert ap.parse_args(["serve"]).lease == LEASE_SECONDS
    assert App.__init__.__kwdefaults__["lease_seconds"] == LEASE_SECONDS


# -- pre-marked fingers ----------------------------------------------------------------------------------------------
def _flag_fingers(db, triangulation_id: int, flagged: dict[str, str]) -> None:
    con = sqlite3.connect(db)
    try:
        raw = con.execute("SELECT filters FROM triangulation WHERE id = ?", (triangulation_id,)).fetchone()[0]
        filters = json.loads(raw) if raw else {}
        filters["fingers"] = {"ok": False, "value": len(flagged), "reason": "fingers flagged", "flagged": flagged}
        con.execute("UPDATE triangulation SET filters = ? WHERE id = ?", (json.dumps(filters), triangulation_id))
        con.commit()
    finally:
        con.close()


def test_fingers_flagged_by_the_checks_are_pre_ticked_and_stored_on_accept(browser, server, review):
    store = review["store"]
    first = store.candidates(review["round_index"])[0]
    payload = '<img src=x onerror="window.__mvb_xss=1">'
    _flag_fingers(review["db"], first.triangulation_id, {"index": f"bent backwards {payload}",
                                                         "ring": "too long"})
    ctx, page = open_page(browser, server.url)
    try:
        assert int(candidate(page)) == first.id
        ui = next(iter(server.clients.values()))
        assert [cb.value for cb in ui.verify.fingers] == [False, True, False, True, False]
        box = page.locator("#mvb-premarked")
        box.wait_for(timeout=10_000)
        assert "bent backwards" in box.inner_text() and "too long" in box.inner_text()
        assert page.get_by_text("2 index ⚑ pre-marked").count() == 1
        assert page.evaluate("window.__mvb_xss") is None
        page.keyboard.press("4")  # the reviewer keeps the ring finger
        assert wait_until(lambda: not ui.verify.fingers[3].value)
        nxt, _ = press_and_wait(page, "y")
        row = verdicts(review["db"])[-1]
        assert row[0] == first.id and row[2] == "accept"
        assert set(json.loads(row[3])) == {"index"}
        # the next frame has no flags: its boxes start clear and unmarked
        assert wait_until(lambda: not any(cb.value for cb in ui.verify.fingers))
        assert page.get_by_text("⚑ pre-marked").count() == 0
    finally:
        ctx.close()


# -- residual colours, enlarged view ---------------------------------------------------------------------------------
def test_view_residuals_are_coloured_against_sigma(tmp_path, capture_dir):
    import re

    from app.ui.frames import residual_class
    from app.ui.state import App

    assert residual_class(np.array([1.0, 4.0, 6.0, 8.0, 9.0, np.nan]), 4.0) == ["ok", "ok", "warn", "warn", "bad",
                                                                                 "none"]
    info = build_review_store(tmp_path / "off.db", capture_dir, offset_view=3, offset_px=40.0)
    try:
        app = App(info["store"], prefetch=0)
        cand = info["store"].candidates(info["round_index"])[0]
        fr = app.frame(cand)
        got = dict(re.findall(r'data-view="(\d+)" data-inlier="\d" data-residual="(\w+)"',
                              app.renderer.render(fr).html))
        assert len(got) == fr.views
        want = residual_class(fr.view_residual, fr.sigma)
        assert [got[str(v)] for v in range(fr.views)] == want
        assert got["3"] == "bad" and sum(c == "ok" for c in want) >= fr.views // 2
    finally:
        info["store"].close()


def test_click_or_v_enlarges_a_view_at_full_resolution(browser, server, review):
    ctx, page = open_page(browser, server.url)
    try:
        candidate(page)
        ui = next(iter(server.clients.values()))
        fr = ui.verify.frame
        # the grid shows the views worst residual first, and V steps through them in that order
        tiles = [int(t.get_attribute("data-view")) for t in page.locator("#mvb-grid .mvb-tile").all()
                 if t.locator("img").count()]
        res = fr.view_residual[tiles]
        assert list(np.nan_to_num(res, nan=-1)) == sorted(np.nan_to_num(res, nan=-1), reverse=True)
        page.locator(f"#mvb-grid .mvb-tile[data-view='{tiles[1]}'] img").click()
        zoom = page.locator("#mvb-zoom")
        zoom.wait_for(timeout=10_000)
        assert zoom.get_attribute("data-view") == str(tiles[1])
        width = page.evaluate("document.querySelector('#mvb-zoom img').naturalWidth")
        assert width >= 480 and width > 3 * ui.app.renderer.tile
        page.keyboard.press("v")
        page.wait_for_function(f"() => document.querySelector('#mvb-zoom')?.dataset.view === '{tiles[2]}'",
                               timeout=10_000)
        zoom.click()  # a click on the enlarged view closes it
        page.wait_for_function("() => !document.querySelector('#mvb-zoom')", timeout=10_000)
        assert ui.verify.zoom_view is None
    finally:
        ctx.close()


def test_a_verify_frame_holds_its_candidate_and_its_row_of_the_store_record(review):
    """The frame Verify shows is the claimed CandidateInfo and that candidate's row of the store's triangulation
    record (what get_triangulations returns), drawn where that row's points project; a candidate whose
    triangulation is gone is named in one clear error."""
    import dataclasses

    import pytest

    from app.ui.state import App

    store, rid = review["store"], review["round_index"]
    app = App(store, prefetch=0)
    cand = store.candidates(rid)[1]
    fr = app.frame(cand)
    assert fr.candidate is cand
    rec = store.get_triangulations(rid)
    want = rec.rows(rec.ids == cand.triangulation_id)
    np.testing.assert_array_equal(fr.triangulation.ids, [cand.triangulation_id])
    np.testing.assert_array_equal(fr.triangulation.frame_ids, [cand.frame_id])
    for name in ("points3d", "inliers", "reproj_error", "n_inliers", "residuals"):
        np.testing.assert_array_equal(getattr(fr.triangulation.tri, name), getattr(want.tri, name), err_msg=name)
    assert fr.filters == want.filters[0] and fr.triangulation.scores[0] == want.scores[0]
    np.testing.assert_array_equal(fr.proj, app.capture(cand.capture_id).rig.project(want.tri.points3d[0]))
    np.testing.assert_array_equal(fr.inlier_views, want.tri.inliers[0].any(axis=1))
    gone = dataclasses.replace(cand, triangulation_id=int(rec.ids.max()) + 1000)
    with pytest.raises(LookupError, match=f"candidate {cand.id}: its triangulation"):
        app.frame(gone)


def test_enlarged_view_has_thicker_lines_than_a_tile(review):
    import cv2

    from app.ui.frames import TILE, ZOOM_MIN, FrameRenderer, draw_skeleton
    from app.ui.state import App

    app = App(review["store"], prefetch=0)
    fr = app.frame(review["store"].candidates(review["round_index"])[0])
    v = int(np.flatnonzero(np.isfinite(fr.boxes[:, 0]))[0])
    jpeg = FrameRenderer().render_zoom(fr, v)
    im = cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_COLOR)
    assert im.shape[0] == im.shape[1] >= ZOOM_MIN
    pts = np.array([[10.0, 10.0], [90.0, 90.0]] + [[np.nan, np.nan]] * 19)
    thin = draw_skeleton(np.zeros((TILE, TILE, 3), np.uint8), pts)
    thick = draw_skeleton(np.zeros((TILE, TILE, 3), np.uint8), pts, thickness=3, radius=4, outline=True)
    assert (thick.any(-1)).sum() > 2 * (thin.any(-1)).sum()


# -- speed -----------------------------------------------------------------------------------------------------------
def test_key_to_next_frame_over_the_whole_queue(browser, server, review):
    ctx, page = open_page(browser, server.url)
    try:
        page.wait_for_timeout(1000)  # the first frame on screen, as a person would see it before judging
        lat = []
        while candidate(page) != "none":
            last = candidate(page)
            nxt, dt = press_and_wait(page, "y")
            lat.append(dt)
            if nxt == last:
                break
        assert len(lat) == len(review["candidates"])
        print(f"key -> next frame over the whole queue ({len(lat)} frames): median {statistics.median(lat):.3f} s, "
              f"max {max(lat):.3f} s; per press: {', '.join(f'{x:.2f}' for x in lat)}")
        assert statistics.median(lat) <= 0.5
        assert max(lat) <= 1.0
        # the queue is done: no verdict buttons or finger boxes to press, Undo still there to take one back
        for name in ("Accept (Y)", "Reject (N)", "Skip (K)"):
            page.get_by_role("button", name=name).wait_for(state="hidden", timeout=10_000)
        assert page.get_by_text("Reject fingers (1–5)").count() == 0 or not page.get_by_text(
            "Reject fingers (1–5)").is_visible()
        assert page.get_by_role("button", name="Undo (U)").is_visible()
        page.get_by_role("button", name="Undo (U)").click()  # a frame again: the verdict controls come back
        page.get_by_role("button", name="Accept (Y)").wait_for(state="visible", timeout=10_000)
        assert candidate(page) != "none"
    finally:
        ctx.close()


# -- dashboard -------------------------------------------------------------------------------------------------------
def test_dashboard_shows_observed_rates_beside_the_predicted_fdr(review):
    from app.ui.dashboard import dashboard_html, observed_rates
    from app.ui.state import App

    store = review["store"]
    ids = [c.id for c in store.candidates(review["round_index"])]
    store.add_verdict(ids[0], "r", "accept")
    store.add_verdict(ids[1], "r", "accept", rejected_fingers={"thumb": "along the forearm"})
    store.add_verdict(ids[2], "r", "accept")
    store.add_verdict(ids[3], "r", "reject")
    store.add_verdict(ids[4], "r", "skip")
    obs = observed_rates(store, review["round_index"])
    assert obs == {"judged": 4, "rejected": 1, "frames_wrong": 2, "fingers_rejected": 6, "fingers_judged": 20}
    html = dashboard_html(App(store))
    block = html.split("id='mvb-observed-fdr'", 1)[1].split("</table>", 1)[0]
    assert "1 of 4 (25%)" in block and "2 of 4 (50%)" in block and "6 of 20 (30%)" in block
    assert "observed" in block.lower() and "predicted" in block.lower() and "Section 5" in block


def test_a_frame_being_prefetched_is_not_drawn_twice(review):
    """The keypress waits for the prefetch's grid instead of drawing the same frame again beside it."""
    import threading

    from app.ui.frames import FrameRenderer
    from app.ui.state import App

    app = App(review["store"], prefetch=0)
    fr = app.frame(review["store"].candidates(review["round_index"])[0])
    r = FrameRenderer()
    calls = []
    real = r._render

    def slow(*a, **kw):
        calls.append(1)
        time.sleep(0.3)
        return real(*a, **kw)

    r._render = slow
    r.prefetch([fr])
    time.sleep(0.05)
    got = []
    threads = [threading.Thread(target=lambda: got.append(r.render(fr))) for _ in range(2)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(10)
    assert len(calls) == 1 and len(got) == 2 and got[0].html == got[1].html


def test_the_3d_hand_shows_beside_the_control_panel_not_under_it(browser, server, review):
    from tests.test_ui import _screen_xy

    ctx, page = open_page(browser, server.url)
    try:
        ui = next(iter(server.clients.values()))
        fr = ui.verify.frame
        cam = ui.client.camera
        pts = fr.points3d[np.isfinite(fr.points3d).all(axis=1)]
        panel = page.get_by_role("button", name="Accept (Y)").bounding_box()
        panel_left = panel["x"] - 16  # the panel's padding left of its buttons

        def on_screen():
            box = page.evaluate("() => { const c = [...document.querySelectorAll('canvas')].sort((a, b) => "
                                "b.width * b.height - a.width * a.height)[0].getBoundingClientRect(); "
                                "return {x: c.x, y: c.y, width: c.width, height: c.height}; }")
            return box, np.array([_screen_xy(cam, X, box) for X in pts])

        assert wait_until(lambda: ui.verify._camera_set, timeout=10)
        page.wait_for_timeout(1000)  # the browser applies the camera the server set and reports it back
        box, xy = on_screen()
        assert (xy[:, 0] > box["x"]).all() and (xy[:, 0] < panel_left).all(), (xy[:, 0].min(), xy[:, 0].max(),
                                                                                  box, panel_left)
        free_mid = (box["x"] + panel_left) / 2
        assert abs(xy[:, 0].mean() - free_mid) < 0.15 * (panel_left - box["x"])  # centred in the free canvas
    finally:
        ctx.close()
