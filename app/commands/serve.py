"""`mvboot serve --db PATH [--host 127.0.0.1] [--port 8080] [--token T | --tokens FILE] [--require-token]`: the
browser UI (verify, annotate, retrain, dashboard). Beyond loopback a browser must present an access token."""

from __future__ import annotations

import time


def register(subparsers) -> None:
    from app.commands.common import EPOCHS, PORT, SECONDS, add_db_argument, number
    from app.ui.access import add_access_arguments
    from db.store import LEASE_SECONDS

    p = subparsers.add_parser("serve", help="the browser UI: verify the queue, annotate T0, retrain, dashboard")
    add_db_argument(p)
    p.add_argument("--host", default="127.0.0.1",
                   help="interface to bind (default 127.0.0.1; any other address requires an access token)")
    p.add_argument("--port", type=PORT, default=8080)
    add_access_arguments(p)
    p.add_argument("--epochs", type=EPOCHS, default=4, help="training epochs of the Retrain button (default 4)")
    p.add_argument("--lease", type=SECONDS, default=LEASE_SECONDS,
                   help=f"seconds a claimed frame stays with its reviewer without a heartbeat; an open tab renews it "
                        f"every quarter of this, a closed one frees it at once (default {LEASE_SECONDS:g})")
    p.add_argument("--min-dwell", type=number(float, 0.0, 60.0, unit="s"), default=0.15,
                   help="ignore a verdict key sooner than this many seconds after a frame was sent (key repeat)")
    p.set_defaults(func=cmd_serve)


def finish_kwargs_for(store, epochs: int) -> dict:
    """Retrain settings: new models go to the store's models folder (app.loop.models_home), never into the shipped
    static/ folder; evaluate before/after on captures with 2D ground truth (synthetic), when there are any."""
    gt = [c["id"] for c in store.status()["captures"] if c.get("hands2d_gt")]
    kw: dict = {"epochs": int(epochs)}
    if gt:
        kw["eval_capture_ids"] = gt
    return kw


def serve(store, host: str, port: int, *, epochs: int = 4, lease: float | None = None, block: bool = True,
          access=None, **kw):
    """Start the UI. access: app.ui.access.Access; None means the rule for `host` (a generated token beyond
    loopback, none on loopback)."""
    from app.ui.access import access_for
    from app.ui.server import UIServer
    from db.store import LEASE_SECONDS

    if lease is None:
        lease = LEASE_SECONDS
    if not lease > 0:
        raise SystemExit(f"mvboot serve: --lease must be a positive number of seconds, got {lease}")
    if access is None:
        access = access_for(host)

    ui = UIServer(store, host, port, access=access, lease_seconds=lease,
                  finish_kwargs=finish_kwargs_for(store, epochs), **kw).start()
    print(f"mvboot UI at {ui.url_to_open}  (Ctrl+C to stop)", flush=True)
    if host in ("0.0.0.0", "::"):  # bound to every interface: the address other machines use
        import socket

        print(f"  from other machines: {ui.url_to_open.replace('127.0.0.1', socket.gethostname(), 1)}", flush=True)
    if access is not None and access.shared_token is None:
        print(f"  each reviewer opens {ui.url}?token=<their token from the tokens file>", flush=True)
    if not block:
        return ui
    try:
        while True:
            time.sleep(3600)
    except KeyboardInterrupt:
        ui.stop()
    return ui


def cmd_serve(args) -> int:
    from app.commands.common import open_store
    from app.ui.access import access_from_args

    access = access_from_args(args, args.host)  # a bad tokens file: one line before the store is opened
    store = open_store(args, create=False)
    serve(store, args.host, args.port, epochs=args.epochs, lease=args.lease, min_dwell_s=args.min_dwell,
          access=access)
    return 0
