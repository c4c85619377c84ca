"""Ways in found by an attacker's test pass, each closed: a page from another origin (or another port of the same
host) opening the UI's WebSocket, a forged Host header (DNS rebinding), a job error that turns into HTML in every
browser, and the Ray instance `--ray auto` starts listening on every interface.

Real servers on 127.0.0.1 (viser, and a second tiny HTTP server for the foreign page), headless Debian chromium,
raw HTTP requests with forged headers (http.client), and a real local Ray instance in a subprocess."""

from __future__ import annotations

import base64
import http.client
import http.server
import ipaddress
import json
import os
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from app.ui.access import Access
from tests.browser import ARGS, CHROMIUM, open_page
from tests.test_ui_token import capture_dir, review  # noqa: F401 - the review store fixtures

ROOT = Path(__file__).resolve().parents[1]
SHARED = "shared-token-0123456789abcdef"
PAYLOAD = "x` <iframe id=pwn srcdoc=pwned> `"  # ends a code span, then raw HTML (a path segment: no '/')


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def request(port: int, host: str | None, origin: str | None = None, upgrade: bool = False) -> tuple[int, bytes]:
    """(status, body) of a GET / to 127.0.0.1:port with exactly the Host and Origin given (a WebSocket upgrade when
    `upgrade`); what a rebinding or cross-origin browser would send, forged with http.client."""
    import viser

    conn = http.client.HTTPConnection("127.0.0.1", port, timeout=20)
    try:
        conn.putrequest("GET", "/", skip_host=True, skip_accept_encoding=True)
        if host is not None:
            conn.putheader("Host", host)
        if origin is not None:
            conn.putheader("Origin", origin)
        if upgrade:
            for k, v in (("Upgrade", "websocket"), ("Connection", "Upgrade"), ("Sec-WebSocket-Version", "13"),
                         ("Sec-WebSocket-Key", base64.b64encode(os.urandom(16)).decode()),
                         ("Sec-WebSocket-Protocol", f"viser-v{viser.__version__}")):
                conn.putheader(k, v)
        conn.endheaders()
        r = conn.getresponse()
        return r.status, (r.read() if r.status != 101 else b"")
    finally:
        conn.close()


# -- fixtures --------------------------------------------------------------------------------------------------------
@pytest.fixture
def open_ui(review):  # noqa: F811
    """The loopback server as `mvboot serve` runs it by default: no token."""
    from app.ui.server import UIServer

    ui = UIServer(review["store"], "127.0.0.1", free_port(), prefetch=0).start()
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


class ForeignSite:
    """A second HTTP server on another port of 127.0.0.1 whose page opens the UI's WebSocket and records what it
    gets in `window.events`."""

    def __init__(self, ui_port: int):
        import viser

        page = (f"<!doctype html><title>foreign</title><script>window.events = [];"
                f"const ws = new WebSocket('ws://127.0.0.1:{ui_port}/', ['viser-v{viser.__version__}']);"
                "ws.onopen = () => events.push('open'); ws.onmessage = () => events.push('message');"
                "ws.onerror = () => events.push('error'); ws.onclose = () => events.push('close');"
                "</script>").encode()

        class Page(http.server.BaseHTTPRequestHandler):
            def do_GET(self):  # noqa: N802 - http.server's name
                self.send_response(200)
                self.send_header("Content-Type", "text/html")
                self.send_header("Content-Length", str(len(page)))
                self.end_headers()
                self.wfile.write(page)

            def log_message(self, *args):
                pass

        self.httpd = http.server.ThreadingHTTPServer(("127.0.0.1", 0), Page)
        self.port = self.httpd.server_address[1]
        threading.Thread(target=self.httpd.serve_forever, daemon=True).start()

    def visit(self, ctx, name: str = "localhost") -> list[str]:
        """Open the page as http://NAME:PORT/ in `ctx`; the events of its WebSocket once it closed or got data."""
        page = ctx.new_page()
        page.goto(f"http://{name}:{self.port}/")
        page.wait_for_function("window.events.includes('close') || window.events.includes('message')",
                               timeout=20_000)
        page.wait_for_timeout(1000)  # a client that got in is built by now
        return page.evaluate("window.events")

    def close(self) -> None:
        self.httpd.shutdown()
        self.httpd.server_close()


