"""The initialisation task of one main camera (thesis 3.3)."""

from __future__ import annotations

import time

import numpy as np

from depfusion.storage.store import open_store
from depfusion.workers import initialise as init_k

from ..plan import Plan
from ..state import cameras_at, step_name, write_state
from ._common import _task_resources, camera_correspondences, label_counts


@_task_resources
def initialise_task(plan: Plan, camera: str) -> dict:
    """Initialisation of one main camera, thesis 3.3: data visibility (3.4),
    "blind" max-flow visibility (3.5)-(3.7), mean depths (3.8), contrast (3.3.4)."""
    t0 = time.perf_counter()
    o = plan.options
    store = open_store(plan.store, "r+")
    step = step_name("initialise", 0, camera)
    cams = cameras_at(store, 0)
    cam = cams[camera]
    shape = (cam.height, cam.width)
    idx, depth, flag = camera_correspondences(store, plan, 0, camera, cams)
    data_vis = init_k.data_visibility(idx[flag], shape)  # eq. (3.4)
    mean = init_k.mean_depth(idx[flag], depth[flag], shape)  # eq. (3.8)
    visibility = init_k.initial_visibility(
        data_vis, alpha=o.alpha, beta=o.beta, data_blur_sigma_px=o.data_blur_sigma_px,
        maxflow_smoothness=o.maxflow_smoothness)  # eqs. (3.5)-(3.7)
    contrast = init_k.image_contrast(store.read_image(camera))
    arrays = [
        write_state(store, 0, camera, "depth", mean.astype(np.float32), step=step),
        write_state(store, 0, camera, "visibility", visibility, step=step),
        write_state(store, 0, camera, "contrast", contrast.astype(np.float32), step=step),
    ]
    receipt = {
        "camera": camera,
        "labels": label_counts(visibility),
        "correspondences": int(np.count_nonzero(flag)),
        "seconds": time.perf_counter() - t0,
    }
    store.commit(step, receipt, arrays=arrays)
    return receipt
