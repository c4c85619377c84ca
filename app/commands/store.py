"""`mvboot init [--models-dir DIR]`, `mvboot import panoptic DIR`, `mvboot import singles DIR`, `mvboot status`."""

from __future__ import annotations

import argparse
import json
import sys
from typing import Any

from app.commands.common import TqdmProgress, add_db_argument, loop_errors, open_store
from app.loop.models_home import set_models_dir, stored_models_dir
from db.store import resolve_url


def register(subparsers) -> None:
    p = subparsers.add_parser("init", help="create the database (or check an existing one)")
    add_db_argument(p)
    p.add_argument("--models-dir", metavar="DIR", default=None,
                   help="folder for the store's trained checkpoints (a folder every machine that opens the store "
                        "reaches; default models/ beside a SQLite store)")
    p.set_defaults(func=cmd_init)

    p = subparsers.add_parser("status", help="counts per capture, model, round and label source")
    p.add_argument("--json", action="store_true", help="print JSON instead of tables")
    add_db_argument(p)
    p.set_defaults(func=cmd_status)


def register_import(sub) -> None:
    """`mvboot import panoptic DIR` and `mvboot import singles DIR` (the `import` group is made by app/cli.py)."""
    q = sub.add_parser("panoptic", help="a CMU Panoptic directory (or a synthetic capture in that layout)")
    q.add_argument("directory", metavar="DIR")
    q.add_argument("--frames", metavar="START:STOP[:STEP]", default=None,
                   help="only these frame numbers (Python range, STOP exclusive)")
    q.add_argument("--no-progress", action="store_true", help="no progress bar")
    add_db_argument(q)
    q.set_defaults(func=cmd_import_panoptic)
    q = sub.add_parser("singles", help="single hand images with labels.json (the T0 'Render' set) as manual labels")
    q.add_argument("directory", metavar="DIR")
    q.add_argument("--created-by", default="import", help="recorded as the labels' creator")
    add_db_argument(q)
    q.set_defaults(func=cmd_import_singles)


def cmd_init(args: argparse.Namespace) -> int:
    with open_store(args, create=True) as store, loop_errors():
        if args.models_dir is not None:
            before = stored_models_dir(store)
            folder = set_models_dir(store, args.models_dir)
            if before is not None and before != folder:
                print(f"models folder changed from {before} to {folder} (checkpoints already trained stay where "
                      "they are)")
        print(f"database {store.url} ready (schema version {store.schema_version()}"
              + (f", journal {store.journal_mode()}" if store.engine.dialect.name == "sqlite" else "") + ")")
        folder = stored_models_dir(store)
        if folder is not None:
            print(f"models folder {folder}")
    return 0


def _parse_frames(text: str | None) -> range | None:
    if not text:
        return None
    try:
        parts = [int(x) for x in text.split(":")]
        if len(parts) not in (2, 3):
            raise ValueError
        return range(*parts)
    except ValueError:
        raise ValueError(f"--frames {text!r}: expected START:STOP or START:STOP:STEP") from None


def cmd_import_panoptic(args: argparse.Namespace) -> int:
    from db.panoptic import import_panoptic

    store = open_store(args, create=True)
    progress = TqdmProgress(not args.no_progress and sys.stderr.isatty())
    try:
        report = import_panoptic(store, args.directory, frames=_parse_frames(args.frames), progress=progress,
                                 warn=lambda m: print(f"warning: {m}", file=sys.stderr))
    finally:
        progress.close()
    print(report.summary())
    return 0


def cmd_import_singles(args: argparse.Namespace) -> int:
    from db.singles import import_singles

    store = open_store(args, create=True)
    report = import_singles(store, args.directory, created_by=args.created_by,
                            warn=lambda m: print(f"warning: {m}", file=sys.stderr))
    print(report)
    return 0


def _table(rows: list[list[Any]], header: list[str]) -> str:
    cells = [[str(h) for h in header]] + [["" if c is None else str(c) for c in r] for r in rows]
    widths = [max(len(r[i]) for r in cells) for i in range(len(header))]
    lines = ["  ".join(c.ljust(w) for c, w in zip(r, widths, strict=True)).rstrip() for r in cells]
    lines.insert(1, "  ".join("-" * w for w in widths))
    return "\n".join(lines)


def cmd_status(args: argparse.Namespace) -> int:
    url = resolve_url(args.db)
    with open_store(args) as store:
        st = store.status()
    if args.json:
        print(json.dumps(st, indent=1, default=str))
        return 0
    print(f"database {url} (schema version {st['schema_version']})\n")
    caps = st["captures"]
    print("captures")
    print(_table([[c["id"], c["name"], c["kind"], c["cameras"], c["frames"], c["images"],
                   ", ".join(f"{k} {v}" for k, v in sorted(c["images_by_status"].items())), c["hands3d"],
                   c["bodies3d"], c["hands2d_gt"]] for c in caps],
                 ["id", "name", "kind", "cameras", "frames", "images", "image status", "hands3d", "bodies", "gt2d"])
          if caps else "  (none)")
    print("\nmodels")
    print(_table([[m["id"], m["name"], m["architecture"], m["parent_id"], m["detections"],
                   json.dumps(m["metrics"])[:60]] for m in st["models"]],
                 ["id", "name", "architecture", "parent", "detections", "metrics"]) if st["models"] else "  (none)")
    print("\nrounds")
    print(_table([[r["index"], r["status"], r["model_in_id"], r["model_out_id"], r["triangulations"], r["passed"],
                   r["candidates"], ", ".join(f"{k} {v}" for k, v in sorted(r["by_decision"].items())), r["leased"],
                   r["labels"], json.dumps(r["metrics"])[:60]] for r in st["rounds"]],
                 ["round", "status", "model in", "model out", "triangulated", "passed", "candidates", "decisions",
                  "leased", "labels", "metrics"]) if st["rounds"] else "  (none)")
    from app.loop.validate import validation_summary

    for r in st["rounds"]:
        val = validation_summary(r["metrics"])
        if val:
            print(f"  round {r['index']} validation on held-out labels: {val}")
    print("\nlabels")
    print(_table([[lb["source"], "" if lb["round_index"] is None else lb["round_index"],
                   "superseded" if lb["superseded"] else "standing", lb["count"]] for lb in st["labels"]],
                 ["source", "round", "state", "count"]) if st["labels"] else "  (none)")
    return 0
