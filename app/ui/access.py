"""Who may connect to a viser UI: access tokens checked in the opening handshake, before anything is sent.

viser serves its page and its WebSocket from one `websockets` server whose `process_request` hook sees every HTTP
request and every WebSocket upgrade first. `start_viser` wraps that hook with a token check: a request without a
valid token gets 401 (no token) or 403 (a wrong one), so neither the page, its assets, the GUI state nor any image
reaches it. The browser presents the token once in the URL (`?token=…`); the page's response sets it as an HttpOnly
cookie, which the browser then sends with the page's WebSocket upgrade and every reload.

A token either names its reviewer (a tokens file, one `name token` per line: the name is stored with that person's
verdicts) or is shared (`--token`, or one generated when serving beyond loopback): a shared token identifies nobody,
so the UI asks each browser for the reviewer's name once (app.ui.server.LoginForm).

Before the token, every request's Host and Origin are checked (`same_origin`), with or without tokens: a browser
lets any site's page open a WebSocket to 127.0.0.1 (and sends the cookie along when that page is on another port of
the same host), and a rebound DNS name reaches it with its own name in Host. Only the names this server answers to,
on its own port, get through, and a page only talks to the address it was loaded from.
"""

from __future__ import annotations

import hmac
import ipaddress
import re
import secrets
import socket
import sys
import threading
from contextlib import contextmanager
from dataclasses import dataclass, field
from http import HTTPStatus
from http.cookies import CookieError, SimpleCookie
from pathlib import Path
from urllib.parse import parse_qs, parse_qsl, urlencode, urlsplit

MIN_TOKEN_CHARS = 16
NAME_RE = re.compile(r"[A-Za-z0-9][A-Za-z0-9._@-]{0,63}")
TOKEN_RE = re.compile(r"[A-Za-z0-9._~+/=-]+")  # no ';', ',', quotes or spaces: it travels in a cookie and a URL
COOKIE_PREFIX = "mvboot_token_"
REFUSED_TEXT = "mvboot: this UI needs an access token: open the URL with ?token=... that the server printed\n"
WRONG_TEXT = "mvboot: wrong access token\n"
LOOPBACK_NAMES = frozenset({"127.0.0.1", "localhost", "::1"})
WILDCARD_HOSTS = frozenset({"0.0.0.0", "::", ""})
HOST_RE = re.compile(r"(\[[0-9A-Fa-f:.]+\]|[A-Za-z0-9.-]+)(?::([0-9]{1,5}))?")  # a Host header: name[:port] only


def is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


@dataclass(frozen=True)
class Access:
    """The tokens a server accepts: token -> reviewer name (None: a shared token that names nobody)."""

    names: dict[str, str | None] = field(repr=False)
    generated: bool = False

    def lookup(self, token: str | None) -> tuple[bool, str | None]:
        """(accepted, reviewer name). Compares against every token in constant time, so timing tells nothing."""
        if not token:
            return False, None
        found, name = False, None
        for known, who in self.names.items():
            if hmac.compare_digest(known.encode(), token.encode()):
                found, name = True, who
        return found, name

    @property
    def shared_token(self) -> str | None:
        """The one shared token (to print with the URL), or None for a tokens file."""
        if len(self.names) == 1:
            token, name = next(iter(self.names.items()))
            return token if name is None else None
        return None


def check_token(token: str, where: str) -> str:
    if len(token) < MIN_TOKEN_CHARS:
        raise ValueError(f"{where}: token too short ({len(token)} characters; at least {MIN_TOKEN_CHARS})")
    if not TOKEN_RE.fullmatch(token):
        raise ValueError(f"{where}: token has characters other than letters, digits and ._~+/=-")
    return token


