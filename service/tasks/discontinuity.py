"""The discontinuity task of one main camera (thesis 3.4, with the selective run's unknowns of 5.3)."""

from __future__ import annotations

import time

import numpy as np

from depfusion.storage.store import open_store
from depfusion.workers import correspondences as corr_k
from depfusion.workers import discontinuity as disc_k
from depfusion.workers import selective as sel_k

from ..plan import Plan
from ..state import cameras_at, moved_pixels, pair_points, read_state, step_name, write_state
from ._common import _task_resources, label_counts


def colour_partners(plan: Plan, camera: str) -> set[str]:
    """The cameras whose images the colour tests of ``camera``'s discontinuity task compare with (the far
    side, the released lines): the cameras it shares a pair with. A task so holds its own
    image and its partners', never every camera's (docs/service.md)."""
    return set(plan.partners(camera))


def _images(store, plan: Plan, camera: str, cams):
    """This camera's image and its colour partners' ``(K, R, C, image)``."""
    partners = colour_partners(plan, camera)
    return store.read_image(camera), [(oc.K, oc.R, oc.C, store.read_image(j)) for j, oc in cams.items() if j in partners]


@_task_resources
def discontinuity_task(plan: Plan, iteration: int, camera: str, threshold: float | None, final: bool = False) -> dict:
    """Discontinuity estimation of one main camera, thesis 3.4
    (:func:`workers.discontinuity.discontinuity_step`). ``threshold`` is delta_0 of the first
    iteration (None then). With the selective run (5.3, ``freeze_max_change > 0``) it also writes
    the pixels the depth system solves for (``active``) unless ``final``."""
    t0 = time.perf_counter()
    o = plan.options
    store = open_store(plan.store, "r+")
    step = step_name("discontinuity", iteration, camera)
    cams = cameras_at(store, iteration - 1)
    solved = read_state(store, iteration - 1, camera, "depth")
    keep = 0 < o.keep_discontinuity_from <= iteration - 1  # the lines do not vanish (ours, 3.4.3, 5.2)
    previous = read_state(store, iteration - 1, camera, "discontinuity").astype(bool) if keep else None
    coloured = disc_k.FAR_SIDE_COLOUR_PX > 0 or (keep and o.release_line_depth_jump > 0)
    image, others = _images(store, plan, camera, cams) if coloured else (None, ())
    r = disc_k.discontinuity_step(
        solved, read_state(store, iteration - 1, camera, "visibility"), previous, image, others,
        camera=cams[camera], threshold=threshold, options=o)
    arrays = [
        write_state(store, iteration, camera, "depth_interpolated", r.depth, step=step),
        write_state(store, iteration, camera, "visibility_discontinuity", r.visibility, step=step),
        write_state(store, iteration, camera, "discontinuity", r.discontinuity.astype(np.uint8), step=step),
        write_state(store, iteration, camera, "depth_error", r.normalised_error, step=step),  # Fig. 3.5
    ]
    frozen = 0
    if o.freeze_max_change > 0 and iteration >= 3 and not final:
        active = _active_pixels(store, plan, iteration, camera, solved, r.visibility, cams)
        if active is not None:
            frozen = int(np.count_nonzero((r.visibility >= 1) & ~active))
            arrays.append(write_state(store, iteration, camera, "active", active.astype(np.uint8), step=step))
    receipt = _receipt(camera, r, frozen, time.perf_counter() - t0)
    store.commit(step, receipt, arrays=arrays)
    return receipt


def _receipt(camera: str, r: disc_k.DiscontinuityStep, frozen: int, seconds: float) -> dict:
    """The task's receipt: the pixels of each outcome of the step, delta_0, the labels."""
    count = lambda mask: int(np.count_nonzero(mask))  # noqa: E731
    return {
        "camera": camera,
        "frozen": frozen,
        "interpolated": count(r.interpolated),
        "interpolation_failed": count(r.failed),
        "discontinuity_pixels": count(r.discontinuity),
        "discontinuity_kept": count(r.kept),
        "discontinuity_released": count(r.released),
        "far_side_hidden": count(r.far_side),
        "threshold": r.threshold,
        "labels": label_counts(r.visibility),
        "seconds": seconds,
    }


def _active_pixels(store, plan: Plan, iteration: int, camera: str, solved, visibility, cams):
    """The selective run's unknowns of ``camera`` in ``iteration`` (5.3,
    :func:`workers.selective.selective_step`), or None for all: when its centre or a main partner's
    moved in the last depth step (:func:`workers.selective.centres_settled`), or the last repair ran
    without the selective run (no ``moved_<camera>`` lists)."""
    o = plan.options
    before = cameras_at(store, iteration - 2)
    rows = [camera, *(j for j in plan.partners(camera) if plan.is_main(j))]  # its rows' centres
    if not sel_k.centres_settled(solved, [cams[c].C for c in rows], [before[c].C for c in rows],
                                 max_change=o.freeze_max_change):
        return None
    moved, partners = [], []
    for pair, _, j in plan.pairs_of(camera):
        pixels = moved_pixels(store, iteration - 1, pair.name, camera)
        if pixels is None:  # (the last repair ran without the selective run)
            return None
        moved.append(pixels)
        if plan.is_main(j) and not plan.solved_with(camera, j):  # (5.2) its depths are known in our rows
            X, _ = pair_points(store, iteration - 1, pair.name)
            partners.append((corr_k.project_rounded(cams[camera], X)[1], corr_k.project_rounded(cams[j], X)[1],
                             *(read_state(store, k, j, name) for name in ("depth", "visibility_discontinuity")
                               for k in (iteration - 1, iteration - 2))))
    return sel_k.selective_step(
        solved, read_state(store, iteration - 2, camera, "depth"), visibility,
        read_state(store, iteration - 1, camera, "visibility_discontinuity"), moved, partners,
        max_change=o.freeze_max_change)
