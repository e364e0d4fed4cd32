"""Reading a fusion config file (``depfusion run --config FILE``): JSON, one object of options."""

from __future__ import annotations

import json
from pathlib import Path

from .errors import InputError

__all__ = ["ConfigError", "read_config"]


class ConfigError(InputError):
    """A config file that cannot be used; the message names the file, the field and the value."""


def read_config(path) -> dict:
    """The options object of a JSON config file, e.g. ``{"surface_order": 1, "beta": 0.05}``."""
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"{path}: (file) = {path}: config file is missing")
    try:
        data = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise ConfigError(f"{path}: (file) = {path}: not valid JSON: {exc}") from None
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: (top level) = {type(data).__name__}: must be a JSON object of options")
    return data
