"""The repair task of one pair (thesis 3.5.6)."""

from __future__ import annotations

import time

import numpy as np

from depfusion.storage.store import open_store
from depfusion.workers import repair as repair_k

from ..plan import Plan
from ..state import cameras_at, pair_points, read_state, step_name, write_state
from ._common import _task_resources


def _oriented(plan: Plan, pair):
    """(i, j) of a pair with ``i`` a main camera, and whether the sides were swapped."""
    a, b = pair.cameras
    if plan.is_main(a):
        return a, b, False
    return b, a, True


def _measured(store, pair_name: str, i: str):
    """The pair's measured pixels, camera ``i``'s first."""
    (a, _), xa, xb = store.read_matches(pair_name)
    return (xa, xb) if a == i else (xb, xa)


@_task_resources
def repair_task(plan: Plan, iteration: int, pair_name: str, *after) -> dict:
    """Repair of one pair's correspondences, thesis 3.5.6, with the data
    visibility moving with the matches (3.5.5): :func:`workers.repair.repair_step`."""
    t0 = time.perf_counter()
    o = plan.options
    store = open_store(plan.store, "r+")
    step = step_name("repair", iteration, pair_name)
    pair = next(p for p in plan.pairs if p.name == pair_name)
    i, j, swapped = _oriented(plan, pair)
    before = cameras_at(store, iteration - 1)
    after_ = cameras_at(store, iteration)
    X, visible = pair_points(store, iteration - 1, pair_name)
    moved = o.centres_resected and any(np.any(before[c].C != after_[c].C) for c in (i, j))
    j_main = plan.is_main(j)
    r = repair_k.repair_step(
        X, visible, read_state(store, iteration, i, "visibility_discontinuity"), read_state(store, iteration, i, "depth"),
        read_state(store, iteration, j, "visibility_discontinuity") if j_main else None,
        read_state(store, iteration, j, "depth") if j_main else None,
        _measured(store, pair_name, i) if moved else None,  # (3.5.5) unrepaired points follow their measurements
        cameras_before=(before[i], before[j]), cameras_after=(after_[i], after_[j]), swapped=swapped,
        max_change=o.freeze_max_change)
    arrays = [
        write_state(store, iteration, None, f"pairs/{pair_name}/X", r.result.X, step=step),
        write_state(store, iteration, None, f"pairs/{pair_name}/visible", r.visible, step=step),
    ]
    for c, pixels in zip((i, j), r.moved_pixels or ()):  # for the next iteration's selective run (5.3)
        arrays.append(write_state(store, iteration, None, f"pairs/{pair_name}/moved_{c}", pixels, step=step))
    receipt = {
        "pair": pair_name,
        "correspondences": int(len(r.result.X)),
        "repaired": int(r.result.n_repaired),
        "split": int(r.result.n_split),
        "retriangulated": r.retriangulated,
        "seconds": time.perf_counter() - t0,
    }
    store.commit(step, receipt, arrays=arrays)
    return receipt
