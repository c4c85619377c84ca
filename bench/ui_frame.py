"""Server-side preparation of the next Verify frame for V = 31 views (target ≤ 50 ms), against a naive baseline.

    .venv/bin/python bench/ui_frame.py [--views 31] [--frames 8] [--dir runs/bench-ui] [--browser]
        [--screenshot docs/img]

Measured per frame, same process, same candidates:
- naive: decode every full image, draw the skeleton on it, cut and resize the crop, encode PNG (what a first version
  would do);
- cold: the UI's renderer with empty caches (decode, crop first with one warpAffine, draw on the tile, JPEG);
- warm: crops cached (decoded images and crops kept): draw + encode + HTML (what a toggle redraw costs);
- claim+prepare: what a keypress costs on the server: claim (store.next_candidate), load the triangulation,
  render (the background prefetch has drawn and encoded it while the reviewer looked at the previous frame) and
  count the queue.
With --browser: the same store served to headless Debian chromium; key press (Y) → next frame's grid in the DOM,
for every frame of the queue, median and max (software WebGL on this machine, so an upper bound).
With --screenshot DIR: the pictures of docs/ui.md, taken on a fresh store before the timed run: Verify with a frame
on screen (a frame with a pre-marked finger when the queue has one, its thumb moved about 0.2 hand sizes off), its
worst view enlarged (Z) with the raw detections (R) and the thumb tip picked for correction (J), the same view after
the thumb was clicked at the detections in two views, the Dashboard after a few verdicts, and Annotate with 13
joints placed (ui_verify.png, ui_verify_enlarged.png, ui_verify_corrected.png, ui_dashboard.png, ui_annotate.png;
PNG, reduced to a 256-colour palette to stay small).
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from app.ui.frames import FrameRenderer, ImageCache, naive_render  # noqa: E402
from app.ui.state import App  # noqa: E402
from tests.sample_store import build_review_store, make_capture  # noqa: E402


def med(xs):
    return statistics.median(xs)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--views", type=int, default=31)
    ap.add_argument("--frames", type=int, default=8)
    ap.add_argument("--width", type=int, default=480)
    ap.add_argument("--height", type=int, default=360)
    ap.add_argument("--dir", default="runs/bench-ui")
    ap.add_argument("--browser", action="store_true", help="also measure key -> frame in headless chromium")
    ap.add_argument("--screenshot", default=None, metavar="DIR",
                    help="folder for the docs' UI pictures (Verify, enlarged view, Dashboard, Annotate)")
    a = ap.parse_args()
    root = Path(a.dir) / f"dome{a.views}_{a.frames}_{a.width}x{a.height}"
    t0 = time.time()
    cap = make_capture(root / "cap", rig="dome31", frames=a.frames, width=a.width, height=a.height)
    db = root / "bench.db"
    if db.exists():
        for p in root.glob("bench.db*"):
            p.unlink()
    info = build_review_store(db, cap)
    store = info["store"]
    print(f"setup {time.time() - t0:.1f} s: {a.views} views, {a.frames} frames, {a.width}x{a.height}")
    app = App(store, prefetch=0)
    cands = store.candidates(info["round_index"])
    frames = [app.frame(c) for c in cands]
    V = frames[0].views
    naive, cold, warm = [], [], []
    for fr in frames:
        t = time.perf_counter()
        naive_render(fr)
        naive.append((time.perf_counter() - t) * 1e3)
        r = FrameRenderer(ImageCache())
        t = time.perf_counter()
        r.render(fr)
        cold.append((time.perf_counter() - t) * 1e3)
        r._rendered.clear()  # crops cached, tiles drawn and encoded again
        t = time.perf_counter()
        r.render(fr)
        warm.append((time.perf_counter() - t) * 1e3)
    # the keypress path: claim, load, render with the crops prefetched, count the queue
    for fr in frames:
        app.renderer.render(fr)  # what the background prefetch leaves
    claim = []
    for _ in frames:
        t = time.perf_counter()
        c = store.next_candidate(info["round_index"], "bench")
        fr = app.frame(c)
        app.renderer.render(fr)
        app.queue_counts(info["round_index"])
        claim.append((time.perf_counter() - t) * 1e3)
        store.add_verdict(c.id, "bench", "accept")
    nb = med(naive)
    print(f"V={V}, median over {len(frames)} frames:")
    print(f"  naive (full decode + draw + PNG)       {nb:7.1f} ms")
    print(f"  cold  (decode, crop first, JPEG)       {med(cold):7.1f} ms   ratio naive/cold {nb / med(cold):5.1f}x")
    print(f"  warm  (cached crops, redraw)          {med(warm):7.1f} ms   ratio naive/warm {nb / med(warm):5.1f}x")
    print(f"  claim + load + render + counts (warm)  {med(claim):7.1f} ms   target <= 50 ms: "
          f"{'OK' if med(claim) <= 50 else 'MISSED'}")
    store.close()
    if a.screenshot:
        screenshots(db, cap, Path(a.screenshot))
    if a.browser:
        browser_bench(db, cap)
    return 0


CHROMIUM_ARGS = ["--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run", "--disable-background-networking",
                 "--disable-component-update", "--disable-sync"]


def free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def fresh_review_store(db: Path, cap: Path) -> dict:
    for p in db.parent.glob("bench.db*"):
        p.unlink()
    return build_review_store(db, cap, outlier_rate=0.12, offset_view=5)  # some outlier views, one offset camera


def open_ui(pw, url: str, viewport: dict):
    b = pw.chromium.launch(executable_path="/usr/bin/chromium", headless=True, args=CHROMIUM_ARGS)
    page = b.new_page(viewport=viewport)
    page.goto(url)
    page.wait_for_selector("#mvb-grid[data-candidate]", timeout=60_000)
    page.wait_for_timeout(1500)
    return b, page


def premarked_first(info: dict) -> int | None:
    """Put the best-ranked candidate with a pre-marked finger first in the queue (the ones before it skipped, so
    they come back later); its id, or None when the queue has none."""
    store, app = info["store"], App(info["store"], prefetch=0)
    cands = store.candidates(info["round_index"])
    flagged = [c for c in cands if app.frame(c).flagged_fingers]
    if not flagged:
        return None
    first = min(flagged, key=lambda c: c.rank)
    for c in cands:
        if c.rank < first.rank:
            store.add_verdict(c.id, "bench-setup", "skip", ignore_lease=True)
    return first.id


MAX_PNG_BYTES = 300_000


def save_png(page, path: Path, *, clip: dict | None = None) -> None:
    """Screenshot → PNG, written under a temporary name then renamed: full colour when that is small enough, else a
    256-colour palette (dithered, then plain if still too big)."""
    import io

    from PIL import Image

    raw = page.screenshot(clip=clip) if clip else page.screenshot()
    img = Image.open(io.BytesIO(raw)).convert("RGB")
    tmp = path.with_name(path.name + ".tmp")
    chosen = ""
    for label, make in (("RGB", lambda: img),
                        ("256 colours, dithered", lambda: img.quantize(256, dither=Image.Dither.FLOYDSTEINBERG)),
                        ("256 colours", lambda: img.quantize(256, dither=Image.Dither.NONE))):
        make().save(tmp, format="PNG", optimize=True)
        chosen = label
        if tmp.stat().st_size <= MAX_PNG_BYTES:
            break
    tmp.replace(path)
    print(f"  screenshot: {path} ({path.stat().st_size / 1024:.0f} KB, {chosen})")


def panel_clip(page) -> dict:
    """The control panel's box: the outermost ancestor of its Dashboard button that is still panel-wide."""
    box = page.evaluate("""() => {
        let el = [...document.querySelectorAll('button')].find(e => e.textContent.trim() === 'Refresh dashboard');
        let best = el;
        while (el && el.getBoundingClientRect().width < 520) { best = el; el = el.parentElement; }
        const r = best.getBoundingClientRect(); return {x: r.x, y: r.y, width: r.width, height: r.height}; }""")
    return {k: max(0.0, v) for k, v in box.items()}


