"""Correcting a hand in Verify, in a real browser: pick a joint (J), click where it is in the enlarged view of two
views, Accept; the stored label is the corrected hand (source 'corrected'), checked against the ground truth."""
# ruff: noqa: F811 - pytest fixtures imported from tests/test_ui.py are parameters here

from __future__ import annotations

import sqlite3
import statistics
import time

import numpy as np

from app.loop.finish import build_labels
from app.ui.frames import zoom_affine
from app.ui.tiles import to_tile
from core.skeleton import FINGER_NAMES, FINGERS, KEYPOINT_NAMES
from tests.test_ui import (  # noqa: F401 - fixtures used by name
    browser,
    capture_dir,
    press_and_wait,
    review,
    server,
)
from tests.test_ui_verify import candidate, open_page, wait_until

INDEX = list(FINGERS[FINGER_NAMES.index("index")])
SHIFT_M = np.array([0.03, -0.02, 0.015])  # the wrong finger: 3.9 cm from the true one


def _break_finger(db, triangulation_id: int, points: np.ndarray) -> None:
    """Move the index finger of a stored triangulation (a hand the solver got wrong)."""
    wrong = points.copy()
    wrong[INDEX] += SHIFT_M / 0.01  # the synthetic capture's world unit is the centimetre
    con = sqlite3.connect(db)
    try:
        con.execute("UPDATE triangulation SET points = ? WHERE id = ?",
                    (wrong.astype("<f8").tobytes(), triangulation_id))
        con.commit()
    finally:
        con.close()


def _truth_2d(store, cid: int, frame_id: int) -> np.ndarray:
    """(V, 21, 2) true right-hand joints of a frame."""
    gt = store.get_gt_hands2d(cid)
    row = int(np.flatnonzero(gt["frame_ids"] == frame_id)[0])
    return gt["points"][row, :, 0].astype(np.float64)


def _pick_joint(page, k: int) -> None:
    """J / Shift+J until the enlarged view names joint k."""
    for _ in range(len(KEYPOINT_NAMES) + 1):
        now = page.evaluate("document.querySelector('#mvb-zoom')?.dataset.joint ?? ''")
        if now == str(k):
            return
        key = "Shift+J" if now and int(now) > k else "j"
        page.keyboard.press(key)
        page.wait_for_function(f"() => (document.querySelector('#mvb-zoom')?.dataset.joint ?? '') !== '{now}'",
                               timeout=10_000)
    raise AssertionError(f"could not pick joint {k}")


def _click_at(page, fr, v: int, xy: np.ndarray) -> float:
    """Click the enlarged view `v` at image pixel `xy`; seconds until the redrawn view is shown."""
    img = page.locator("#mvb-zoom img")
    page.wait_for_function("() => { const r = document.querySelector('#mvb-zoom img').getBoundingClientRect(); "
                           "return r.top >= 0 && r.bottom <= window.innerHeight; }", timeout=10_000)
    box = img.bounding_box()
    nat = page.evaluate("[document.querySelector('#mvb-zoom img').naturalWidth, "
                        "document.querySelector('#mvb-zoom img').naturalHeight]")
    z = to_tile(xy[None], zoom_affine(fr, v))[0]
    rev = page.evaluate("document.querySelector('#mvb-zoom').dataset.revision")
    t0 = time.perf_counter()
    page.mouse.click(box["x"] + (z[0] + 0.5) * box["width"] / nat[0], box["y"] + (z[1] + 0.5) * box["height"] / nat[1])
    page.wait_for_function(f"() => document.querySelector('#mvb-zoom')?.dataset.revision !== '{rev}'",
                           timeout=10_000)
    return time.perf_counter() - t0


