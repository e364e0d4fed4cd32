"""The fusion's dask tasks: each loads its arrays from the store, calls its step's kernel
(``workers/``), writes the results, commits its step and returns a small receipt.

One module per stage: :mod:`.initialise` (3.3), :mod:`.discontinuity` (3.4),
:mod:`.equations` (3.5.1-3.5.3), :mod:`.depth` (3.5.4-3.5.5, and the solve
groups' centres, 5.2), :mod:`.repair` (3.5.6) and :mod:`.visibility` (3.6).

A task's step name is its dask key (``visibility-it002-cam03``). Running a
task again rewrites its arrays and commits again, so retries are harmless.
Only receipts (and, for the depth solve, the sparse normal-equation blocks)
travel through the scheduler.
"""

from __future__ import annotations

from ._common import _task_resources, camera_correspondences, label_counts
from .depth import _take_normal_blocks, centres_task, depth_task
from .discontinuity import colour_partners, discontinuity_task
from .equations import equations_task
from .initialise import initialise_task
from .repair import repair_task
from .visibility import visibility_task

__all__ = [
    "initialise_task",
    "discontinuity_task",
    "equations_task",
    "depth_task",
    "centres_task",
    "repair_task",
    "visibility_task",
    "label_counts",
    "camera_correspondences",
    "colour_partners",
]
