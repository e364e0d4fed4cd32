"""The visibility task of one main camera (thesis 3.6)."""

from __future__ import annotations

import time

import numpy as np

from depfusion.storage.store import open_store
from depfusion.workers import correspondences as corr_k
from depfusion.workers import initialise as init_k
from depfusion.workers import visibility as vis_k

from ..plan import Plan
from ..state import cameras_at, pair_points, read_state, step_name, write_state
from ._common import _task_resources, label_counts


def _visibility_correspondences(store, plan: Plan, iteration: int, camera: str, cams):
    """The correspondences of ``camera`` as the visibility task uses them (3.5.5, 3.6.1,
    :func:`workers.correspondences.visibility_correspondences`), all pairs concatenated in plan
    order: the data pixels (M,), the pixels (L,) also in the other image and their colours there (L, 3)."""
    data_all, idx_all, colour_all = [], [], []
    for pair, side, other in plan.pairs_of(camera):
        X, visible = pair_points(store, iteration, pair.name)
        data, idx, colours = corr_k.visibility_correspondences(
            X, visible, cams[camera], cams[other], store.read_image(other), side=side, other_main=plan.is_main(other))
        data_all.append(data)
        idx_all.append(idx)
        colour_all.append(colours)
    cat = corr_k.concatenate
    return cat(data_all, np.int64), cat(idx_all, np.int64), cat(colour_all, np.uint8, (3,))


#: Ours (5.2): the convergence test's "previous" iteration is any of the last this many iterations, and
#: the changed labels are counted against the nearest of their visibility maps (2: a 2-cycle settles;
#: depfusion.service.fusion.has_converged).
CONVERGENCE_LAG = 2


def _changed_since(store, iteration: int, camera: str, visibility, lag: int) -> list[int]:
    """The pixels whose label differs from each visibility map of the last ``lag`` iterations, newest
    first (the convergence test of 5.2, :func:`service.fusion.has_converged`)."""
    return [int(np.count_nonzero(visibility != read_state(store, k, camera, "visibility")))
            for k in range(iteration - 1, max(iteration - 1 - lag, -1), -1)]


@_task_resources
def visibility_task(plan: Plan, iteration: int, camera: str, solve_receipt: dict, *after) -> dict:
    """Visibility estimation of one main camera, thesis 3.6: image colour error
    (3.23), depth error with residual sigma (3.24)-(3.26), invisible colour
    histogram (3.27)-(3.28), the two max-flow passes (3.6.4)."""
    t0 = time.perf_counter()
    o = plan.options
    store = open_store(plan.store, "r+")
    step = step_name("visibility", iteration, camera)
    cams = cameras_at(store, iteration)
    cam = cams[camera]
    previous = read_state(store, iteration, camera, "visibility_discontinuity")
    depth = read_state(store, iteration, camera, "depth")
    image = store.read_image(camera)
    data_idx, colour_idx, colours = _visibility_correspondences(store, plan, iteration, camera, cams)
    data_vis = init_k.data_visibility(data_idx, (cam.height, cam.width))  # data visibility moved with the matches (3.5.5)
    colour_error = vis_k.image_colour_error(image, colour_idx, colours, sigma_image_sq=o.sigma_image_sq)  # eq. (3.23)
    histogram = vis_k.invisible_histogram(image, previous >= 1, histogram_bin_width=o.histogram_bin_width,
                                          histogram_threshold=o.histogram_threshold)  # eqs. (3.27)-(3.28)
    sigma_sq = vis_k.residual_sigma(read_state(store, iteration, camera, "residual"), depth, previous >= 1,
                                    sigma_lambda0_sq=o.sigma_lambda0_sq)  # (3.25)-(3.26)
    depth_error = vis_k.depth_error_8(depth, previous >= 1, sigma_sq, reference=o.depth_error_reference)  # eq. (3.24)
    penalty = init_k.data_penalty(data_vis, alpha=o.alpha, beta=o.beta, data_blur_sigma_px=o.data_blur_sigma_px)  # (3.5)
    visibility = vis_k.estimate_visibility(
        data_vis, colour_error, histogram, depth_error, penalty, maxflow_smoothness=o.maxflow_smoothness,
        discontinuity=read_state(store, iteration, camera, "discontinuity").astype(bool))  # 3.6.4
    arrays = [
        write_state(store, iteration, camera, "visibility", visibility, step=step),
        # what the max-flow saw, for `depfusion report` (Figs. 3.10, 3.12, 3.13)
        write_state(store, iteration, camera, "colour_error", np.asarray(colour_error, np.float32), step=step),
        write_state(store, iteration, camera, "depth_error_residual", np.asarray(depth_error, np.float32), step=step),
        write_state(store, iteration, camera, "histogram_match", np.asarray(histogram, np.float32), step=step),
    ]
    receipt = {
        "camera": camera,
        "labels": label_counts(visibility),
        "changed": int(np.count_nonzero(visibility != previous)),
        "changed_since": _changed_since(store, iteration, camera, visibility, CONVERGENCE_LAG),
        "data_hidden": int(np.count_nonzero((data_vis == 2) & (visibility < 2))),
        "seconds": time.perf_counter() - t0,
    }
    store.commit(step, receipt, arrays=arrays)
    return receipt
