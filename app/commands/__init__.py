"""Subcommand modules: each defines `register(subparsers)` and sets `func` on its parsers."""