def read_tokens_file(path: str | Path) -> dict[str, str]:
    """`name token` per line ('#' comments and blank lines ignored) -> {token: name}. Bad input: one line naming the
    file, the line and the problem."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise FileNotFoundError(f"{path}: no such tokens file") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ValueError(f"{path}: cannot read the tokens file ({exc})") from None
    names: dict[str, str] = {}
    seen: dict[str, int] = {}
    for n, raw in enumerate(text.splitlines(), start=1):
        line = raw.split("#", 1)[0].strip()
        if not line:
            continue
        where = f"{path}, line {n}"
        parts = line.split()
        if len(parts) != 2:
            raise ValueError(f"{where}: expected 'name token', got {len(parts)} field(s)")
        name, token = parts
        if not NAME_RE.fullmatch(name):
            raise ValueError(f"{where}: reviewer name {name[:70]!r} must be 1-64 letters, digits or ._@- "
                             "(starting with a letter or digit)")
        check_token(token, where)
        if name in seen:
            raise ValueError(f"{where}: reviewer {name!r} already has a token on line {seen[name]}")
        if token in names:
            raise ValueError(f"{where}: same token as reviewer {names[token]!r}")
        seen[name] = n
        names[token] = name
    if not names:
        raise ValueError(f"{path}: no 'name token' lines in the tokens file")
    return names


HOSTNAME_RE = re.compile(r"(?=.{1,253}$)([A-Za-z0-9]([A-Za-z0-9-]{0,61}[A-Za-z0-9])?)(\.[A-Za-z0-9]([A-Za-z0-9-]{0,61}"
                         r"[A-Za-z0-9])?)*")


def check_host(host: str) -> str:
    """`host` if a server can bind it: an IP address, or a host name this machine resolves (within 3 s); else
    ValueError in one line naming --host (a bad address must not leave the server hanging on its bind)."""
    if host in WILDCARD_HOSTS or _is_ip(_bare(host)):
        return host
    if not HOSTNAME_RE.fullmatch(host) or all(part.isdigit() for part in host.split(".")):
        raise ValueError(f"--host {host!r}: not an IP address or a host name")
    found: list = []
    t = threading.Thread(target=lambda: found.append(_resolves(host)), daemon=True)
    t.start()
    t.join(3.0)
    if not found or not found[0]:
        raise ValueError(f"--host {host!r}: this machine cannot resolve that name to an address to bind")
    return host


def _resolves(host: str) -> bool:
    try:
        return bool(socket.getaddrinfo(host, None))
    except OSError:
        return False


def browser_host(host: str) -> str:
    """The host part of a URL a browser on this machine opens for a server bound to `host`: the loopback for the
    wildcards (an IPv6 one gets the IPv6 loopback), brackets around IPv6 addresses."""
    if host == "0.0.0.0" or host == "":
        return "127.0.0.1"
    if host == "::":
        return "[::1]"
    return f"[{host}]" if ":" in host and not host.startswith("[") else host


def access_for(host: str, *, token: str | None = None, tokens_file: str | Path | None = None,
               require: bool = False) -> Access | None:
    """The access rule for a server on `host`: a tokens file, a given token, or a generated one beyond loopback
    (or with `require`); None (no token) on loopback unless one is given. ValueError for a --host no server can
    bind (`check_host`)."""
    check_host(host)
    if token and tokens_file:
        raise ValueError("--token and --tokens: give one of them (a tokens file names each reviewer)")
    if tokens_file:
        return Access(read_tokens_file(tokens_file))
    if token:
        return Access({check_token(token, "--token"): None})
    if require or not is_loopback(host):
        return Access({secrets.token_urlsafe(24): None}, generated=True)
    return None


# -- the handshake --------------------------------------------------------------------------------------------------
def cookie_name(request) -> str:
    """One cookie per port: browsers share cookies between the ports of a host, servers must not share tokens."""
    host = request.headers.get("Host", "")
    port = host.rsplit(":", 1)[1] if ":" in host and not host.endswith("]") else "80"
    return COOKIE_PREFIX + (port if port.isdigit() else "80")


def presented_token(request) -> tuple[str | None, bool]:
    """(token, came in the URL): `?token=` first, then the cookie, then `Authorization: Bearer`."""
    query = parse_qs(urlsplit(request.path).query)
    if query.get("token"):
        return query["token"][0], True
    raw = request.headers.get("Cookie")
    if raw:
        jar = SimpleCookie()
        try:
            jar.load(raw)
        except CookieError:
            jar = SimpleCookie()
        morsel = jar.get(cookie_name(request))
        if morsel is not None and morsel.value:
            return morsel.value, False
    auth = request.headers.get("Authorization", "")
    if auth.lower().startswith("bearer "):
        return auth[7:].strip(), False
    return None, False


# -- Host and Origin -------------------------------------------------------------------------------------------------
def _bare(name: str) -> str:
    return name[1:-1] if name.startswith("[") and name.endswith("]") else name


def served_names(host: str) -> frozenset[str]:
    """The host names (lower case, IPv6 without brackets) a browser may use for a server bound to `host`: the
    loopback names and `host` itself; bound to every interface, also this machine's own names (`serve` prints one)."""
    names = set(LOOPBACK_NAMES)
    if host in WILDCARD_HOSTS:
        names |= {socket.gethostname().lower(), socket.getfqdn().lower()}
    else:
        names.add(_bare(host.lower()))
    return frozenset(names)