def wait_next(page, before: str) -> None:
    page.wait_for_function("b => document.querySelector('#mvb-grid').dataset.candidate !== b", arg=before,
                           timeout=20_000)


def place_joints(ui, review: dict, n: int) -> None:
    """Annotate: the first `n` joints of the shown image placed at its stored detections (ground truth + noise), as
    clicks would place them."""
    client_ui = next(iter(ui.clients.values()))
    ann = client_ui.annotate
    store = review["store"]
    det = store.get_detections(review["capture_id"], review["model_id"])
    where = np.argwhere(det.image_ids == ann.image_id)
    if not len(where):
        return
    f, v = where[0]
    for k in range(n):
        x, y = det.keypoints[f, v, k]
        if np.isfinite(x):
            ann.place(float(x), float(y), k)


THUMB_OFF_CM = (2.5, -2.0, 1.5)  # 3.5 cm: about 0.2 hand sizes (the synthetic hand is some 18 cm long)


def shift_thumb(db: Path, triangulation_id: int, offset_cm) -> None:
    """Move the thumb of a stored triangulation (a hand the solver got wrong), for the pictures."""
    import sqlite3

    from core.skeleton import FINGERS

    con = sqlite3.connect(db)
    try:
        raw = con.execute("SELECT points FROM triangulation WHERE id = ?", (triangulation_id,)).fetchone()[0]
        pts = np.frombuffer(raw, "<f8").reshape(21, 3).copy()
        pts[list(FINGERS[0])] += np.asarray(offset_cm, np.float64)
        con.execute("UPDATE triangulation SET points = ? WHERE id = ?", (pts.tobytes(), triangulation_id))
        con.commit()
    finally:
        con.close()


def correct_thumb(ui, info: dict) -> None:
    """Verify: the shown frame's thumb joints clicked at the stored detections (ground truth + noise) in the two
    views with the largest residual, through the view's own correction path."""
    from core.skeleton import FINGERS

    view = next(iter(ui.clients.values())).verify
    with view.lock:
        fr = view.frame
        det = ui.app.detections(fr, info["model_id"])
        order = [v for v in np.argsort(-np.nan_to_num(fr.view_residual, nan=-1.0)) if np.isfinite(det[v]).all()]
        for v in order[:2]:
            for k in FINGERS[0]:
                view.correct(int(v), int(k), det[v, k])


