"""Reading a JSON file the project was given, with one line naming the file and the problem."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any


def read_json(path: str | Path, error: type[Exception] = ValueError, what: str = "valid JSON") -> Any:
    """The JSON document at `path`; `error` naming the file where it is missing, unreadable, not `what` (bad JSON
    or not UTF-8) or nested too deeply to parse."""
    try:
        return json.loads(Path(path).read_text())
    except FileNotFoundError:
        raise error(f"{path}: file not found") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise error(f"{path}: not {what}: {exc}") from None
    except RecursionError:
        raise error(f"{path}: JSON nested too deeply to read") from None
    except OSError as exc:
        raise error(f"{path}: cannot read: {exc}") from None