def _is_ip(name: str) -> bool:
    try:
        ipaddress.ip_address(name)
        return True
    except ValueError:
        return False


def _address(host_header: str) -> tuple[str, int] | None:
    """(name, port) of a Host header value (lower case, IPv6 without brackets; port 80 when absent), or None."""
    m = HOST_RE.fullmatch(host_header)
    return (_bare(m.group(1).lower()), int(m.group(2) or 80)) if m else None


def foreign_reason(request, names: frozenset[str], port: int, any_ip: bool) -> str | None:
    """Why a request is not for this server (one line), or None. Host must be one of `names` (or, with `any_ip`,
    an IP address: DNS rebinding always puts a name there) with the server's own `port`; an Origin, when present,
    must be that same address (http://HOST): the page talks only to the address it was loaded from."""
    hosts = request.headers.get_all("Host")
    address = _address(hosts[0]) if len(hosts) == 1 else None
    if address is None or address[1] != port or not (address[0] in names or (any_ip and _is_ip(address[0]))):
        shown = repr(hosts[0][:80]) if len(hosts) == 1 else f"({len(hosts)} Host headers)"
        return f"mvboot: refused: Host {shown} is not this UI's address\n"
    origins = request.headers.get_all("Origin")
    if origins:
        scheme, _, rest = origins[0].partition("://")
        if len(origins) > 1 or scheme.lower() != "http" or _address(rest) != address:
            return f"mvboot: refused: a page from {origins[0][:80]!r} may not use this UI\n"
    return None


def same_origin(host: str, inner):
    """`process_request` that refuses (403, one line) a request whose Host or Origin is not this server's, else
    hands it to `inner` (the token check, or viser's own hook)."""
    names, any_ip = served_names(host), host in WILDCARD_HOSTS

    def process_request(connection, request):
        reason = foreign_reason(request, names, connection.local_address[1], any_ip)
        if reason is not None:
            return connection.respond(HTTPStatus.FORBIDDEN, reason)
        return inner(connection, request) if inner is not None else None

    return process_request


# -- tokens ----------------------------------------------------------------------------------------------------------
def without_token(path: str) -> str:
    """A request path with its `token` query parameter removed (the others kept, in order)."""
    parts = urlsplit(path)
    query = [(k, v) for k, v in parse_qsl(parts.query, keep_blank_values=True) if k != "token"]
    return (parts.path or "/") + (f"?{urlencode(query)}" if query else "")


def gate(access: Access, inner):
    """`process_request` that refuses a request without a valid token, else hands it to viser's own hook (which
    serves the page and its assets, or lets a WebSocket upgrade through). A token given in a page's URL becomes a
    cookie, and the browser is sent to the same address without it (303)."""

    def process_request(connection, request):
        token, in_url = presented_token(request)
        ok, _ = access.lookup(token)
        if not ok:
            if token is None:
                return connection.respond(HTTPStatus.UNAUTHORIZED, REFUSED_TEXT)
            return connection.respond(HTTPStatus.FORBIDDEN, WRONG_TEXT)
        cookie = f"{cookie_name(request)}={token}; Path=/; HttpOnly; SameSite=Strict"
        if in_url and request.headers.get("Upgrade", "").lower() != "websocket":
            # The page itself: keep the token as a cookie and send the browser to the same address without it, so
            # the token leaves the address bar (and the history, and what a screen share shows).
            response = connection.respond(HTTPStatus.SEE_OTHER, "")
            response.headers["Location"] = without_token(request.path)
            response.headers["Set-Cookie"] = cookie
            return response
        response = inner(connection, request) if inner is not None else None
        if response is not None and in_url:
            response.headers["Set-Cookie"] = cookie
        return response

    return process_request


