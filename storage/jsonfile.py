"""Reading small JSON files with errors that name the file."""

from __future__ import annotations

import json
from pathlib import Path

__all__ = ["read_json"]


def read_json(path, error: type[Exception], what: str = "file"):
    """The parsed JSON of ``path``; ``error`` (an InputError subclass) names the file when it
    is missing or not valid JSON."""
    path = Path(path)
    if not path.is_file():
        raise error(f"{path}: (file) = {str(path)!r}: {what} is missing")
    try:
        return json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise error(f"{path}: (file) = {str(path)!r}: not valid JSON: {exc}") from None
    except RecursionError:
        raise error(f"{path}: (file) = {str(path)!r}: not valid JSON: nested too deeply") from None
