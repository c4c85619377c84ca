"""The `mvboot` command line.

Each module in `app.commands` adds its own subcommands through `register(subparsers)`, and its importers to the
`import` group through `register_import(import_subparsers)`, so features land without editing this file.
"""

from __future__ import annotations

import argparse
import importlib
import pkgutil
import sys

from app import commands
from db.store import DatabaseError


class OneLineParser(argparse.ArgumentParser):
    """argparse whose usage errors are one line on stderr (exit 2), naming the flag, the value and what is allowed;
    subcommand parsers inherit it."""

    def error(self, message: str):
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def build_parser() -> argparse.ArgumentParser:
    parser = OneLineParser(prog="mvboot", description="Multiview bootstrapping of hand keypoint detectors")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    modules = [importlib.import_module(f"app.commands.{info.name}")
               for info in sorted(pkgutil.iter_modules(commands.__path__), key=lambda m: m.name)]
    for module in modules:
        if hasattr(module, "register"):
            module.register(sub)
    group = sub.add_parser("import", help="import a capture or labels into the database")
    importers = group.add_subparsers(dest="import_kind", metavar="KIND", required=True)
    for module in modules:
        if hasattr(module, "register_import"):
            module.register_import(importers)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    try:
        return int(args.func(args) or 0)
    except (ValueError, FileNotFoundError, FileExistsError, PermissionError) as exc:
        # Bad input: one clear line, no traceback.
        print(f"mvboot {args.command}: error: {exc}", file=sys.stderr)
        return 1
    except DatabaseError as exc:  # a database fault the store did not foresee: still one line, not a traceback
        print(f"mvboot {args.command}: error: database: {' '.join(str(exc.orig).split())}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
