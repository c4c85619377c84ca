"""Access tokens of the browser UI: a real viser server on 127.0.0.1 with a token required, headless Debian chromium
(playwright) and a raw WebSocket client. Without a valid token nothing is sent: no page, no GUI state, no image."""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import time
import urllib.error
import urllib.request
from pathlib import Path

import pytest

from app.ui.access import Access, access_for, read_tokens_file
from tests.browser import ARGS, CHROMIUM, candidate, open_page

ROOT = Path(__file__).resolve().parents[1]
ALICE, BOB = "alice-token-0123456789abcdef", "bob-token-0123456789abcdef"
IMAGE_MAGIC = (b"\xff\xd8\xff", b"\x89PNG")


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def http_get(url: str, headers: dict | None = None) -> tuple[int, bytes, str | None]:
    """(status, body, Set-Cookie) of a plain GET."""
    req = urllib.request.Request(url, headers=headers or {})
    try:
        with urllib.request.urlopen(req, timeout=20) as r:
            return r.status, r.read(), r.headers.get("Set-Cookie")
    except urllib.error.HTTPError as exc:
        return exc.code, exc.read(), exc.headers.get("Set-Cookie")


def http_get_once(url: str) -> tuple[int, str | None, str | None]:
    """(status, Location, Set-Cookie) of a GET whose redirect is not followed."""
    import http.client

    parts = urllib.parse.urlsplit(url)
    conn = http.client.HTTPConnection(parts.hostname, parts.port, timeout=20)
    try:
        conn.request("GET", f"{parts.path or '/'}?{parts.query}" if parts.query else parts.path or "/")
        r = conn.getresponse()
        return r.status, r.getheader("Location"), r.getheader("Set-Cookie")
    finally:
        conn.close()


# -- the rule and the tokens file -------------------------------------------------------------------------------------
def test_tokens_file_maps_tokens_to_names(tmp_path):
    f = tmp_path / "reviewers.txt"
    f.write_text(f"# lab reviewers\nalice {ALICE}\n\n  bob   {BOB}   # second seat\n")
    assert read_tokens_file(f) == {ALICE: "alice", BOB: "bob"}
    access = access_for("0.0.0.0", tokens_file=f)
    assert access.lookup(BOB) == (True, "bob")
    assert access.lookup(BOB[:-1]) == (False, None) and access.lookup(None) == (False, None)
    assert access.shared_token is None  # a tokens file's tokens are never printed


@pytest.mark.parametrize("text, line, problem", [
    (f"alice {ALICE}\nbob\n", 2, "expected 'name token', got 1 field"),
    (f"alice {ALICE} extra\n", 1, "got 3 field"),
    ("alice short\n", 1, "token too short"),
    (f"alice {ALICE}\nalice {BOB}\n", 2, "already has a token on line 1"),
    (f"alice {ALICE}\nbob {ALICE}\n", 2, "same token as reviewer 'alice'"),
    (f"<b>x</b> {ALICE}\n", 1, "reviewer name"),
    (f"alice {ALICE};x=1\n", 1, "characters other than"),
])
def test_bad_tokens_file_is_one_line_naming_file_and_line(tmp_path, text, line, problem):
    f = tmp_path / "reviewers.txt"
    f.write_text(text)
    with pytest.raises(ValueError) as exc:
        read_tokens_file(f)
    msg = str(exc.value)
    assert "\n" not in msg and f"{f}, line {line}:" in msg and problem in msg


def test_tokens_rule_loopback_free_elsewhere_generated():
    assert access_for("127.0.0.1") is None and access_for("localhost") is None and access_for("::1") is None
    a, b = access_for("0.0.0.0"), access_for("192.168.1.20")
    assert a.generated and len(a.shared_token) >= 32 and a.shared_token != b.shared_token
    assert access_for("127.0.0.1", require=True).shared_token
    assert access_for("0.0.0.0", token=ALICE).names == {ALICE: None}
    with pytest.raises(ValueError, match="too short"):
        access_for("0.0.0.0", token="abc")
    with pytest.raises(ValueError, match="give one of them"):
        access_for("0.0.0.0", token=ALICE, tokens_file="x.txt")


