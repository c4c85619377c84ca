"""Start the browser UI for a store and keep it running: what `mvboot serve` and `mvboot demo` share."""

from __future__ import annotations

import time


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
