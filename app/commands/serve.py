"""`mvboot serve --db PATH [--host 127.0.0.1] [--port 8080] [--token T | --tokens FILE] [--require-token]`: the
browser UI (verify, annotate, retrain, dashboard). Beyond loopback a browser must present an access token."""

from __future__ import annotations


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


def cmd_serve(args) -> int:
    import sys

    from app.commands.common import open_store
    from app.ui.access import access_from_args
    from app.ui.launch import serve

    access = access_from_args(args, args.host)  # a bad tokens file: one line before the store is opened
    store = open_store(args, create=False, read_only_if_not_writable=True)
    if store.read_only:
        print(f"mvboot serve: {store.path} cannot be written by this process: serving it read-only (browse the "
              "queue and the Dashboard; verdicts, labels and training are off)", file=sys.stderr)
    serve(store, args.host, args.port, epochs=args.epochs, lease=args.lease, min_dwell_s=args.min_dwell,
          access=access)
    return 0