def screenshots(db: Path, cap: Path, out: Path) -> None:
    from playwright.sync_api import sync_playwright

    from app.ui.server import UIServer

    out.mkdir(parents=True, exist_ok=True)
    info = fresh_review_store(db, cap)
    shown = premarked_first(info)
    if shown is not None:
        shift_thumb(db, info["store"].get_candidate(shown).triangulation_id, THUMB_OFF_CM)
    ui = UIServer(info["store"], "127.0.0.1", free_port()).start()
    hide_notes = "document.querySelectorAll('[class*=Notification]').forEach(e => e.remove())"
    try:
        with sync_playwright() as pw:
            b, page = open_ui(pw, ui.url, {"width": 1600, "height": 1000})
            if shown is not None:
                assert page.locator("#mvb-grid").get_attribute("data-candidate") == str(shown)
            page.evaluate(hide_notes)
            page.wait_for_timeout(2000)
            save_png(page, out / "ui_verify.png")
            page.keyboard.press("r")  # the raw detections too: crosses where the detector put the joints
            page.wait_for_timeout(500)
            page.keyboard.press("z")  # the worst view enlarged
            page.wait_for_selector("#mvb-zoom img", timeout=20_000)
            for _ in range(5):  # J five times: the thumb tip is the joint to correct (ringed in white)
                page.keyboard.press("j")
                page.wait_for_timeout(250)
            page.wait_for_function("() => document.querySelector('#mvb-zoom')?.dataset.joint === '4'",
                                   timeout=20_000)
            page.evaluate(hide_notes)
            page.wait_for_timeout(1500)
            save_png(page, out / "ui_verify_enlarged.png")
            correct_thumb(ui, info)  # the thumb's joints put at the detections in two views, as clicks would
            page.wait_for_function("() => document.querySelector('#mvb-zoom')?.dataset.revision !== '0'",
                                   timeout=20_000)
            page.evaluate(hide_notes)
            page.wait_for_timeout(1500)
            save_png(page, out / "ui_verify_corrected.png")
            for keys in (["y"], ["n"], ["2", "y"], ["y"]):  # verdicts for the Dashboard's observed rates
                before = page.locator("#mvb-grid").get_attribute("data-candidate")
                for k in keys:
                    page.wait_for_timeout(300)
                    page.keyboard.press(k)
                wait_next(page, before)
            page.set_viewport_size({"width": 1000, "height": 2400})  # the whole Dashboard without scrolling
            page.get_by_role("button", name="Dashboard").click()
            page.get_by_text("Median residual per camera").wait_for(timeout=30_000)
            page.evaluate(hide_notes)
            page.wait_for_timeout(1500)
            save_png(page, out / "ui_dashboard.png", clip=panel_clip(page))
            page.set_viewport_size({"width": 1360, "height": 860})
            page.get_by_role("button", name="Annotate").click()
            page.wait_for_timeout(4000)
            place_joints(ui, info, 13)
            page.get_by_text("13 placed").wait_for(timeout=20_000)
            page.evaluate(hide_notes)
            page.wait_for_timeout(2000)
            save_png(page, out / "ui_annotate.png")
            b.close()
    finally:
        ui.stop()
        info["store"].close()


def browser_bench(db: Path, cap: Path) -> None:
    from playwright.sync_api import sync_playwright

    from app.ui.server import UIServer

    info = fresh_review_store(db, cap)
    ui = UIServer(info["store"], "127.0.0.1", free_port()).start()
    try:
        with sync_playwright() as pw:
            b, page = open_ui(pw, ui.url, {"width": 1600, "height": 1000})
            lat = []
            while True:  # the whole queue, first frame to last (the first press found the slow paths)
                before = page.locator("#mvb-grid").get_attribute("data-candidate")
                if before == "none":
                    break
                page.wait_for_timeout(300)  # a person looks at the frame first
                t = time.perf_counter()
                page.keyboard.press("y")
                page.wait_for_function("b => document.querySelector('#mvb-grid').dataset.candidate !== b",
                                       arg=before, timeout=20_000)
                lat.append(time.perf_counter() - t)
            srv = [t["total_ms"] for t in ui.app.timings[1:]]
            print(f"  browser: key -> next frame (V grid in the DOM), headless chromium, software WebGL: median "
                  f"{med(lat):.3f} s, max {max(lat):.3f} s over the whole queue, {len(lat)} presses "
                  f"(targets: median <= 0.5 s, max <= 1 s)\n  per press: {', '.join(f'{x:.2f}' for x in lat)}")
            print(f"  server, per keypress in the running UI (claim, load, prefetched render, push): median "
                  f"{med(srv):.1f} ms")
            b.close()
    finally:
        ui.stop()
        info["store"].close()


if __name__ == "__main__":
    sys.exit(main())