@pytest.fixture
def foreign():
    sites = []

    def make(ui_port: int) -> ForeignSite:
        sites.append(ForeignSite(ui_port))
        return sites[-1]

    yield make
    for s in sites:
        s.close()


# -- 1. no Origin or Host check on the loopback server without a token ----------------------------------------------
def test_a_page_from_another_origin_cannot_open_the_review(browser, open_ui, review, foreign):  # noqa: F811
    site = foreign(open_ui.server.get_port())
    ctx = browser.new_context()
    try:
        events = site.visit(ctx, "localhost")
    finally:
        ctx.close()
    assert "open" not in events and "message" not in events, events
    assert open_ui.clients == {} and open_ui.server.get_clients() == {}
    assert not any(c.lease_reviewer for c in review["store"].candidates(review["round_index"]))  # nothing was claimed
    ok_ctx, ok_page = open_page(browser, open_ui.url)  # the UI's own page still works
    ok_ctx.close()


def test_forged_host_and_origin_are_refused_in_one_line(open_ui):
    port = open_ui.server.get_port()
    for host in (f"127.0.0.1:{port}", f"localhost:{port}", f"[::1]:{port}", f"LOCALHOST:{port}"):
        assert request(port, host)[0] == 200, host
    assert request(port, f"127.0.0.1:{port}", origin=f"http://127.0.0.1:{port}", upgrade=True)[0] == 101
    assert request(port, f"localhost:{port}", origin=f"http://localhost:{port}", upgrade=True)[0] == 101
    refused = [(f"evil.example:{port}", None), ("evil.example", None), (f"127.0.0.1:{port + 1}", None),
               ("127.0.0.1", None), (None, None), (f"evil@127.0.0.1:{port}", None),
               (f"127.0.0.1:{port}", "http://localhost:8698"), (f"127.0.0.1:{port}", f"http://evil.example:{port}"),
               (f"127.0.0.1:{port}", "null"), (f"127.0.0.1:{port}", f"https://127.0.0.1:{port}"),
               (f"127.0.0.1:{port}", f"http://localhost:{port}")]  # a page must talk to the address it came from
    for host, origin in refused:
        for upgrade in (False, True):
            status, body = request(port, host, origin, upgrade)
            assert status == 403, (host, origin, upgrade, status)
            text = body.decode()
            assert text.startswith("mvboot: refused") and text.count("\n") == 1, text
    assert open_ui.server.get_clients() == {}


# -- 2. --require-token: the cookie travels to every port of the host -----------------------------------------------
def test_the_token_cookie_does_not_let_another_port_in(browser, review, foreign):  # noqa: F811
    from app.ui.server import UIServer

    ui = UIServer(review["store"], "127.0.0.1", free_port(), access=Access({SHARED: None}), prefetch=0).start()
    site = foreign(ui.server.get_port())
    ctx = browser.new_context()
    try:
        page = ctx.new_page()
        page.goto(f"{ui.url}?token={SHARED}")  # the reviewer's tab: the token becomes a cookie
        page.get_by_text("Who is reviewing?").wait_for(timeout=30_000)
        assert len(ui.server.get_clients()) == 1
        events = site.visit(ctx, "127.0.0.1")  # same host, another port: same site, so the cookie goes along
        assert "open" not in events and "message" not in events, events
        assert len(ui.server.get_clients()) == 1
    finally:
        ctx.close()
        ui.stop()


# -- 3. a job's error text reaches every browser's markdown ---------------------------------------------------------
def test_job_summary_escapes_the_error_for_markdown_and_html():
    from app.ui.retrain import JobState

    st = JobState(kind="retrain", started=1.0, finished=2.0,
                  error=f"NotADirectoryError: [Errno 20] Not a directory: '/srv/{PAYLOAD}'")
    text = st.summary()
    assert text.startswith("**retrain failed** (the previous model stays active): ")
    shown = text.split(": ", 1)[1]
    assert "<" not in shown and ">" not in shown  # no tag survives
    assert all(shown[i - 1] == "\\" for i, ch in enumerate(shown) if ch == "`")  # no backtick opens or ends a span
    assert "&lt;iframe id=pwn srcdoc=pwned&gt;" in shown


