"""The fusion's tasks on the dask dashboard: grouped by iteration and stage (``distributed`` spans).

``distributed.span`` tags the tasks built inside it with the annotation
``span = {"name": (tags...), "ids": (ids...)}``; the scheduler groups them
into a tree of spans (the dashboard's span views, ``Scheduler.extensions
["spans"]``). :class:`IterationSpans` builds one iteration's delayed tasks
under the spans ``("iteration K", STAGE)``: one span per iteration and one
child per stage, shared by all of that stage's tasks (calling
``distributed.span`` per task would give each task a span of its own). Dask's
local schedulers ignore the annotation.
"""

from __future__ import annotations

import uuid

import dask
from dask import delayed

__all__ = ["IterationSpans"]


class IterationSpans:
    """Delayed tasks of iteration ``iteration``, each in the span of its stage."""

    def __init__(self, iteration: int):
        self.name = f"iteration {int(iteration)}"
        self.id = str(uuid.uuid4())
        self.stage_ids: dict[str, str] = {}

    def annotation(self, stage: str) -> dict:
        """The ``span`` annotation of ``stage``'s tasks (as ``distributed.span`` writes it)."""
        sid = self.stage_ids.setdefault(stage, str(uuid.uuid4()))
        return {"span": {"name": (self.name, stage), "ids": (self.id, sid)}}

    def task(self, stage: str, func):
        """``dask.delayed(func, pure=False)`` whose calls build tasks in ``stage``'s span."""

        def build(*args, **kwargs):
            with dask.annotate(**self.annotation(stage)):
                return delayed(func, pure=False)(*args, **kwargs)

        return build
