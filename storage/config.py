"""Reading a fusion config file (``depfusion run --config FILE``): JSON, one object of options."""

from __future__ import annotations

from pathlib import Path

from .errors import InputError
from .jsonfile import read_json

__all__ = ["ConfigError", "read_config"]


class ConfigError(InputError):
    """A config file that cannot be used; the message names the file, the field and the value."""


def read_config(path) -> dict:
    """The options object of a JSON config file, e.g. ``{"surface_order": 1, "beta": 0.05}``."""
    path = Path(path)
    data = read_json(path, ConfigError, "config file")
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: (top level) = {type(data).__name__}: must be a JSON object of options")
    return data