def test_a_failed_retrain_shows_its_error_as_text(browser, review, tmp_path):  # noqa: F811
    from app.loop.models_home import MODELS_DIR_KEY
    from app.ui.server import UIServer
    from db.models import Meta

    store = review["store"]
    for cid in review["candidates"][:4]:
        store.add_verdict(cid, "t", "accept")
    blocker = tmp_path / "blocker"
    blocker.write_text("a file where the models folder's parent should be")
    with store.session(write=True) as s:  # the store's models_dir (as another machine set it): not a folder here
        s.merge(Meta(key=MODELS_DIR_KEY, value=str(blocker / PAYLOAD)))
    ui = UIServer(store, "127.0.0.1", free_port(), prefetch=0).start()
    ctx, page = open_page(browser, ui.url)
    try:
        page.get_by_role("button", name="Retrain: finish round, train next detector").click()
        page.get_by_text("retrain failed").wait_for(timeout=60_000)
        assert PAYLOAD in (ui.app.jobs.state.error or "")  # the job failed on the path, and says so
        page.wait_for_timeout(500)
        assert page.locator("iframe").count() == 0 and page.locator("#pwn").count() == 0
        assert "<iframe id=pwn srcdoc=pwned>" in page.inner_text("body")  # shown as the text it is
    finally:
        ctx.close()
        ui.stop()


# -- 4. the Ray instance `--ray auto` starts -------------------------------------------------------------------------
def _tree(root: int) -> set[int]:
    """`root` and its descendants (from /proc)."""
    parents: dict[int, int] = {}
    for d in os.listdir("/proc"):
        if d.isdigit():
            try:
                stat = Path(f"/proc/{d}/stat").read_text()
            except OSError:
                continue
            parents[int(d)] = int(stat.rsplit(")", 1)[1].split()[1])
    tree, grew = {root}, True
    while grew:
        more = {p for p, pp in parents.items() if pp in tree} - tree
        tree |= more
        grew = bool(more)
    return tree


def _listening(pids: set[int]) -> set[tuple[str, int]]:
    """(address, port) of every TCP socket in LISTEN state that one of `pids` holds."""
    inodes = set()
    for pid in pids:
        try:
            for fd in os.listdir(f"/proc/{pid}/fd"):
                target = os.readlink(f"/proc/{pid}/fd/{fd}")
                if target.startswith("socket:["):
                    inodes.add(target[8:-1])
        except OSError:
            continue
    found = set()
    for table in ("/proc/net/tcp", "/proc/net/tcp6"):
        for line in Path(table).read_text().splitlines()[1:]:
            f = line.split()
            if f[3] != "0A" or f[9] not in inodes:  # 0A: LISTEN
                continue
            hex_ip, hex_port = f[1].split(":")
            raw = bytes.fromhex(hex_ip)
            raw = b"".join(raw[i:i + 4][::-1] for i in range(0, len(raw), 4))  # /proc writes 32-bit words LE
            found.add((str(ipaddress.ip_address(raw)), int(hex_port, 16)))
    return found


def _loopback(addr: str) -> bool:
    ip = ipaddress.ip_address(addr)
    return ip.is_loopback or (ip.version == 6 and ip.ipv4_mapped is not None and ip.ipv4_mapped.is_loopback)


RAY_DRIVER = """
import json, sys
from app.cluster.ray_pool import connect
owned = connect("auto")
import ray
one = ray.get(ray.remote(lambda: 1).remote())  # workers start and answer on the loopback too
print(json.dumps({"owned": owned, "gcs": ray.get_runtime_context().gcs_address, "one": one}), flush=True)
sys.stdin.readline()
ray.shutdown()
"""


JOINER = """
import sys, ray
try:
    ray.init(address=sys.argv[1], log_to_driver=False)
except Exception as exc:
    print("REFUSED", type(exc).__name__)
else:
    print("JOINED")
"""


