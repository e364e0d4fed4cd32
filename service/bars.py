"""Progress bars of the commands' long steps (tqdm on stderr, drawn only on a terminal).

:func:`progress` wraps an iterable (or counts ``update()`` calls) the way
``depfusion match``, ``import``, ``ingest``, ``export``, ``report`` and
``evaluate`` show their steps; the fusion's own bar of tasks is
``service.progress.ProgressBar``. When stderr is not a terminal (a log
file, a pipe, CI) nothing is drawn.
"""

from __future__ import annotations

import sys

__all__ = ["progress", "on_terminal"]


def on_terminal(file=None) -> bool:
    """Whether ``file`` (default the current ``sys.stderr``) is a terminal."""
    file = sys.stderr if file is None else file
    return bool(getattr(file, "isatty", lambda: False)())


def progress(iterable=None, *, desc: str, total: int | None = None, unit: str = "it", file=None, force: bool = False):
    """A tqdm bar over ``iterable`` on ``file`` (stderr) when it is a terminal or ``force``.

    Otherwise the same object with drawing disabled: it iterates ``iterable``
    and accepts ``update``, ``set_postfix_str`` and ``close`` as a bar does.
    """
    from tqdm import tqdm

    file = sys.stderr if file is None else file
    return tqdm(iterable, total=total, desc=desc, unit=unit, file=file, disable=not (force or on_terminal(file)),
                leave=False, dynamic_ncols=True)
