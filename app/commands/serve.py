"""`mvboot serve --db PATH [--host 127.0.0.1] [--port 8080]`: the browser UI (verify, annotate, retrain, dashboard)."""

from __future__ import annotations

import time


def register(subparsers) -> None:
    from app.commands.store import EPOCHS, PORT, SECONDS, add_db_argument, number
    from db.store import LEASE_SECONDS

    p = subparsers.add_parser("serve", help="the browser UI: verify the queue, annotate T0, retrain, dashboard")
    add_db_argument(p)
    p.add_argument("--host", default="127.0.0.1",
                   help="interface to bind (default 127.0.0.1; 0.0.0.0 exposes the UI to the network)")
    p.add_argument("--port", type=PORT, default=8080)
    p.add_argument("--epochs", type=EPOCHS, default=4, help="training epochs of the Retrain button (default 4)")
    p.add_argument("--lease", type=SECONDS, default=LEASE_SECONDS,
                   help=f"seconds a claimed frame stays with its reviewer without a heartbeat; an open tab renews it "
                        f"every quarter of this, a closed one frees it at once (default {LEASE_SECONDS:g})")
    p.add_argument("--min-dwell", type=number(float, 0.0, 60.0, unit="s"), default=0.15,
                   help="ignore a verdict key sooner than this many seconds after a frame was sent (key repeat)")
    p.set_defaults(func=cmd_serve)


def finish_kwargs_for(store, epochs: int) -> dict:
    """Retrain settings: new models go next to the database (models/), never into the shipped static/ folder;
    evaluate before/after on captures with 2D ground truth (synthetic), when there are any."""
    from pathlib import Path

    gt = [c["id"] for c in store.status()["captures"] if c.get("hands2d_gt")]
    kw: dict = {"epochs": int(epochs)}
    if store.url.startswith("sqlite:///"):
        kw["out_dir"] = str(Path(store.url[len("sqlite:///"):]).parent / "models")
    if gt:
        kw["eval_capture_ids"] = gt
    return kw


def serve(store, host: str, port: int, *, epochs: int = 4, lease: float | None = None, block: bool = True, **kw):
    from app.ui.server import UIServer
    from db.store import LEASE_SECONDS

    if lease is None:
        lease = LEASE_SECONDS
    if not lease > 0:
        raise SystemExit(f"mvboot serve: --lease must be a positive number of seconds, got {lease}")

    ui = UIServer(store, host, port, lease_seconds=lease, finish_kwargs=finish_kwargs_for(store, epochs), **kw).start()
    print(f"mvboot UI at {ui.url}  (Ctrl+C to stop)", flush=True)
    if not block:
        return ui
    try:
        while True:
            time.sleep(3600)
    except KeyboardInterrupt:
        ui.stop()
    return ui


def cmd_serve(args) -> int:
    from app.commands.store import open_store

    store = open_store(args, create=False)
    serve(store, args.host, args.port, epochs=args.epochs, lease=args.lease, min_dwell_s=args.min_dwell)
    return 0
