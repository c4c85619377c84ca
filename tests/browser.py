"""What the browser tests share: Debian's chromium, its flags for a headless run here, and opening the review page."""

from __future__ import annotations

CHROMIUM = "/usr/bin/chromium"
ARGS = ["--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run", "--disable-background-networking",
        "--disable-component-update", "--disable-sync"]


def open_page(browser, url, context=None):
    """A page on `url` (in `context`, else a new 1400×900 one) once Verify shows a frame; (context, page)."""
    ctx = context or browser.new_context(viewport={"width": 1400, "height": 900})
    page = ctx.new_page()
    page.goto(url)
    page.wait_for_selector("#mvb-grid[data-candidate]", timeout=30_000)
    return ctx, page


def candidate(page) -> str:
    """The candidate id Verify shows."""
    return page.locator("#mvb-grid").get_attribute("data-candidate")
