"""The one base class for bad input: the CLI turns it into a message and exit code 2."""

from __future__ import annotations


class InputError(ValueError):
    """Input that cannot be used. The message names the file, the field and the value."""


class StoreError(InputError):
    """A path that is not a usable depfusion store; the message names path, field and value."""