_SERVE_PATCH = threading.Lock()


@contextmanager
def _gated_serve(host: str, access: Access | None):
    """While viser binds its server (its constructor waits until it is listening), every
    `websockets.asyncio.server.serve` gets the Host/Origin check and the token check (with `access`) in front of
    its `process_request`. Yields a list that records each server the checks were put in front of, so a viser that
    binds some other way is caught."""
    import websockets.asyncio.server as wss

    original = wss.serve
    gated: list[bool] = []

    class GatedServe(original):  # type: ignore[misc, valid-type]
        def __init__(self, handler, *args, process_request=None, **kwargs):
            gated.append(True)
            checked = gate(access, process_request) if access is not None else process_request
            super().__init__(handler, *args, process_request=same_origin(host, checked), **kwargs)

    with _SERVE_PATCH:
        wss.serve = GatedServe
        try:
            yield gated
        finally:
            wss.serve = original


def start_viser(host: str, port: int, access: Access | None):
    """A running `viser.ViserServer` on host:port that answers only requests for its own address (Host, Origin);
    with `access`, nothing is served without a valid token (fails closed: if the checks could not be put in front
    of viser's server, it is stopped and this raises)."""
    import viser

    with _gated_serve(host, access) as gated:
        server = viser.ViserServer(host=host, port=port, verbose=False)
    if not gated:
        server.stop()
        raise RuntimeError("viser did not start through websockets.asyncio.server.serve, so the Host/Origin check "
                           "and the access token cannot be enforced; refusing to serve (pin viser 1.1.x)")
    return server


def handshake_request(server, client_id: int):
    """The opening-handshake request of a connected viser client (its URL and headers), or None."""
    live = getattr(getattr(server, "_websock_server", None), "_live_connections", None) or {}
    conn = live.get(client_id)
    return getattr(conn, "request", None)


def reviewer_of(access: Access | None, server, client_id: int) -> str | None:
    """The reviewer name the client's token carries (tokens file), or None (no token, or a shared one)."""
    if access is None:
        return None
    request = handshake_request(server, client_id)
    if request is None:
        print(f"warning: client {client_id}: its handshake is not visible; it gets a per-browser reviewer id",
              file=sys.stderr)
        return None
    ok, name = access.lookup(presented_token(request)[0])
    return name if ok else None


def url_with_token(url: str, access: Access | None) -> str:
    """The URL to print: with the shared token in it; a tokens file's tokens are never printed."""
    token = access.shared_token if access is not None else None
    return f"{url}?token={token}" if token else url


def _token_arg(value: str) -> str:
    import argparse

    try:
        return check_token(value, "the given token")
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def _tokens_file_arg(value: str) -> str:
    """Checked when the command line is parsed, so a bad file stops a command before any work."""
    import argparse

    try:
        read_tokens_file(value)
    except (ValueError, FileNotFoundError) as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None
    return value


def add_access_arguments(p) -> None:
    p.add_argument("--token", type=_token_arg, default=None,
                   help="access token the browser must present (?token=...); default: none on loopback, "
                        "a generated one (printed with the URL) on any other address")
    p.add_argument("--tokens", type=_tokens_file_arg, default=None, metavar="FILE",
                   help="tokens file for a lab: one 'name token' line per reviewer; the name goes with their "
                        "verdicts")
    p.add_argument("--require-token", action="store_true",
                   help="require a token on loopback too (generated unless --token/--tokens)")


def access_from_args(args, host: str) -> Access | None:
    return access_for(host, token=getattr(args, "token", None), tokens_file=getattr(args, "tokens", None),
                      require=getattr(args, "require_token", False))
