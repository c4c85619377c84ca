"""`mvboot export coco --out DIR [--crops]`, `mvboot export openpose --model M [--capture ID] --out DIR`, and
`mvboot import coco FILE` (added to the `import` group by app/cli.py through `register_import`).
Formats: docs/formats.md."""

from __future__ import annotations

import argparse
import json
import sys

from app.commands.common import add_db_argument, loop_errors, open_store
from app.loop.common import PipelineError, pick_capture


def register(subparsers) -> None:
    p = subparsers.add_parser("export", help="export training labels (COCO) or detections (OpenPose)")
    sub = p.add_subparsers(dest="export_kind", metavar="FORMAT", required=True)
    q = sub.add_parser("coco", help="training labels (T0 and bootstrap rounds) as COCO keypoints JSON")
    add_db_argument(q)
    q.add_argument("--out", required=True, metavar="DIR", help="writes DIR/annotations.json (and DIR/images/)")
    q.add_argument("--crops", action="store_true", help="write hand crops and give keypoints in crop pixels")
    q.add_argument("--crop-size", type=int, default=256, help="crop side in px (0: native size)")
    q.add_argument("--rounds", default=None, help="bootstrap label rounds, comma-separated (default: all)")
    q.add_argument("--no-manual", action="store_true", help="leave the T0 manual labels out")
    q.add_argument("--capture", type=int, action="append", default=None, help="only these captures (repeat)")
    q.set_defaults(func=cmd_export_coco)
    q = sub.add_parser("openpose", help="a model's stored detections as OpenPose JSON, one folder per camera")
    add_db_argument(q)
    q.add_argument("--model", required=True, help="model id, name or checkpoint path")
    q.add_argument("--capture", type=int, default=None, help="capture id (default: the only multiview capture)")
    q.add_argument("--out", required=True, metavar="DIR")
    q.set_defaults(func=cmd_export_openpose)


def register_import(sub) -> None:
    q = sub.add_parser("coco", help="a COCO keypoints file (21-keypoint hands) as T0 manual labels")
    q.add_argument("file", metavar="FILE")
    q.add_argument("--images", default=None, metavar="DIR", help="folder the file names are relative to "
                   "(default: the file's folder)")
    q.add_argument("--created-by", default="import")
    add_db_argument(q)
    q.set_defaults(func=cmd_import_coco)


def cmd_export_coco(args: argparse.Namespace) -> int:
    from db.coco import export_training_coco

    store = open_store(args, create=False)
    rounds = None if args.rounds is None else [int(r) for r in args.rounds.split(",") if r.strip()]
    r = export_training_coco(store, args.out, rounds=rounds, manual=not args.no_manual, crops=args.crops,
                             crop_size=args.crop_size or None, capture_ids=args.capture)
    print(f"wrote {r['path']}: {r['annotations']} annotations on {r['images']} images "
          f"(rounds {r['rounds'] or 'none'}{', T0' if not args.no_manual else ''}; {r['skipped']} skipped)")
    return 0


def cmd_export_openpose(args: argparse.Namespace) -> int:
    from app.loop.detectors import resolve_model
    from db.coco import export_detections_openpose

    with open_store(args, create=False) as store, loop_errors():
        try:
            model = resolve_model(store, args.model)
        except PipelineError as exc:
            raise PipelineError(f"--model {args.model}: {exc}") from None
        r = export_detections_openpose(store, model.id, pick_capture(store, args.capture), args.out)
    print(json.dumps(r) if not sys.stdout.isatty() else
          f"wrote {r['files']} OpenPose files ({r['detections']} detections) under {r['path']}")
    return 0


def cmd_import_coco(args: argparse.Namespace) -> int:
    from db.coco import import_coco

    store = open_store(args, create=True)  # an import may create the store, as `import panoptic` does
    print(import_coco(store, args.file, images_dir=args.images, created_by=args.created_by,
                      warn=lambda m: print(f"warning: {m}", file=sys.stderr)))
    return 0