def test_serve_cli_refuses_a_bad_tokens_file_in_one_line(tmp_path):
    f = tmp_path / "reviewers.txt"
    f.write_text(f"alice {ALICE}\nbob {BOB} oops\n")
    r = subprocess.run([sys.executable, "-m", "app", "serve", "--db", str(tmp_path / "none.db"), "--tokens", str(f)],
                       cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert r.returncode == 2
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and f"{f}, line 2: expected 'name token', got 3 field(s)" in lines[0], r.stderr


# -- a real server ---------------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def capture_dir(tmp_path_factory):
    from tests.sample_store import make_capture

    return make_capture(tmp_path_factory.mktemp("ui_token_capture") / "cap", rig="dome10", frames=12, width=240,
                        height=180)


@pytest.fixture
def review(tmp_path, capture_dir):
    from tests.sample_store import build_review_store

    info = build_review_store(tmp_path / "ui.db", capture_dir)
    yield info
    info["store"].close()


@pytest.fixture
def server(review):
    from app.ui.server import UIServer

    ui = UIServer(review["store"], "127.0.0.1", free_port(), access=Access({ALICE: "alice", BOB: "bob"}),
                  prefetch=3).start()
    yield ui
    ui.stop()


@pytest.fixture(scope="module")
def browser():
    pytest.importorskip("playwright")
    if not os.path.exists(CHROMIUM):
        pytest.skip("Debian chromium is not installed (./run.sh test installs it)")
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        b = p.chromium.launch(executable_path=CHROMIUM, headless=True, args=ARGS)
        yield b
        b.close()


def refused_context(browser, url: str, cookie: str | None = None):
    """Open `url` in a fresh context; everything it received: (status of the page, bodies, websockets opened)."""
    ctx = browser.new_context(viewport={"width": 1400, "height": 900})
    if cookie is not None:
        port = url.split(":")[2].split("/")[0]
        ctx.add_cookies([{"name": f"mvboot_token_{port}", "value": cookie, "url": url}])
    page = ctx.new_page()
    bodies, sockets = [], []
    page.on("websocket", lambda ws: sockets.append(ws))
    page.on("response", lambda r: bodies.append(r.body()))
    response = page.goto(url)
    page.wait_for_timeout(2500)  # time for a client (if one had loaded) to connect and receive its GUI
    return ctx, page, response.status, bodies, sockets


def test_browser_without_the_token_gets_nothing(browser, server):
    url = server.url
    ok_ctx, ok_page = open_page(browser, f"{url}?token={ALICE}")
    try:
        assert ok_page.get_by_role("button", name="Verify").count() == 1  # the token's holder sees the GUI
        for cookie, query, status in ((None, "", 401), (None, "?token=not-the-token-0123456789", 403),
                                      ("not-the-token-0123456789", "", 403)):
            ctx, page, got, bodies, sockets = refused_context(browser, url + query, cookie)
            try:
                assert got == status
                assert sockets == []  # no WebSocket, so no GUI state and no image
                assert page.locator("#mvb-grid").count() == 0 and page.get_by_role("button").count() == 0
                assert sum(len(b) for b in bodies) < 200 and not any(m in b for b in bodies for m in IMAGE_MAGIC)
                assert "access token" in page.content()
                assert ctx.request.get(url + "index.html").status == (401 if cookie is None else 403)
            finally:
                ctx.close()
        assert len(server.clients) == 1  # only the token's holder became a client
    finally:
        ok_ctx.close()


def test_page_and_assets_need_the_token_and_the_url_token_becomes_a_cookie(server):
    url = server.url
    assert http_get(url)[0] == 401 and http_get(url + "index.html")[0] == 401
    status, location, cookie = http_get_once(f"{url}?token={BOB}&mode=verify")
    assert status == 303 and location == "/?mode=verify"  # the token leaves the address, kept as a cookie
    name_value, *attrs = [p.strip() for p in cookie.split(";")]
    assert name_value == f"mvboot_token_{server.server.get_port()}={BOB}" and "HttpOnly" in attrs
    assert http_get(url + "index.html", {"Cookie": name_value})[0] == 200
    assert http_get(url + "index.html", {"Cookie": f"mvboot_token_1={BOB}"})[0] == 401  # another port's cookie
    assert http_get(url + "index.html", {"Authorization": f"Bearer {ALICE}"})[0] == 200


def test_raw_websocket_needs_the_token(server):
    import viser
    from websockets.exceptions import InvalidStatus
    from websockets.sync.client import connect

    ws_url = server.url.replace("http://", "ws://")
    proto = [f"viser-v{viser.__version__}"]
    for url, headers, status in ((ws_url, {}, 401), (ws_url + "?token=wrong-token-0123456789abc", {}, 403),
                                 (ws_url, {"Cookie": f"mvboot_token_{server.server.get_port()}=wrong-0123456789abc"},
                                  403)):
        with pytest.raises(InvalidStatus) as exc:
            with connect(url, subprotocols=proto, additional_headers=headers, open_timeout=10):
                pass
        assert exc.value.response.status_code == status
    with connect(ws_url + f"?token={ALICE}", subprotocols=proto, open_timeout=10) as ws:
        first = ws.recv(timeout=10)  # viser's state replay begins at once
        assert isinstance(first, bytes) and len(first) > 0


def test_reviewer_names_come_from_the_tokens(browser, server, review):
    store = review["store"]
    ctx_a, page_a = open_page(browser, f"{server.url}?token={ALICE}")
    ctx_b, page_b = open_page(browser, f"{server.url}?token={BOB}")
    try:
        claims = {c.lease_reviewer: c.id for c in store.candidates(review["round_index"]) if c.lease_reviewer}
        assert set(claims) == {"alice", "bob"}
        assert candidate(page_a) == str(claims["alice"]) and candidate(page_b) == str(claims["bob"])
        assert "reviewer alice" in page_a.inner_text("body")
        assert "token" not in page_a.url and page_a.url.rstrip("/") == server.url.rstrip("/")  # out of the address bar
        for page in (page_a, page_b):
            before = candidate(page)
            page.wait_for_timeout(300)  # sooner keys are ignored as repeats
            page.keyboard.press("y")
            page.wait_for_function("b => document.querySelector('#mvb-grid').dataset.candidate !== b", arg=before,
                                   timeout=15_000)
        judged = {v.reviewer: v.candidate_id for c in claims.values() for v in store.verdict_history(c)}
        assert judged == {"alice": claims["alice"], "bob": claims["bob"]}
        # a new tab without the token in its URL: the cookie carries it, and the name resumes alice's claim
        held = candidate(page_a)
        tab = ctx_a.new_page()
        tab.goto(server.url)
        tab.wait_for_selector("#mvb-grid[data-candidate]", timeout=30_000)
        assert candidate(tab) == held
    finally:
        ctx_a.close()
        ctx_b.close()


def test_serve_require_token_prints_the_url_to_open(tmp_path, capture_dir):
    from tests.sample_store import build_review_store

    build_review_store(tmp_path / "ui.db", capture_dir)["store"].close()
    port = free_port()
    proc = subprocess.Popen([sys.executable, "-m", "app", "serve", "--db", str(tmp_path / "ui.db"), "--port",
                             str(port), "--require-token"], cwd=ROOT, stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True, env={**os.environ, "PYTHONUNBUFFERED": "1"})
    try:
        deadline, line = time.time() + 60, ""
        while time.time() < deadline and "mvboot UI at" not in line:
            line = proc.stdout.readline()
        assert "mvboot UI at" in line, line
        url = line.split("mvboot UI at ", 1)[1].split()[0]
        assert url.startswith(f"http://127.0.0.1:{port}/?token=") and len(url.split("=", 1)[1]) >= 32
        opener = urllib.request.build_opener(urllib.request.HTTPCookieProcessor())  # a browser keeps the cookie
        with opener.open(url, timeout=20) as r:  # through the redirect that takes the token out of the address
            assert r.status == 200 and "token" not in r.url
        assert http_get(url.split("?")[0])[0] == 401
    finally:
        proc.terminate()
        proc.wait(20)


def name_field(page):
    """viser's text input labelled "Your name" (its <label> does not point at the input)."""
    return page.locator("xpath=//label[text()='Your name']/ancestor::div[contains(@class,'mantine-Flex-root')][1]"
                        "//input")


def login(page, name: str) -> None:
    page.get_by_text("Who is reviewing?").wait_for(timeout=30_000)
    assert page.locator("#mvb-grid").count() == 0  # nothing of the review before a name
    name_field(page).fill(name)
    page.wait_for_timeout(300)  # the value reaches the server before the click
    page.get_by_role("button", name="Start reviewing").click()


def test_shared_token_asks_each_browser_for_a_name(browser, review):
    from app.ui.server import UIServer

    shared = "shared-token-0123456789abcdef"
    ui = UIServer(review["store"], "127.0.0.1", free_port(), access=Access({shared: None}), prefetch=3).start()
    store = review["store"]
    ctx_c = browser.new_context(viewport={"width": 1400, "height": 900})
    ctx_d = browser.new_context(viewport={"width": 1400, "height": 900})
    try:
        page_c, page_d = ctx_c.new_page(), ctx_d.new_page()
        page_c.goto(f"{ui.url}?token={shared}")
        login(page_c, "not a name!")
        page_c.get_by_text("A name is 1–64 letters").wait_for(timeout=10_000)
        assert page_c.locator("#mvb-grid").count() == 0
        name_field(page_c).fill("carol")
        page_c.wait_for_timeout(300)
        page_c.get_by_role("button", name="Start reviewing").click()
        page_c.wait_for_selector("#mvb-grid[data-candidate]", timeout=30_000)
        page_d.goto(f"{ui.url}?token={shared}")
        login(page_d, "dave")
        page_d.wait_for_selector("#mvb-grid[data-candidate]", timeout=30_000)
        claims = {c.lease_reviewer: c.id for c in store.candidates(review["round_index"]) if c.lease_reviewer}
        assert set(claims) == {"carol", "dave"} and candidate(page_c) == str(claims["carol"])
        before = candidate(page_c)
        page_c.wait_for_timeout(300)
        page_c.keyboard.press("y")
        page_c.wait_for_function("b => document.querySelector('#mvb-grid').dataset.candidate !== b", arg=before,
                                 timeout=15_000)
        assert [v.reviewer for v in store.verdict_history(claims["carol"])] == ["carol"]
        held = candidate(page_c)
        again = ctx_c.new_page()  # the browser remembers the name: no login, the same claim
        again.goto(ui.url)
        again.wait_for_selector("#mvb-grid[data-candidate]", timeout=30_000)
        assert candidate(again) == held and again.get_by_text("Who is reviewing?").count() == 0
    finally:
        ctx_c.close()
        ctx_d.close()
        ui.stop()
