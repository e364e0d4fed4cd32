"""What every task shares: its resources (:func:`_task_resources`), the CPUs it may use, the label
counts of its receipts and the correspondences of one camera as the store holds them."""

from __future__ import annotations

import functools
import os

import numpy as np
from threadpoolctl import threadpool_limits

from depfusion.workers import correspondences as corr_k

from .. import memory
from ..plan import Plan
from ..state import pair_points


def _task_resources(task):
    """Run ``task`` with numpy's BLAS on one thread (threadpoolctl), new arrays
    without transparent huge pages (:func:`service.memory.small_pages`), and
    hand the memory it freed back to the OS when it ends in a worker
    (:func:`service.memory.trim_in_worker`).

    The kernels' BLAS calls are thin products such as ``(N, 3) @ (3, 3)``; a
    multithreaded OpenBLAS busy-waits its threads in them and spent 10 to 25
    times the CPU (the four equations tasks at scale 1: 16.7 s CPU, 9.8 s with
    one thread), and the tasks already run one per core.
    """

    @functools.wraps(task)
    def run(*args, **kwargs):
        try:
            memory.small_pages()
            with threadpool_limits(1, user_api="blas"):
                return task(*args, **kwargs)
        finally:
            memory.trim_in_worker()

    return run


def _cores() -> int:
    """CPUs this process may run on (its affinity where the OS tells it, else the machine's)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):
        return os.cpu_count() or 1


def label_counts(visibility: np.ndarray) -> list[int]:
    """Pixels per visibility label 0, 1, 2."""
    return np.bincount(np.asarray(visibility, dtype=np.uint8).ravel(), minlength=3)[:3].tolist()


def camera_correspondences(store, plan: Plan, iteration: int, camera: str, cams):
    """Projections into ``camera`` of the correspondences of all its pairs as of ``iteration``
    (:func:`workers.correspondences.camera_correspondences`, pairs in plan order).

    Returns pixel index (N,), depth (N,) and the data-visible flag of this side (N,).
    """
    cam = cams[camera]
    idx_all, depth_all, flag_all = [], [], []
    for pair, side, _other in plan.pairs_of(camera):
        X, visible = pair_points(store, iteration, pair.name)
        idx, depth, flag = corr_k.camera_correspondences(X, visible, cam, side=side)
        idx_all.append(idx)
        depth_all.append(depth)
        flag_all.append(flag)
    cat = corr_k.concatenate
    return cat(idx_all, np.int64), cat(depth_all, np.float64), cat(flag_all, bool)