def test_ray_auto_starts_an_instance_reachable_from_this_machine_only(tmp_path):
    pytest.importorskip("ray")
    if not os.path.isdir("/proc/net"):
        pytest.skip("needs Linux /proc to list the listening sockets")
    env = {k: v for k, v in os.environ.items() if k != "RAY_ADDRESS"}
    proc = subprocess.Popen([sys.executable, "-c", RAY_DRIVER], cwd=ROOT, env=env, stdin=subprocess.PIPE,
                            stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    try:
        line = proc.stdout.readline()
        assert line, "the driver did not connect"
        info = json.loads(line)
        if not info["owned"]:
            pytest.skip("a Ray instance already runs on this machine; --ray auto joined it")
        assert info["one"] == 1
        time.sleep(1.0)
        listening = _listening(_tree(proc.pid))
        assert listening, "no listening socket found for the Ray processes"
        exposed = sorted(a for a in listening if not _loopback(a[0]))
        assert exposed == [], f"listening beyond the loopback: {exposed}"
        assert _loopback(info["gcs"].rsplit(":", 1)[0].strip("[]"))
        # a process of this machine without the instance's token (Ray's token authentication) is refused too
        (tmp_path / "home").mkdir()
        join = subprocess.run([sys.executable, "-c", JOINER, info["gcs"]], cwd=ROOT, capture_output=True, text=True,
                              timeout=120, env={**env, "HOME": str(tmp_path / "home")})
        assert join.stdout.startswith("REFUSED"), join.stdout + join.stderr[-2000:]
    finally:
        proc.stdin.write("\n")
        proc.stdin.close()
        try:
            proc.wait(60)
        except subprocess.TimeoutExpired:
            proc.kill()


def test_ray_auto_joins_a_running_instance_unchanged(monkeypatch):
    """`--ray auto` with an instance already running on this machine (`ray start --head`) joins it as Ray would;
    the loopback settings are only for an instance mvboot starts itself (a fake `ray` records the calls)."""
    import types

    from app.cluster import ray_pool

    calls = []
    services = types.SimpleNamespace(canonicalize_bootstrap_address=lambda addr, temp_dir=None: "10.0.0.7:6379")
    fake = types.SimpleNamespace(is_initialized=lambda: False, init=lambda **kw: calls.append(kw),
                                 _private=types.SimpleNamespace(services=services))
    monkeypatch.setattr(ray_pool, "import_ray", lambda: fake)
    assert ray_pool.connect("auto") is True
    assert calls == [{"include_dashboard": False}]


def test_ray_auto_starts_its_own_instance_on_the_loopback(monkeypatch):
    """No instance running: Ray is started for this command with its node on 127.0.0.1 (Ray's single-machine mode
    keeps that address instead of swapping in the machine's network one) and no dashboard."""
    import types

    from app.cluster import ray_pool

    calls = []
    constants = types.SimpleNamespace(ENABLE_RAY_CLUSTER=True)
    services = types.SimpleNamespace(canonicalize_bootstrap_address=lambda addr, temp_dir=None: None)

    def init(**kw):
        calls.append((kw, constants.ENABLE_RAY_CLUSTER, os.environ.get("RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER")))

    fake = types.SimpleNamespace(is_initialized=lambda: False, init=init,
                                 _private=types.SimpleNamespace(services=services, ray_constants=constants))
    monkeypatch.setattr(ray_pool, "import_ray", lambda: fake)
    monkeypatch.delenv("RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER", raising=False)
    assert ray_pool.connect("auto") is True
    assert calls == [({"address": "local", "include_dashboard": False, "_node_ip_address": "127.0.0.1"}, False, "0")]
    assert constants.ENABLE_RAY_CLUSTER is True and "RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER" not in os.environ


def test_bound_to_every_interface_ip_addresses_and_the_machine_name_pass_other_names_do_not():
    from websockets.datastructures import Headers
    from websockets.http11 import Request

    from app.ui.access import WILDCARD_HOSTS, foreign_reason, served_names

    def reason(bind: str, host: str, origin: str | None = None) -> str | None:
        headers = Headers(Host=host, **({"Origin": origin} if origin else {}))
        return foreign_reason(Request("/", headers), served_names(bind), 8080, bind in WILDCARD_HOSTS)

    me = socket.gethostname().lower()
    for host in ("192.168.1.20:8080", f"{me}:8080", "[fe80::1]:8080", "127.0.0.1:8080"):
        assert reason("0.0.0.0", host, f"http://{host}") is None, host
    assert reason("0.0.0.0", "rebound.example:8080") and reason("0.0.0.0", "192.168.1.20:8081")
    assert reason("0.0.0.0", "192.168.1.20:8080", "http://192.168.1.21:8080")  # a page of another machine
    assert reason("lab.example.org", "lab.example.org:8080") is None
    assert reason("lab.example.org", "192.168.1.20:8080")  # a named --host: only its name and the loopback