def test_a_wrong_finger_corrected_in_two_views_becomes_a_label_on_the_truth(browser, server, review):
    store = review["store"]
    first = store.candidates(review["round_index"])[0]
    tri = store.get_triangulations(review["round_index"], ids=[first.triangulation_id])
    _break_finger(review["db"], first.triangulation_id, tri.tri.points3d[0])
    truth = _truth_2d(store, review["capture_id"], first.frame_id)
    ctx, page = open_page(browser, server.url)
    try:
        assert int(candidate(page)) == first.id
        ui = next(iter(server.clients.values()))
        fr = ui.verify.frame
        before = np.linalg.norm(fr.proj[:, INDEX] - truth[:, INDEX], axis=-1)
        assert np.nanmedian(before) > 10.0  # the finger is drawn clearly off
        # the two views where the hand is largest, both with a tile
        size = np.nanmax(truth, axis=1) - np.nanmin(truth, axis=1)
        ok = np.isfinite(fr.boxes[:, 0]) & np.isfinite(truth[:, INDEX]).all(axis=(1, 2))
        views = [int(v) for v in np.argsort(-np.where(ok, size.max(axis=1), -1))[:2]]
        redraws = []
        for v in views:
            page.locator(f"#mvb-grid .mvb-tile[data-view='{v}'] img").click()
            page.wait_for_function(f"() => document.querySelector('#mvb-zoom')?.dataset.view === '{v}'",
                                   timeout=10_000)
            for k in INDEX:
                _pick_joint(page, k)
                redraws.append(_click_at(page, fr, v, truth[v, k]))
        shown = ui.verify.frame
        assert shown.correction is not None and shown.correction.changed[INDEX].all()
        after = np.linalg.norm(shown.proj[:, INDEX] - truth[:, INDEX], axis=-1)
        assert np.nanmedian(after) < 1.5, after  # every view, not only the two clicked, now shows the true finger
        print(f"{len(redraws)} corrections: click → redrawn view {statistics.median(redraws):.2f} s median, "
              f"{max(redraws):.2f} s max; the finger's median error {np.nanmedian(before):.1f} px → "
              f"{np.nanmedian(after):.2f} px in every view")
        assert statistics.median(redraws) < 1.0, redraws  # click → redrawn enlarged view (about 0.5 s asked)
        page.wait_for_timeout(200)
        press_and_wait(page, "y")
        accepted = store.standing_verdicts(review["round_index"], decisions=["accept"])
        mine = [v for v in accepted if v.candidate_id == first.id]
        assert len(mine) == 1 and mine[0].corrected
        fix = store.corrections([mine[0].verdict_id])[mine[0].verdict_id]
        assert fix.triangulation_id == first.triangulation_id  # the solver's hand stays, as the lineage
        assert fix.hand.click_views[INDEX].tolist() == [2, 2, 2, 2]
        # the round's labels: the corrected hand, in every view, on the truth
        assert build_labels(store, 0) > 0
        labels = store.training_labels(rounds=[0], manual=False)
        rows = [i for i in range(len(labels.label_ids)) if labels.verdict_ids[i] == mine[0].verdict_id]
        assert rows and {labels.sources[i] for i in rows} == {"corrected"}
        grid = store.image_grid(review["capture_id"])
        frow = int(np.flatnonzero(grid.frame_ids == first.frame_id)[0])
        view_of = {int(i): v for v, i in enumerate(grid.image_ids[frow])}
        err = [np.linalg.norm(labels.keypoints[i][INDEX] - truth[view_of[int(labels.image_ids[i])], INDEX], axis=-1)
               for i in rows]
        err = np.concatenate(err)
        assert np.nanmedian(err) < 1.5 and len(rows) >= 3, (len(rows), err)
    finally:
        ctx.close()


def test_a_click_with_no_joint_picked_closes_the_view_and_changes_nothing(browser, server, review):
    ctx, page = open_page(browser, server.url)
    try:
        ui = next(iter(server.clients.values()))
        fr = ui.verify.frame
        v = int(np.flatnonzero(np.isfinite(fr.boxes[:, 0]))[0])
        page.locator(f"#mvb-grid .mvb-tile[data-view='{v}'] img").click()
        page.locator("#mvb-zoom img").wait_for(timeout=10_000)
        page.locator("#mvb-zoom img").click()
        page.wait_for_function("() => !document.querySelector('#mvb-zoom')", timeout=10_000)
        assert wait_until(lambda: ui.verify.zoom_view is None)
        assert ui.verify.frame.correction is None and ui.verify.clicks is None
    finally:
        ctx.close()
