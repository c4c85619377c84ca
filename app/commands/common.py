"""What the command modules share: checked number types for flags, `--db` and `--models-dir`, opening the store,
the loop's errors as one line, and the progress bars (the one tqdm drawing of core.progress.Progress)."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Iterator
from contextlib import contextmanager

from app.loop.common import PipelineError
from core.params import Bound
from core.skeleton import HANDS
from db.store import DEFAULT_DB, ENV_VAR, Store, database_url, not_writable


def number(kind: type, lo: float | None = None, hi: float | None = None, *, lo_open: bool = False,
           hi_open: bool = False, unit: str = ""):
    """An argparse type for a finite int or float in a range: a value outside it is refused with one line
    ("argument --x: '-1': must be a finite number > 0") before the command runs."""
    return bound_type(Bound(kind, lo, hi, lo_open, hi_open, unit))


def bound_type(bound: Bound):
    def parse(text: str) -> int | float:
        try:
            return bound.parse(text)
        except ValueError as exc:
            raise argparse.ArgumentTypeError(str(exc)) from None

    parse.__name__ = bound.kind.__name__
    return parse


POSITIVE_INT = number(int, 1, 10**9)
COUNT = number(int, 0, 10**9)  # zero allowed
ID = number(int, 1, 2**62)  # a row id
ROUND = number(int, 0, 10**6)  # a round index
EPOCHS = number(int, 1, 100_000)
SEED = number(int, 0, 2**32 - 1)
PORT = number(int, 0, 65535)
THREADS = number(int, 1, 1024)
FRACTION = number(float, 0.0, 1.0)
SECONDS = number(float, 0.0, 10**7, lo_open=True, unit="s")
PIXELS = number(float, 0.0, 10**5, lo_open=True, unit="px")


def add_db_argument(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--db", metavar="PATH", default=None,
                        help=f"database file or SQLAlchemy URL (default: ${ENV_VAR}, else ./{DEFAULT_DB})")


def add_models_dir_argument(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--models-dir", metavar="DIR", default=None,
                        help="folder for trained checkpoints, recorded in the store on first use so every machine "
                             "finds the same models (default: the store's setting, else models/ beside a SQLite "
                             "store; required once for PostgreSQL)")


def open_store(args: argparse.Namespace, create: bool = False, read_only_if_not_writable: bool = False) -> Store:
    """The store named by --db; a missing one is an error naming `mvboot init` unless `create` (init, import).
    `read_only_if_not_writable`: an SQLite file (or folder) this process may not write is opened read-only."""
    db = getattr(args, "db", None)
    if read_only_if_not_writable:
        _, path = database_url(db)
        if path is not None and not_writable(path):
            return Store.open(db, create=False, read_only=True)
    return Store.open(db, create=create)


def parse_hands(text: str, flag: str = "--hands") -> tuple[str, ...]:
    """'right', 'left' or 'right,left' as a tuple (ValueError naming the flag otherwise)."""
    hands = tuple(h.strip() for h in text.split(",") if h.strip())
    if not hands or set(hands) - set(HANDS):
        raise ValueError(f"{flag} {text!r}: use right, left or right,left")
    return hands


@contextmanager
def loop_errors(progress: TqdmProgress | None = None) -> Iterator[None]:
    """The loop's PipelineError as bad input (the CLI prints one line); progress bars closed either way."""
    try:
        yield
    except PipelineError as exc:
        raise ValueError(str(exc)) from None
    finally:
        if progress is not None:
            progress.close()


class TqdmProgress:
    """progress(stage, done, total) drawn as one tqdm bar per stage on stderr (core.progress.Progress)."""

    def __init__(self, enabled: bool = True, leave: bool = False):
        self.enabled = enabled
        self.leave = leave
        self.bars: dict[str, object] = {}

    def __call__(self, stage: str, done: int, total: int) -> None:
        if not self.enabled:
            return
        from tqdm import tqdm

        bar = self.bars.get(stage)
        if bar is None or bar.total != total:
            if bar is not None:
                bar.close()
            bar = self.bars[stage] = tqdm(total=total, desc=stage, unit="it", leave=self.leave, file=sys.stderr,
                                          dynamic_ncols=True)
        bar.n = done
        bar.refresh()

    def close(self) -> None:
        for bar in self.bars.values():
            bar.close()
        self.bars.clear()
