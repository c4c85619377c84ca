"""Annotate in a real browser (headless chromium, playwright): rapid clicks stored in order at the clicked pixels,
joints marked not visible, the reference hand, and the image's on-screen box (one size, never under the panel).

Fixtures (the tiny synthetic capture, a store per test, the browser) come from tests/test_ui.py.
"""
# ruff: noqa: F811 - pytest fixtures imported from tests/test_ui.py are parameters here

from __future__ import annotations

import base64
import time

import cv2
import numpy as np
import pytest

from app.ui.annotate.geometry import pixel_to_world
from app.ui.server import UIServer
from core.skeleton import KEYPOINT_NAMES, NUM_KEYPOINTS
from tests.test_ui import _screen_xy, browser, capture_dir, free_port, open_page, review  # noqa: F401

VIEWPORT = {"width": 1200, "height": 800}  # a laptop-sized window: a centred image would reach under the panel
EXTRA_SIZES = ((480, 360), (640, 360), (200, 300))  # other resolutions and aspects, in a second capture


@pytest.fixture
def extra_images(review, tmp_path):
    """A second capture ('singles') with one image per size in EXTRA_SIZES: {(W, H): image id}."""
    store = review["store"]
    cap = store.add_capture("singles", tmp_path / "singles", kind="images")
    (tmp_path / "singles").mkdir()
    paths, rng = [], np.random.default_rng(1)
    for w, h in EXTRA_SIZES:
        im = rng.integers(60, 255, (h, w, 3), dtype=np.uint8)
        cv2.rectangle(im, (w // 4, h // 4), (3 * w // 4, 3 * h // 4), (255, 255, 255), -1)
        name = f"im_{w}x{h}.png"
        cv2.imwrite(str(tmp_path / "singles" / name), im)
        paths.append(name)
    ids = store.add_images(cap.id, paths, widths=[s[0] for s in EXTRA_SIZES], heights=[s[1] for s in EXTRA_SIZES],
                           statuses=["ok"] * len(paths))
    return dict(zip(EXTRA_SIZES, ids, strict=True))


@pytest.fixture
def server(review, extra_images):
    ui = UIServer(review["store"], "127.0.0.1", free_port(), prefetch=0).start()
    yield ui
    ui.stop()


def open_annotate(browser, server):  # noqa: F811
    ctx = browser.new_context(viewport=VIEWPORT)
    _, page = open_page(browser, server.url, ctx)
    page.get_by_role("button", name="Annotate").click()
    page.get_by_text("0 placed").wait_for(timeout=15_000)
    ui = next(iter(server.clients.values()))
    settle(page, ui)
    return ctx, page, ui


MAIN_CANVAS = "[...document.querySelectorAll('canvas')].sort((a, b) => b.width * b.height - a.width * a.height)[0]"


def canvas_box(page) -> dict:
    """The 3D canvas's box (viser also has an empty overlay canvas)."""
    return page.evaluate(f"() => {{ const r = ({MAIN_CANVAS}).getBoundingClientRect();"
                         " return {x: r.x, y: r.y, width: r.width, height: r.height}; }")


def settle(page, ui, timeout_s: float = 20.0) -> None:
    """Wait until the browser has applied the server's framing: the canvas box and the camera it reports stay put,
    and the reported camera has the canvas's shape (the panel docks after the mode switch)."""
    cam = ui.client.camera
    deadline, stable, last = time.time() + timeout_s, 0, None
    while time.time() < deadline:
        box = canvas_box(page)
        aspect = cam.image_width / cam.image_height if cam.image_height else 0.0
        now = (box, tuple(np.round(cam.position, 3)), tuple(np.round(cam.wxyz, 4)))
        ok = abs(aspect / (box["width"] / box["height"]) - 1) < 0.02 and now == last
        stable = stable + 1 if ok else 0
        if stable >= 3:
            return
        last = now
        page.wait_for_timeout(250)
    raise AssertionError("the browser never settled on the server's framing of the image")


def load(page, ui, image_id: int) -> None:
    ann = ui.annotate
    ann.load(image_id)
    page.get_by_text(f"Image #{image_id}: 0 placed").wait_for(timeout=10_000)
    settle(page, ui)


def on_canvas(page, xy) -> bool:
    return page.evaluate("([x, y]) => document.elementFromPoint(x, y)?.tagName === 'CANVAS'", list(xy))


def targets_on_image(page, ui, n: int, seed: int = 0, margin: float = 4.0):
    """n random image pixels whose screen points lie on the bare canvas: [(pixel (2,), screen (x, y))]."""
    ann = ui.annotate
    H, W = ann.image.shape[:2]
    cam = ui.client.camera
    box = canvas_box(page)
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(50 * n):
        px = np.array([rng.uniform(margin, W - 1 - margin), rng.uniform(margin, H - 1 - margin)])
        sxy = _screen_xy(cam, pixel_to_world(px[0], px[1], ann.render_wh, (W, H)), box)
        if on_canvas(page, sxy):
            out.append((px, sxy))
        if len(out) == n:
            return out
    raise AssertionError(f"only {len(out)} of {n} image points are on the bare canvas")


def human_click(page, xy, press_s: float = 0.06) -> None:
    """A mouse click as a person makes it: move, press, hold a little, release."""
    page.mouse.move(*xy)
    page.mouse.down()
    page.wait_for_timeout(int(press_s * 1000))
    page.mouse.up()


def click_at_rate(page, points, interval_s: float) -> np.ndarray:
    """Click the screen points one every `interval_s` (or as fast as the browser takes them, if slower), never
    waiting for the server; returns the intervals between the clicks' starts."""
    starts = []
    for xy in points:
        due = starts[-1] + interval_s if starts else time.perf_counter()
        while time.perf_counter() < due:
            time.sleep(0.002)
        starts.append(time.perf_counter())
        human_click(page, xy)
    return np.diff(starts)


def wait_status(page, text: str, timeout_s: float = 15.0) -> None:
    page.get_by_text(text).first.wait_for(timeout=timeout_s * 1000)


def next_joint_in_status(ui) -> str | None:
    md = ui.annotate.status.content
    return md.split("next: **", 1)[1].split("**", 1)[0] if "next: **" in md else None


# -- clicks ----------------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("interval_s", [0.2, 0.1])
def test_rapid_clicks_are_stored_in_order_at_the_clicked_pixels(browser, server, review, interval_s):  # noqa: F811
    ctx, page, ui = open_annotate(browser, server)
    try:
        ann = ui.annotate
        image_id = ann.image_id
        targets = targets_on_image(page, ui, NUM_KEYPOINTS)
        gaps = click_at_rate(page, [t[1] for t in targets], interval_s)
        wait_status(page, f"{NUM_KEYPOINTS} placed")
        page.get_by_role("button", name="Save label").click()
        wait_status(page, "Saved label")
        labels = review["store"].labels_for_image(image_id)
        assert len(labels) == 1
        got = np.asarray(labels[0].keypoints, float)
        want = np.array([t[0] for t in targets])
        err = np.linalg.norm(got - want, axis=1)
        print(f"{NUM_KEYPOINTS} clicks asked every {interval_s * 1000:.0f} ms, taken by the browser every "
              f"{np.median(gaps) * 1000:.0f} ms (median; min {gaps.min() * 1000:.0f}, max {gaps.max() * 1000:.0f}): "
              f"joint error median {np.median(err):.2f} px, max {err.max():.2f} px")
        assert err.max() <= 1.0, f"joints off their clicks: {np.round(err, 1).tolist()}"
        assert labels[0].weight.min() == 1 and labels[0].visible.all()
    finally:
        ctx.close()


# -- not visible, the status and the reference hand ------------------------------------------------------------------
def hand_ref(page) -> dict:
    return page.evaluate("""() => { const r = document.querySelector('#mvb-hand-ref');
        return r && {hand: r.dataset.hand, next: r.dataset.next, text: r.innerText,
                     states: Object.fromEntries([...r.querySelectorAll('[data-joint]')].map(
                         c => [c.dataset.joint, c.dataset.state]))}; }""")


def wait_ref(page, next_joint: str, timeout_s: float = 15.0) -> dict:
    page.wait_for_function("n => document.querySelector('#mvb-hand-ref')?.dataset.next === n", arg=next_joint,
                           timeout=timeout_s * 1000)
    return hand_ref(page)


def test_not_visible_joints_status_and_reference_hand_follow_the_pointer(browser, server, review):  # noqa: F811
    """Each step: the status and the reference hand name the joint the next click sets, and that click sets it;
    X (key) and the button mark the current joint not visible; Save refuses unset joints and stores the
    not-visible ones without a position at weight 0."""
    ctx, page, ui = open_annotate(browser, server)
    try:
        ann = ui.annotate
        image_id = ann.image_id
        targets = targets_on_image(page, ui, NUM_KEYPOINTS, seed=3)
        assert hand_ref(page)["hand"] == "right" and "RIGHT hand" in hand_ref(page)["text"]
        not_visible = {1: "key", 8: "button"}
        placed = absent = 0
        for k in range(NUM_KEYPOINTS):
            name = KEYPOINT_NAMES[k]
            ref = wait_ref(page, name)  # the pointer is on joint k: the hand rings it, the status names it
            assert next_joint_in_status(ui) == name and ann.joint_dd.value == name
            assert all(ref["states"][KEYPOINT_NAMES[j]] != "unset" for j in range(k))
            how = not_visible.get(k)
            if how == "key":
                page.keyboard.press("x")
            elif how == "button":
                page.get_by_role("button", name="Not visible, no position (X)").click()
            else:
                human_click(page, targets[k][1])
            placed, absent = placed + (how is None), absent + (how is not None)
            wait_status(page, f"{placed} placed, {absent} absent")
            if k == 4:  # a label with unset joints is refused
                page.get_by_role("button", name="Save label").click()
                wait_status(page, f"Not saved: {NUM_KEYPOINTS - 5} joint(s) not set (next: {KEYPOINT_NAMES[5]}")
                assert not review["store"].labels_for_image(image_id)
        ref = hand_ref(page)
        assert ref["states"][KEYPOINT_NAMES[1]] == ref["states"][KEYPOINT_NAMES[8]] == "absent"
        assert "all set" in ref["text"] and "all joints set" in ann.status.content
        ann.hand_dd.value = "left"
        page.wait_for_function("() => document.querySelector('#mvb-hand-ref')?.dataset.hand === 'left'",
                               timeout=10_000)
        assert "LEFT hand" in hand_ref(page)["text"]
        page.get_by_role("button", name="Save label").click()
        wait_status(page, "Saved label")
        (label,) = review["store"].labels_for_image(image_id)
        kp, w, vis = np.asarray(label.keypoints, float), np.asarray(label.weight), np.asarray(label.visible)
        hidden = [1, 8]
        assert np.isnan(kp[hidden]).all() and (w[hidden] == 0).all() and not vis[hidden].any()
        rest = [k for k in range(NUM_KEYPOINTS) if k not in hidden]
        err = np.linalg.norm(kp[rest] - np.array([targets[k][0] for k in rest]), axis=1)
        assert err.max() <= 1.0 and (w[rest] == 1).all() and vis[rest].all()
        assert label.hand == 1  # left
        ann.next_image()  # a new image: the pointer and the reference hand are back at the wrist
        ref = wait_ref(page, KEYPOINT_NAMES[0])
        assert all(v == "unset" for v in ref["states"].values())
    finally:
        ctx.close()


# -- where the image sits --------------------------------------------------------------------------------------------
def image_box(page) -> dict:
    """The image's box on the page, from the canvas's own pixels (no overlay counted): where they differ from the
    empty background (read at the canvas corners)."""
    url = page.evaluate(f"() => ({MAIN_CANVAS}).toDataURL('image/png')")
    png = cv2.imdecode(np.frombuffer(base64.b64decode(url.split(",", 1)[1]), np.uint8), cv2.IMREAD_COLOR)
    bg = np.median(np.concatenate([png[:4, :4].reshape(-1, 3), png[-4:, :4].reshape(-1, 3)]), axis=0)
    ys, xs = np.nonzero(np.abs(png.astype(float) - bg).max(axis=2) > 40)
    box = canvas_box(page)
    sx, sy = box["width"] / png.shape[1], box["height"] / png.shape[0]  # drawing buffer → CSS pixels
    return {"x": box["x"] + xs.min() * sx, "y": box["y"] + ys.min() * sy, "width": (xs.max() + 1 - xs.min()) * sx,
            "height": (ys.max() + 1 - ys.min()) * sy}


def settled_image_box(page, timeout_s: float = 10.0) -> dict:
    """`image_box` once two readings 0.2 s apart agree within a pixel (a reading taken while the browser still
    draws the new texture can catch its edge mid-frame)."""
    deadline, last = time.time() + timeout_s, None
    while True:
        box = image_box(page)
        if last is not None and all(abs(box[k] - last[k]) <= 1 for k in box) or time.time() > deadline:
            return box
        last = box
        time.sleep(0.2)


def panel_box(page) -> dict:
    """The control panel's box: the outermost panel (Mantine Paper) around the Save button."""
    return page.evaluate("""() => {
        let e = [...document.querySelectorAll('button')].find(b => b.textContent.includes('Save label')), out = null;
        for (; e; e = e.parentElement) if (e.classList.contains('mantine-Paper-root')) out = e;
        const r = out.getBoundingClientRect(); return {x: r.x, y: r.y, width: r.width, height: r.height}; }""")


def overlap(a: dict, b: dict) -> bool:
    return (a["x"] < b["x"] + b["width"] and b["x"] < a["x"] + a["width"] and a["y"] < b["y"] + b["height"]
            and b["y"] < a["y"] + a["height"])


def test_image_keeps_one_size_and_never_sits_under_the_panel(browser, server, extra_images):  # noqa: F811
    ctx, page, ui = open_annotate(browser, server)
    try:
        ann = ui.annotate
        boxes, first = {}, ann.image_id
        for size, image_id in [((240, 180), ann.image_id), *extra_images.items()]:
            if image_id != ann.image_id:
                load(page, ui, image_id)
            assert ann.image.shape[1::-1] == size
            box, panel = settled_image_box(page), panel_box(page)
            canvas = canvas_box(page)
            print(f"{size[0]}x{size[1]}: image on screen {box['width']:.0f}x{box['height']:.0f} at "
                  f"({box['x']:.0f}, {box['y']:.0f}); panel x {panel['x']:.0f}..{panel['x'] + panel['width']:.0f}")
            assert not overlap(box, panel), f"{size}: the image {box} lies under the panel {panel}"
            assert box["x"] >= canvas["x"] and box["x"] + box["width"] <= canvas["x"] + canvas["width"] + 1
            fill = max(box["width"] / canvas["width"], box["height"] / canvas["height"])
            assert abs(fill - 0.92) < 0.02, f"{size}: fills {fill:.3f} of the canvas along its binding side"
            boxes[size] = box
        singles = next(o for o in ann.capture_dd.options if o.endswith(": singles"))
        ann.capture_dd.value = singles  # the images are found by capture too
        wait_status(page, f"{len(extra_images)} image(s) match")
        assert sorted(ann._options.values()) == sorted(extra_images.values())
        # One aspect, two resolutions: one on-screen box. Both measured again back to back: the first reading comes
        # right after the page opened, and the browser's framing can still move by a few pixels after it.
        for size, image_id in (((240, 180), first), ((480, 360), extra_images[(480, 360)])):
            load(page, ui, image_id)
            boxes[size] = settled_image_box(page)
        same = [boxes[(240, 180)], boxes[(480, 360)]]
        assert all(abs(same[0][k] - same[1][k]) <= 2 for k in ("x", "y", "width", "height")), same
        canvas = canvas_box(page)
        assert canvas["x"] + canvas["width"] <= panel_box(page)["x"] + 1  # Annotate: the panel is docked
        ui.set_mode("Verify")  # leaving Annotate floats the control panel again, over the canvas as before
        page.wait_for_function(f"() => {{ const r = ({MAIN_CANVAS}).getBoundingClientRect();"
                               f" return r.right >= {VIEWPORT['width']} - 1; }}", timeout=10_000)
    finally:
        ctx.close()


# -- no browser ------------------------------------------------------------------------------------------------------
def test_ordered_worker_runs_calls_in_submission_order():
    from app.ui.ordered_worker import OrderedWorker

    done, batches = [], []
    worker = OrderedWorker(after_batch=lambda: batches.append(len(done)))

    def work(i):
        time.sleep(0.001 * (i % 3))  # uneven work: a pool of threads would finish these out of order
        done.append(i)
        return i

    futures = [worker.submit(work, i) for i in range(200)]
    assert [f.result(10) for f in futures] == list(range(200))
    assert done == list(range(200)) and batches and batches[-1] == 200
    assert len(batches) < 200  # a burst is followed by one update, not one per call


def test_reference_hand_names_the_next_joint_and_the_hand():
    from app.ui.reference_hand import ABSENT, PLACED, reference_hand_svg

    state = np.zeros(NUM_KEYPOINTS, np.int8)
    state[:3], state[3] = PLACED, ABSENT
    right = reference_hand_svg("right", state, 4)
    left = reference_hand_svg("left", state, 4)
    assert "data-hand='right'" in right and "RIGHT hand" in right and f"data-next='{KEYPOINT_NAMES[4]}'" in right
    assert "data-hand='left'" in left and "LEFT hand" in left
    assert right.count("data-state='placed'") == 3 and right.count("data-state='absent'") == 1
    wrist = "data-joint='wrist' data-state='placed' cx='"
    x_right = int(right.split(wrist)[1].split("'")[0])
    thumb = f"data-joint='{KEYPOINT_NAMES[4]}' data-state='unset' cx='"
    tx_right, tx_left = (int(h.split(thumb)[1].split("'")[0]) for h in (right, left))
    assert tx_right > x_right and tx_left < 120 - x_right + 1  # the thumb on the other side for a left hand
    assert "all set: Save" in reference_hand_svg("right", np.full(NUM_KEYPOINTS, PLACED, np.int8), None)


def test_next_unlabelled_image_says_so_when_none_is_left(browser, server, extra_images):  # noqa: F811
    ctx, page, ui = open_annotate(browser, server)
    try:
        ann = ui.annotate
        store = ui.app.store
        ids = list(extra_images.values())
        kp = np.random.default_rng(0).uniform(10, 50, (len(ids), 21, 2))
        store.add_labels(ids, kp, np.ones((len(ids), 21)), np.ones((len(ids), 21), bool), source="manual",
                         created_by="test")
        singles = next(o for o in ann.capture_dd.options if o.endswith(": singles"))
        ann.capture_dd.value = singles
        wait_status(page, f"{len(ids)} image(s) match")
        before = ann.image_id
        page.get_by_role("button", name="Next unlabelled image").click()
        page.get_by_text("none is left to label").wait_for(timeout=10_000)
        assert ann.image_id == before and before not in ids  # stayed on the image it had, not a labelled one
    finally:
        ctx.close()


@pytest.fixture
def t0_singles(review, tmp_path):
    """T0 singles (import_singles: kind 'singles') with a left-hand image whose label is taken away (unlabelled)."""
    import json

    from core.synth.capture import write_singles
    from db.singles import import_singles

    folder = write_singles(tmp_path / "t0", count=4, seed=3, size=128)
    doc = json.loads((folder / "labels.json").read_text())
    doc["items"][1]["hand"] = "left"
    (folder / "labels.json").write_text(json.dumps(doc))
    store = review["store"]
    import_singles(store, folder)
    cap = next(c for c in store.captures() if c.kind == "singles")
    images = store.images(capture_id=cap.id)
    left = next(r for r in images if r.extra.get("hand") == "left")
    store.supersede_labels([lb.id for lb in store.labels_for_image(left.id)], "test: to be labelled again")
    return {"capture": cap, "left": left.id}


def test_annotate_opens_on_t0_and_takes_a_left_hand_singles_hand_and_save_replaces(browser, server,
                                                                                  t0_singles):  # noqa: F811
    """Annotate opens on T0's singles (not the multiview capture), on the unlabelled left-hand image with the Hand
    list on 'left'; saving again with the other hand replaces the label (one standing label per single)."""
    ctx, page, ui = open_annotate(browser, server)
    try:
        ann = ui.annotate
        store = ui.app.store
        assert ann.capture_dd.value == f"{t0_singles['capture'].id}: {t0_singles['capture'].name}"
        assert ann.image_id == t0_singles["left"] and ann.hand_dd.value == "left"
        page.wait_for_function("() => document.querySelector('#mvb-hand-ref')?.dataset.hand === 'left'",
                               timeout=10_000)
        for k in range(NUM_KEYPOINTS):
            ann.place(20.0 + 3 * k, 30.0 + 2 * k)
        first = ann.save()
        standing = [lb for lb in store.labels_for_image(ann.image_id) if lb.source == "manual"]
        assert [lb.id for lb in standing] == [first] and standing[0].hand == 1
        ann.hand_dd.value = "right"
        page.wait_for_function("() => document.querySelector('#mvb-hand-ref')?.dataset.hand === 'right'",
                               timeout=10_000)
        second = ann.save()
        standing = [lb for lb in store.labels_for_image(ann.image_id) if lb.source == "manual"]
        assert [lb.id for lb in standing] == [second] and standing[0].hand == 0
    finally:
        ctx.close()


def _screen_targets(page, ui, pixels: np.ndarray) -> list:
    """Screen points of image pixels (21, 2) of the shown image (None where off the bare canvas)."""
    ann = ui.annotate
    H, W = ann.image.shape[:2]
    box = canvas_box(page)
    out = []
    for px in pixels:
        sxy = _screen_xy(ui.client.camera, pixel_to_world(px[0], px[1], ann.render_wh, (W, H)), box)
        out.append(sxy if on_canvas(page, sxy) else None)
    return out


def test_a_frame_labelled_in_two_views_gives_labels_in_every_view(browser, server, review):  # noqa: F811
    """Label every view of the frame: 21 clicks at the truth in one view, V to another, 21 there; every other view
    gets its labels from the triangulated joints. Clicks and seconds per labelled view, against the 21 clicks of a
    single image (the first view's own time)."""
    store = review["store"]
    cid = review["capture_id"]
    gt = store.get_gt_hands2d(cid)
    grid = store.image_grid(cid)
    f = 3
    inside = gt["in_image"][f, :, 0].all(axis=-1) & (grid.image_ids[f] >= 0)
    a, b = (int(v) for v in np.flatnonzero(inside)[:2])
    ctx, page, ui = open_annotate(browser, server)
    try:
        ann = ui.annotate
        ann.all_views.value = True
        load(page, ui, int(grid.image_ids[f, a]))
        wait_status(page, "joints in 3D")
        t0 = time.perf_counter()
        seconds = []
        for v in (a, b):
            if v != a:
                while ann.frame_ctx.view != v:  # V: the frame's next view, its clicks kept
                    shown = ann.image_id
                    page.keyboard.press("v")
                    deadline = time.time() + 10
                    while ann.image_id == shown and time.time() < deadline:
                        time.sleep(0.05)
                settle(page, ui)
            ts = time.perf_counter()
            targets = _screen_targets(page, ui, gt["points"][f, v, 0].astype(float))
            assert all(t is not None for t in targets), "a joint lies off the bare canvas"
            click_at_rate(page, targets, 0.15)
            wait_status(page, f"here {NUM_KEYPOINTS} clicked")
            seconds.append(time.perf_counter() - ts)
        wait_status(page, f"{NUM_KEYPOINTS} of {NUM_KEYPOINTS} joints in 3D")
        page.get_by_role("button", name="Save label").click()
        wait_status(page, "Saved")
        total = time.perf_counter() - t0
        labels = [lb for i in grid.image_ids[f] if i >= 0 for lb in store.labels_for_image(int(i))
                  if lb.source == "manual"]
        views = {int(np.flatnonzero(grid.image_ids[f] == lb.image_id)[0]): lb for lb in labels}
        err = np.concatenate([np.linalg.norm(np.asarray(lb.keypoints, float) - gt["points"][f, v, 0], axis=-1)[
            (lb.weight > 0) & gt["in_image"][f, v, 0]] for v, lb in views.items()])
        vis_agree = np.mean(np.concatenate([np.asarray(lb.visible)[lb.weight > 0] == gt["visible"][f, v, 0][
            lb.weight > 0] for v, lb in views.items()]))
        n = len(views)
        print(f"frame labelled in {n} views from 2 × {NUM_KEYPOINTS} clicks: {2 * NUM_KEYPOINTS / n:.1f} clicks and "
              f"{total / n:.1f} s per labelled view (single image: {NUM_KEYPOINTS} clicks, {seconds[0]:.1f} s); "
              f"label error median {np.median(err):.2f} px, 95th percentile {np.percentile(err, 95):.2f} px; "
              f"visibility agrees with the truth on {vis_agree:.0%} of joints")
        assert n == int((grid.image_ids[f] >= 0).sum())  # every view of the frame got its label
        assert np.median(err) < 1.0 and np.percentile(err, 95) < 3.0
        assert total / n < seconds[0]  # faster per labelled view than one image labelled alone
        row = store.frame_label(grid.frame_ids[f])
        assert row is not None and sorted(row.label_ids) == sorted(lb.id for lb in labels)
        assert np.isfinite(np.asarray(row.points)).all()
    finally:
        ctx.close()


def test_a_key_pressed_as_a_click_is_released_comes_after_that_click(browser, server, review):  # noqa: F811
    """Click a joint and press X for the next one at once (the next joint is hidden), over and over: every click
    sets the joint it was meant for and every X the one after it, never the other way round."""
    ctx, page, ui = open_annotate(browser, server)
    try:
        ann = ui.annotate
        image_id = ann.image_id
        targets = targets_on_image(page, ui, NUM_KEYPOINTS, seed=5)
        pairs = range(0, NUM_KEYPOINTS - 1, 2)  # click joint k, X for joint k + 1
        for k in pairs:
            page.mouse.move(*targets[k][1])
            page.mouse.down()
            page.wait_for_timeout(40)
            page.mouse.up()
            page.keyboard.press("x")  # the instant the click is released
        human_click(page, targets[NUM_KEYPOINTS - 1][1])
        n_x = len(pairs)
        wait_status(page, f"{NUM_KEYPOINTS - n_x} placed, {n_x} absent")
        page.get_by_role("button", name="Save label").click()
        wait_status(page, "Saved label")
        (label,) = review["store"].labels_for_image(image_id)
        kp, w = np.asarray(label.keypoints, float), np.asarray(label.weight)
        clicked = [k for k in pairs] + [NUM_KEYPOINTS - 1]
        hidden = [k + 1 for k in pairs]
        err = np.linalg.norm(kp[clicked] - np.array([targets[k][0] for k in clicked]), axis=1)
        assert (w[hidden] == 0).all() and np.isnan(kp[hidden]).all(), np.flatnonzero(w == 0).tolist()
        assert err.max() <= 1.0, np.round(err, 1).tolist()
    finally:
        ctx.close()
