"""Progress of a fusion run: a terminal bar per iteration, and a fan-out of monitors.

The bar (tqdm, on stderr) counts the iteration's finished tasks and shows
the stage of the last one with per-stage counts, e.g.
``it 2 visibility: 100%|####| 21/21 [disc 4/4 eq 4/4 depth 1/1 repair 8/8 vis 4/4]``.
It is drawn only when stderr is a terminal (``force=True`` draws it anyway).
"""

from __future__ import annotations

import sys

from .fusion import FusionMonitor, stage_of

__all__ = ["ProgressBar", "Monitors"]

_SHORT = {"initialise": "init", "discontinuity": "disc", "equations": "eq", "depth": "depth",
          "repair": "repair", "visibility": "vis"}


class Monitors(FusionMonitor):
    """Several monitors as one (each hook called in order)."""

    def __init__(self, *monitors: FusionMonitor):
        self.monitors = [m for m in monitors if m is not None]

    def begin_iteration(self, iteration, totals):
        for m in self.monitors:
            m.begin_iteration(iteration, totals)

    def task_done(self, key):
        for m in self.monitors:
            m.task_done(key)

    def end_iteration(self, entry):
        for m in self.monitors:
            m.end_iteration(entry)

    def check(self):
        for m in self.monitors:
            m.check()


class ProgressBar(FusionMonitor):
    """A tqdm bar per iteration on ``file`` (stderr), only on a terminal unless ``force``."""

    def __init__(self, *, file=None, force: bool = False):
        self.file = file or sys.stderr
        self.enabled = force or bool(getattr(self.file, "isatty", lambda: False)())
        self.bar = None
        self.totals: dict[str, int] = {}
        self.done: dict[str, int] = {}

    def _postfix(self) -> str:
        return " ".join(f"{_SHORT.get(s, s)} {self.done.get(s, 0)}/{n}" for s, n in self.totals.items())

    def begin_iteration(self, iteration, totals):
        self.totals, self.done = dict(totals), {s: 0 for s in totals}
        if not self.enabled:
            return
        from tqdm import tqdm

        self.close()
        self.bar = tqdm(total=sum(totals.values()), desc=f"it {iteration}", file=self.file, unit="task",
                        leave=True, dynamic_ncols=True)
        self.iteration = iteration
        self.bar.set_postfix_str(self._postfix())

    def task_done(self, key):
        stage = stage_of(key)
        self.done[stage] = self.done.get(stage, 0) + 1
        if self.bar is not None:
            self.bar.set_description(f"it {self.iteration} {stage}", refresh=False)
            self.bar.set_postfix_str(self._postfix(), refresh=False)
            self.bar.update(1)

    def end_iteration(self, entry):
        self.close()

    def close(self):
        if self.bar is not None:
            self.bar.close()
            self.bar = None
