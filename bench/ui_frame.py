"""Server-side preparation of the next Verify frame for V = 31 views (target ≤ 50 ms), against a naive baseline.

    .venv/bin/python bench/ui_frame.py [--views 31] [--frames 8] [--dir /tmp/mvboot-bench-ui] [--browser]
        [--screenshot docs/img/ui_verify.png]

Measured per frame, same process, same candidates:
- naive: decode every full image, draw the skeleton on it, cut and resize the crop, encode PNG (what a first version
  would do);
- cold: the UI's renderer with empty caches (decode, crop first with one warpAffine, draw on the tile, JPEG);
- warm: crops cached (decoded images and crops kept): draw + encode + HTML (what a toggle redraw costs);
- claim+prepare: what a keypress costs on the server: claim (store.next_candidate), load the triangulation,
  render (the background prefetch has drawn and encoded it while the reviewer looked at the previous frame) and
  count the queue.
With --browser: the same store served to headless Debian chromium; key press (Y) → next frame's grid in the DOM,
for every frame of the queue, median and max (software WebGL on this machine, so an upper bound); --screenshot
saves the Verify view.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from app.ui.frames import FrameRenderer, ImageCache, naive_render  # noqa: E402
from app.ui.sample import build_review_store, make_capture  # noqa: E402
from app.ui.state import App  # noqa: E402


def med(xs):
    return statistics.median(xs)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--views", type=int, default=31)
    ap.add_argument("--frames", type=int, default=8)
    ap.add_argument("--width", type=int, default=480)
    ap.add_argument("--height", type=int, default=360)
    ap.add_argument("--dir", default="/tmp/mvboot-bench-ui")
    ap.add_argument("--browser", action="store_true", help="also measure key -> frame in headless chromium")
    ap.add_argument("--screenshot", default=None, help="PNG of the Verify view (implies --browser)")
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
    cands = store.candidates(info["round_id"])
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
        c = store.next_candidate(info["round_id"], "bench")
        fr = app.frame(c)
        app.renderer.render(fr)
        app.queue_counts(info["round_id"])
        claim.append((time.perf_counter() - t) * 1e3)
        store.add_verdict(c.id, "bench", "accept")
    nb = med(naive)
    print(f"V={V}, median over {len(frames)} frames:")
    print(f"  naive (full decode + draw + PNG)       {nb:7.1f} ms")
    print(f"  cold  (decode, crop first, JPEG)       {med(cold):7.1f} ms   ratio naive/cold {nb / med(cold):5.1f}x")
    print(f"  warm  (cached crops, redraw)          {med(warm):7.1f} ms   ratio naive/warm {nb / med(warm):5.1f}x")
    print(f"  claim + load + render + counts (warm)  {med(claim):7.1f} ms   target <= 50 ms: "
          f"{'OK' if med(claim) <= 50 else 'MISSED'}")
    if a.browser or a.screenshot:
        browser_bench(db, cap, a.screenshot)
    store.close()
    return 0


def browser_bench(db: Path, cap: Path, screenshot: str | None) -> None:
    import socket

    from playwright.sync_api import sync_playwright

    from app.ui.server import UIServer

    for p in db.parent.glob("bench.db*"):
        p.unlink()
    info = build_review_store(db, cap, outlier_rate=0.12, offset_view=5)  # some outlier views, one offset camera
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    ui = UIServer(info["store"], "127.0.0.1", port).start()
    args = ["--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run", "--disable-background-networking",
            "--disable-component-update", "--disable-sync"]
    try:
        with sync_playwright() as pw:
            b = pw.chromium.launch(executable_path="/usr/bin/chromium", headless=True, args=args)
            page = b.new_page(viewport={"width": 1600, "height": 1000})
            page.goto(ui.url)
            page.wait_for_selector("#mvb-grid[data-candidate]", timeout=60_000)
            page.wait_for_timeout(1500)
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
            if screenshot:
                page.evaluate("document.querySelectorAll('[class*=Notification]').forEach(e => e.remove())")
                page.wait_for_timeout(2500)
                page.screenshot(path=screenshot)
                print(f"  screenshot: {screenshot}")
            b.close()
    finally:
        ui.stop()


if __name__ == "__main__":
    sys.exit(main())
