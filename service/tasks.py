"""The fusion's dask tasks: each loads its arrays from the store, calls kernels,
writes its results, commits its step and returns a small receipt.

A task's step name is its dask key (``visibility-it002-cam03``). Running a
task again rewrites its arrays and commits again, so retries are harmless.
Only receipts (and, for the depth solve, the sparse normal-equation blocks)
travel through the scheduler.
"""

from __future__ import annotations

import functools
import logging
import os
import threading
import time
from concurrent.futures import ThreadPoolExecutor

import numpy as np
from threadpoolctl import threadpool_limits

from storage.store import open_store
from workers import centres as centres_k
from workers import depth as ds
from workers import geometry
from workers import holes as holes_k
from workers import discontinuity as disc_k
from workers import initialise as init_k
from workers import repair as repair_k
from workers import selective as sel_k
from workers import transfer as transfer_k
from workers import visibility as vis_k

from . import memory
from .plan import Plan
from .state import cameras_at, moved_pixels, pair_points, read_state, step_name, write_state

log = logging.getLogger(__name__)

__all__ = [
    "initialise_task",
    "discontinuity_task",
    "equations_task",
    "depth_task",
    "centres_task",
    "repair_task",
    "visibility_task",
    "label_counts",
]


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


def _project_pair(cam, X, width, height):
    return init_k.project_points(cam.K, cam.R, cam.C, X, width, height)


def _camera_correspondences(store, plan: Plan, iteration: int, camera: str, cams):
    """Projections into ``camera`` of the correspondences of all its pairs.

    Returns pixel index (N,), depth (N,) and the data-visible flag of this
    side (N,). (The visibility task's variant, with the other camera's
    colours, is :func:`_visibility_correspondences`.)
    """
    cam = cams[camera]
    idx_all, depth_all, flag_all = [], [], []
    for pair, side, _other in plan.pairs_of(camera):
        X, visible = pair_points(store, iteration, pair.name)
        idx, depth = _project_pair(cam, X, cam.width, cam.height)
        idx_all.append(idx)
        depth_all.append(depth)
        flag_all.append(visible[:, side] & (idx >= 0))
    cat = (lambda parts, dt: np.concatenate(parts) if parts else np.zeros(0, dt))
    return cat(idx_all, np.int64), cat(depth_all, np.float64), cat(flag_all, bool)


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
    idx, depth, flag = _camera_correspondences(store, plan, 0, camera, cams)
    data_vis = init_k.data_visibility(idx[flag], shape)  # eq. (3.4)
    mean = init_k.mean_depth(idx[flag], depth[flag], shape)  # eq. (3.8)
    visibility = init_k.initial_visibility(
        data_vis,
        alpha=o.alpha,
        beta=o.beta,
        data_blur_sigma_px=o.data_blur_sigma_px,
        maxflow_smoothness=o.maxflow_smoothness,
    )  # eqs. (3.5)-(3.7)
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


@_task_resources
def discontinuity_task(plan: Plan, iteration: int, camera: str, threshold: float | None, final: bool = False) -> dict:
    """Discontinuity estimation of one main camera, thesis 3.4: median
    interpolation of newly visible depths (3.9), local depth error (3.10)-(3.11),
    thresholding (3.12) and bwmorph; ``v = 0`` on discontinuities and where the
    interpolation failed. ``threshold`` is delta_0 of the first iteration (None then).
    With the selective run (5.3, ``freeze_max_change > 0``) it also writes the
    pixels the depth system solves for (``active``) unless ``final``."""
    t0 = time.perf_counter()
    o = plan.options
    store = open_store(plan.store, "r+")
    step = step_name("discontinuity", iteration, camera)
    solved = read_state(store, iteration - 1, camera, "depth")
    depth = solved.astype(np.float32)
    visibility = read_state(store, iteration - 1, camera, "visibility").copy()
    visible = visibility >= 1
    known = visible & (depth > 0)
    wanted = visible & ~(depth > 0)
    depth, failed = disc_k.interpolate_depths(
        depth,
        known,
        wanted,
        min_interpolation_neighbours=o.min_interpolation_neighbours,
        max_interpolation_radius_px=o.max_interpolation_radius_px,
    )  # eq. (3.9)
    visibility[failed] = 0  # 3.4.1: interpolation failed -> hidden
    visible = visibility >= 1
    _, normalised = disc_k.local_depth_error(depth, visible, sigma_lambda=o.sigma_lambda)  # eqs. (3.10)-(3.11)
    discontinuity, used = disc_k.detect_discontinuities(
        normalised, visible, threshold=threshold, discontinuity_factor=o.discontinuity_factor
    )  # eq. (3.12)
    kept = np.zeros(discontinuity.shape, bool)
    released = np.zeros(discontinuity.shape, bool)
    cams = cameras_at(store, iteration - 1)
    cam = cams[camera]

    @functools.cache
    def views():  # this camera's image and its partners' (K, R, C, image): read once, and only if a test needs them
        partners = colour_partners(plan, camera)
        others = [(oc.K, oc.R, oc.C, store.read_image(j)) for j, oc in cams.items() if j in partners]
        return store.read_image(camera), others

    if 0 < o.keep_discontinuity_from <= iteration - 1:  # the lines do not vanish (ours, 3.4.3, 5.2)
        previous_d = read_state(store, iteration - 1, camera, "discontinuity").astype(bool)
        discontinuity, kept = disc_k.keep_discontinuity(discontinuity, previous_d)
        if o.release_line_depth_jump > 0 and kept.any():  # ... unless the depth no longer jumps there (ours)
            smooth, estimate = disc_k.smooth_line_pixels(
                discontinuity, kept, depth, visible, depth_jump=o.release_line_depth_jump)
            image, others = views()
            released = vis_k.colour_consistent(
                estimate, smooth, image, (cam.K, cam.R, cam.C), others,
                colour_floor=o.release_line_colour_floor, min_cameras=o.release_line_cameras)
            discontinuity &= ~released
            kept &= ~released
            visibility[released] = 1  # re-admitted with the neighbours' median depth (3.9)
            depth[released] = estimate[released]
    visibility[discontinuity] = 0  # 3.4.3: v = 0 where d = 1
    visibility, near = disc_k.hide_near_discontinuity(visibility, discontinuity, radius_px=o.hide_near_discontinuity_px)
    far_side = np.zeros(visibility.shape, bool)
    if o.far_side_colour_px > 0:  # the matcher's fattening (ours, after 3.6.1)
        image, others = views()
        far_side = vis_k.far_side_colour_test(
            depth, visibility >= 1, image, (cam.K, cam.R, cam.C), others,
            window_px=o.far_side_colour_px, colour_ratio=o.far_side_colour_ratio, colour_floor=o.far_side_colour_floor,
        )
        visibility[far_side] = 0
    covered = np.zeros(visibility.shape, bool)
    if o.max_hole_area > 0:  # 5.3 "support covering of holes" (ours)
        covered, fitted = _covered_holes(o, depth, visibility, discontinuity, cam, views)
        visibility[covered] = 1  # interpolated (v = 1), starting from the rim's fit
        depth[covered] = fitted[covered]
    transferred = None
    if o.transfers_at(iteration):  # 5.3 "transfer of interpolated depths" (ours)
        transferred = _transferred_depths(o, store, plan, iteration, camera, cams, depth, visibility,
                                          discontinuity, views)
        moved = transferred > 0
        visibility[moved] = 1  # interpolated (v = 1), with a data row at the depth (equations)
        depth[moved] = transferred[moved]
    depth[visibility == 0] = 0
    arrays = [
        write_state(store, iteration, camera, "depth_interpolated", depth, step=step),
        write_state(store, iteration, camera, "visibility_discontinuity", visibility, step=step),
        write_state(store, iteration, camera, "discontinuity", discontinuity.astype(np.uint8), step=step),
        write_state(store, iteration, camera, "depth_error", np.asarray(normalised, np.float32), step=step),  # Fig. 3.5
    ]
    if transferred is not None:
        arrays.append(write_state(store, iteration, camera, "transferred", transferred, step=step))
    frozen = 0
    if o.freeze_max_change > 0 and iteration >= 3 and not final:
        active = _active_pixels(store, plan, iteration, camera, solved, visibility, cams)
        if active is not None:
            frozen = int(np.count_nonzero((visibility >= 1) & ~active))
            arrays.append(write_state(store, iteration, camera, "active", active.astype(np.uint8), step=step))
    receipt = {
        "camera": camera,
        "frozen": frozen,
        "interpolated": int(np.count_nonzero(wanted & ~failed)),
        "interpolation_failed": int(np.count_nonzero(failed)),
        "discontinuity_pixels": int(np.count_nonzero(discontinuity)),
        "hidden_near_discontinuity": int(np.count_nonzero(near)),
        "discontinuity_kept": int(np.count_nonzero(kept)),
        "discontinuity_released": int(np.count_nonzero(released)),
        "far_side_hidden": int(np.count_nonzero(far_side)),
        "holes_covered": int(np.count_nonzero(covered)),
        "transferred": 0 if transferred is None else int(np.count_nonzero(transferred)),
        "threshold": used,
        "labels": label_counts(visibility),
        "seconds": time.perf_counter() - t0,
    }
    store.commit(step, receipt, arrays=arrays)
    return receipt


def colour_partners(plan: Plan, camera: str) -> set[str]:
    """The cameras whose images the colour tests of ``camera``'s discontinuity task compare with (the far
    side, the released lines, the holes, the transfer): the cameras it shares a pair with. A task so holds
    its own image and its partners', never every camera's (docs/service.md)."""
    return set(plan.partners(camera))


def _covered_holes(o, depth, visibility, discontinuity, cam, views):
    """Cover the enclosed holes whose rim lies on one surface and whose colours the other cameras confirm
    (5.3, :func:`workers.holes.cover_holes`, :func:`workers.visibility.colour_consistent`) and are not
    the hidden pixels' (the invisible colour histogram, :func:`workers.visibility.invisible_histogram`).
    Returns the covered pixels (H, W) bool and the depths with their fit (:func:`workers.holes.cover_holes`)."""
    covered, fitted = holes_k.cover_holes(
        depth, visibility, discontinuity, max_hole_area=o.max_hole_area, rim_px=o.hole_rim_px,
        min_rim_share=o.hole_rim_share, max_fit_error=o.hole_max_fit_error, fit_quantile=o.hole_fit_quantile,
        surface_order=o.surface_order)
    if not covered.any():
        return covered, fitted
    image, others = views()
    consistent = vis_k.colour_consistent(
        fitted, covered, image, (cam.K, cam.R, cam.C), others,
        colour_floor=o.hole_colour_floor, min_cameras=o.hole_colour_cameras)
    # ... and not in the colours of the other hidden pixels: an opening onto a uniform background is
    # colour-consistent at any depth
    consistent = consistent & ~_background_colours(o, image, (visibility >= 1) | covered)
    return holes_k.consistent_holes(covered, consistent, min_share=o.hole_min_consistent), fitted


def _background_colours(o, image, visible):
    """(H, W) bool: the pixels whose colour is one of the hidden pixels' (not ``visible``): the invisible
    histogram of eqs. (3.27)-(3.28), its h0, in bins of ``hole_histogram_bin_width`` (coarser than w_bin:
    a dark background's noise spreads over many fine bins). The holes and the transfer (5.3) take no
    pixel of that colour, which the other cameras confirm at any depth when the background is uniform."""
    return vis_k.invisible_histogram(image, visible, histogram_bin_width=o.hole_histogram_bin_width,
                                     histogram_threshold=o.histogram_threshold) > 0  # eq. (3.28)


def _transferred_depths(o, store, plan: Plan, iteration: int, camera: str, cams, own_depth, visibility,
                        discontinuity, views):
    """Depths transferred to this camera's hidden pixels from the other main cameras' surfaces (5.3,
    :mod:`workers.transfer`): each one's surface of the last iteration (``v >= 1``) rendered into this
    camera, kept where it explains the pixel's colour in the other cameras
    (:func:`workers.visibility.colour_consistent`) and the colour is not the other hidden pixels' (the
    invisible histogram, as for the holes), the nearest such surface at each pixel, and not beside a depth
    jump to this camera's own surface (:func:`workers.transfer.off_depth_jumps`). Returns the (H, W)
    float32 depths, 0 where none."""
    cam = cams[camera]
    view = (cam.K, cam.R, cam.C, cam.width, cam.height)
    seen = []
    for i in plan.main:
        if i == camera:
            continue
        ci = cams[i]
        lines = read_state(store, iteration - 1, i, "discontinuity") > 0 if iteration > 1 else None  # (none in it000)
        seen.append(transfer_k.surface_seen_from(
            read_state(store, iteration - 1, i, "depth"), read_state(store, iteration - 1, i, "visibility"),
            (ci.K, ci.R, ci.C), view, discontinuity=lines, max_depth_jump=o.transfer_max_depth_jump))
    candidates = transfer_k.transfer_candidates(visibility, discontinuity, seen)
    out = np.zeros(visibility.shape, np.float32)
    if not candidates.any():
        return out
    image, others = views()
    background = _background_colours(o, image, visibility >= 1)
    consistent = np.stack([
        vis_k.colour_consistent(z, c & ~background, image, (cam.K, cam.R, cam.C), others,
                                colour_floor=o.transfer_colour_floor, min_cameras=o.transfer_colour_cameras)
        for z, c in zip(seen, candidates)])
    transferred, depth, _ = transfer_k.nearest_consistent(seen, consistent, visibility,
                                                         min_region_px=o.transfer_min_region_px)
    transferred = transfer_k.off_depth_jumps(transferred, depth, own_depth, visibility >= 1,
                                             max_depth_jump=o.transfer_max_depth_jump)
    out[transferred] = depth[transferred]
    return out


def _active_pixels(store, plan: Plan, iteration: int, camera: str, solved, visibility, cams):
    """The selective run's unknowns of ``camera`` in iteration ``iteration`` (5.3), or None for all.

    None (solve every visible pixel) when its centre or a main partner's moved
    by more than ``freeze_max_change`` of this camera's median depth in the
    last depth step (3.5.5): all its projective rows changed. Otherwise
    :func:`workers.selective.active_pixels` of the last two solves' depths and
    labels, with the pixels of every correspondence that moved, appeared or
    changed its data visibility since the last solve (repair, 3.5.6) marked
    changed, old and new position (the repair task's ``moved_<camera>`` lists),
    and, for a partner solved in another group (5.2), the pixels whose
    correspondences see its depth or label change (:func:`workers.selective.partner_changed`).
    """
    o = plan.options
    tol = o.freeze_max_change
    before = cameras_at(store, iteration - 2)
    scale = float(np.median(solved[solved > 0])) if (solved > 0).any() else 0.0
    if not scale > 0:
        return None
    for c in [camera, *(j for j in plan.partners(camera) if plan.is_main(j))]:  # its rows' centres
        if np.linalg.norm(np.asarray(cams[c].C) - np.asarray(before[c].C)) > tol * scale:
            return None
    moved = np.zeros(visibility.size, bool)
    for pair, _, j in plan.pairs_of(camera):
        pixels = moved_pixels(store, iteration - 1, pair.name, camera)
        if pixels is None:  # (the last repair ran without the selective run)
            return None
        moved[pixels] = True
        if plan.is_main(j) and not plan.solved_with(camera, j):  # (5.2) its depths are known in our rows
            X, _ = pair_points(store, iteration - 1, pair.name)
            moved |= sel_k.partner_changed(
                _project_rounded(cams[camera], X)[1], _project_rounded(cams[j], X)[1],
                read_state(store, iteration - 1, j, "depth"), read_state(store, iteration - 2, j, "depth"),
                read_state(store, iteration - 1, j, "visibility_discontinuity"),
                read_state(store, iteration - 2, j, "visibility_discontinuity"),
                size=visibility.size, max_change=tol)
    return sel_k.active_pixels(
        solved, read_state(store, iteration - 2, camera, "depth"), visibility,
        read_state(store, iteration - 1, camera, "visibility_discontinuity"), moved=moved.reshape(visibility.shape),
        max_change=tol, margin_px=o.freeze_margin_px)


def _project_rounded(cam, X):
    """Sub-pixel projections (M, 2) of ``X`` into ``cam`` and their rounded pixels (M,), one pass.

    The same numbers as ``geometry.project`` and ``initialise.project_points``
    (eqs. (3.1)-(3.3): pixel ``floor(x + 0.5)``, -1 behind the camera, not
    finite or outside), compiled (:func:`workers._projection_kernels.project_points_rounded`,
    GIL released; the two functions would project every point twice, through BLAS).
    """
    from workers._projection_kernels import project_points_rounded

    X = np.ascontiguousarray(X, dtype=np.float64)
    xy = np.empty((X.shape[0], 2))
    index = np.empty(X.shape[0], np.int64)
    project_points_rounded(np.ascontiguousarray(cam.K, dtype=np.float64), np.ascontiguousarray(cam.R, dtype=np.float64),
                           np.ascontiguousarray(cam.C, dtype=np.float64).reshape(3), X, int(cam.width),
                           int(cam.height), xy, index)
    return xy, index


def _oriented(plan: Plan, pair):
    """(i, j) of a pair with ``i`` a main camera, and whether the sides were swapped."""
    a, b = pair.cameras
    if plan.is_main(a):
        return a, b, False
    return b, a, True


def _owned_pairs(plan: Plan, camera: str):
    """Pairs whose projective equations the equations task of ``camera`` builds, as
    ``(pair, i, j, first, last)`` with ``i = camera``: each correspondence once, by the
    main camera :meth:`Plan.owned` gives (balanced, :func:`service.plan.balanced_owners`)."""
    for pair, first, last in plan.owned(camera):
        a, b = pair.cameras
        yield pair, camera, (b if a == camera else a), first, last


@_task_resources
def equations_task(plan: Plan, iteration: int, camera: str, *after) -> dict:
    """Equation blocks of one main camera, thesis 3.5.1-3.5.3: the surface model
    rows with order fallback (2.31), (2.37), (2.41) and the projective rows
    (2.49) / (3.14) and data rows (2.50) of the pairs it owns, reduced here (in
    parallel over cameras) to their normal-equation block ``A^T A``, ``A^T b``
    (3.19) over the cameras they touch. Returns that block (for the solve) and
    writes the model-order map."""
    t0 = time.perf_counter()
    o = plan.options
    store = open_store(plan.store, "r+")
    step = step_name("equations", iteration, camera)
    cams = cameras_at(store, iteration - 1)
    visibility = read_state(store, iteration, camera, "visibility_discontinuity")
    contrast = read_state(store, 0, camera, "contrast")
    owned = list(_owned_pairs(plan, camera))
    visibilities = {camera: visibility}
    others = {}  # main cameras of other solve groups (5.2): their current depths are known (3.14)
    for _, _, j, _, _ in owned:
        if plan.solved_with(camera, j) and j not in visibilities:
            visibilities[j] = read_state(store, iteration, j, "visibility_discontinuity")
        elif plan.is_main(j) and j not in others:
            others[j] = (read_state(store, iteration, j, "depth_interpolated"),
                         read_state(store, iteration, j, "visibility_discontinuity"))
    touched = [c for c in plan.main if c in visibilities]  # system order
    frozen = {r["camera"]: r.get("frozen", 0) for r in after if isinstance(r, dict) and "camera" in r}
    unknowns = _selective_unknowns(store, iteration, touched, visibilities, frozen)
    fixed = values = None
    if unknowns is not visibilities:  # the selective run (5.3): fixed depths go to the right side
        fixed, values = _fixed_depths(store, iteration, visibilities, unknowns)
        interior = {c: sel_k.fixed_interior(f.reshape(visibilities[c].shape)).reshape(-1) for c, f in fixed.items()}
    surface, order = ds.surface_equations(
        visibility,
        contrast,
        camera=camera,
        surface_order=o.surface_order,
        smoothing_sigma=o.smoothing_sigma,
        min_contrast=o.min_contrast,
    )
    blocks = [surface]
    if o.transfers_at(iteration):  # (5.3) depths transferred from the other main cameras
        blocks.append(ds.transfer_equations(camera, read_state(store, iteration, camera, "transferred"),
                                            sigma_lambda=o.sigma_lambda * o.transfer_sigma_factor))
    n_corr = 0
    for pair, i, j, first, last in owned:
        X, _ = pair_points(store, iteration - 1, pair.name)
        X = X[round(first * len(X)) : round(last * len(X))]  # this task's share of the pair
        ci, cj = cams[i], cams[j]
        xi, pi = _project_rounded(ci, X)  # eq. (3.13)
        xj, pj = _project_rounded(cj, X)
        j_main = plan.solved_with(i, j)
        vis_j = visibilities[j] if j_main else None
        depth_j = ds.known_depths(*others[j], xj, pj) if j in others else None  # (5.2) another group's
        if fixed is not None:  # (5.3) no rows for matches whose every entry would be a fixed depth
            use = ~_all_fixed(interior.get(i), pi)
            if j_main:
                use |= ~_all_fixed(interior.get(j), pj)
            if not use.all():
                X, xi, pi, xj, pj = X[use], xi[use], pi[use], xj[use], pj[use]
                depth_j = None if depth_j is None else depth_j[use]
        block = ds.projective_equations(
            ci, cj, X, pi, pj, visibility, vis_j, j_is_main=j_main, sigma_lambda=o.sigma_lambda,
            subpixel_i=xi, subpixel_j=xj, depth_j=depth_j,
        )  # eqs. (2.49), (3.14)
        n_corr += block.n_rows // (2 if j_main else 1)
        blocks.append(block)
        blocks.append(ds.data_equations(ci, X, pi, visibility, subpixel=xi, sigma_lambda=o.sigma_lambda))  # (2.50)
        if j_main:
            blocks.append(ds.data_equations(cj, X, pj, vis_j, subpixel=xj, sigma_lambda=o.sigma_lambda))
    t_rows = time.perf_counter()
    surface_rows = surface.n_rows
    surface = block = None  # the rows live in `blocks` only, which normal_block empties
    if fixed is not None:
        blocks[:] = [sel_k.eliminate_fixed(b, fixed, values) for b in blocks]
        del fixed, values, interior
    local = ds.UnknownLayout.from_visibility(
        touched, [unknowns[c] for c in touched], np.stack([cams[c].C for c in touched]),
    )
    # this camera's share of (3.18)-(3.19), as its upper triangle (half the bytes to hold and to send)
    normal = ds.normal_block(blocks, local, consume=True, upper=True)
    arrays = [write_state(store, iteration, camera, "order", order.astype(np.int8), step=step)]
    receipt = {
        "camera": camera,
        "surface_rows": surface_rows,
        "correspondences_used": n_corr,
        "rows_seconds": t_rows - t0,
        "normal_nonzeros": int(normal.pixel.nnz),  # stored: the upper triangle's
        "frozen": {c: int(frozen.get(c, 0)) for c in touched},  # fixed pixels per camera (5.3)
        "seconds": time.perf_counter() - t0,
    }
    store.commit(step, receipt, arrays=arrays)
    return {"receipt": receipt, "normal": normal}


def _selective_unknowns(store, iteration: int, cameras, visibilities: dict, frozen: dict) -> dict:
    """``visibilities`` with the selective run's fixed pixels set to 0 (5.3), for the layout.

    ``frozen`` is the discontinuity receipts' count of fixed pixels per camera;
    a camera with none keeps its map. Returns ``visibilities`` itself when no
    camera has fixed pixels.
    """
    if not any(frozen.get(c, 0) for c in cameras):
        return visibilities
    out = dict(visibilities)
    for c in cameras:
        if frozen.get(c, 0):
            active = read_state(store, iteration, c, "active").astype(bool)
            out[c] = np.where(active, visibilities[c], 0).astype(visibilities[c].dtype)
    return out


def _all_fixed(interior, pixel):
    """Matches whose rounded ``pixel`` (-1: outside) has its whole 3 x 3 window fixed, or is outside."""
    out = pixel < 0
    if interior is not None:
        ok = ~out
        out[ok] = interior[pixel[ok]]
    return out


def _fixed_depths(store, iteration: int, visibilities: dict, unknowns: dict):
    """The fixed pixels (flat bool) and their depths (flat float64, ``depth_interpolated``) per camera."""
    fixed, values = {}, {}
    for c, vis in visibilities.items():
        f = (vis >= 1) & ~(unknowns[c] >= 1)
        if f.any():
            fixed[c] = f.reshape(-1)
            values[c] = read_state(store, iteration, c, "depth_interpolated").astype(np.float64).reshape(-1)
    return fixed, values


def _take_normal_blocks(equations: list[dict]) -> list:
    """The equations tasks' normal blocks, taken out of their results.

    The scheduler holds those results until the depth task ends; taken out,
    the blocks are freed once :func:`workers.depth.normal_system` has
    summed them (about 1 GB fewer at scale 1 during the solve). A retry of a
    depth task that failed after this point finds them gone and says so; the
    job is then resumed (``depfusion resume``), which builds them again.
    """
    if any("normal" not in e for e in equations):
        raise RuntimeError("depth task: an earlier, failed attempt of this task took the normal blocks "
                           "(they are freed once summed); resume the job (depfusion resume) to build them again")
    return [e.pop("normal") for e in equations]


@_task_resources
def depth_task(plan: Plan, iteration: int, equations: list[dict], final: bool = False,
               group: int | None = None) -> dict:
    """The coupled depth system over all main cameras, thesis 3.5.4-3.5.5: one
    reduction that sums the cameras' normal-equation blocks (3.15), (3.19),
    solves them warm-started from the interpolated depths, and
    writes the depths, the residual (3.25) and the updated centres (3.20).
    The solve's relative residual is ``FusionOptions.solver_tolerance_at(iteration,
    final=final)`` (5.3 "Dynamic parameters"; the receipt's ``solver.tolerance``).

    With ``group`` (the plan's solve groups, 5.2 "Scenes with high complexity"):
    the system of that group's cameras only, from their equations tasks; it
    writes their depths and residuals and returns their new centres (a main
    partner of another group enters the resection at its depths of the
    iteration's start), which :func:`centres_task` writes once all groups
    are solved."""
    t0 = time.perf_counter()
    o = plan.options
    store = open_store(plan.store, "r+")
    whole = group is None
    step = step_name("depth", iteration, None if whole else plan.group_name(group))
    cams = cameras_at(store, iteration - 1)
    main = list(plan.main if whole else plan.solve_groups[group])
    # off the critical path: the resection's inputs are read while the system is summed and solved; the
    # depth and residual maps are written while the centres are resected
    io = ThreadPoolExecutor(1, thread_name_prefix="depfusion-depth-io")
    matches = io.submit(_resection_inputs, plan, iteration, main) if o.centres_resected else None
    try:
        return _depth_task(plan, iteration, equations, final, store, step, cams, main, io, matches, t0, whole)
    finally:
        io.shutdown(wait=True)


def _supporting(plan: Plan) -> list[str]:
    """The supporting cameras with a main partner: their centres are resected from the main cameras' surface."""
    return [c for c in plan.camera_ids if not plan.is_main(c) and plan.pairs_of(c)]


def _keep_gauge(store, plan: Plan, centres, estimated) -> None:
    """Apply to the rows ``estimated`` of ``centres`` (all cameras, in place) the translation and scale
    that fit them to the input centres (workers.centres.keep_gauge: no image fixes those)."""
    rows = [plan.camera_number(c) for c in estimated]
    reference = np.stack([c.C for c in store.cameras()])[rows]
    centres[rows], _ = centres_k.keep_gauge(centres[rows], reference)


def _measured_pixels(store, plan: Plan, cameras) -> dict:
    """Each pair of ``cameras``' measured pixels, ``{pair: (xa, xb)}`` as float64 (N, 2)."""
    matches = {}
    for i in cameras:
        for pair, _, _ in plan.pairs_of(i):
            if pair.name not in matches:
                _, xa, xb = store.read_matches(pair.name)
                matches[pair.name] = (np.ascontiguousarray(xa, np.float64), np.ascontiguousarray(xb, np.float64))
    return matches


def _resection_inputs(plan: Plan, iteration: int, cameras):
    """What the resection of ``cameras`` reads besides their new depths: :func:`_measured_pixels`,
    and, for the main partners outside ``cameras`` (5.2: other solve groups), their depths (float64)
    and labels at the iteration's start, ``{camera: (depth, v)}``."""
    store = open_store(plan.store, "r")
    others = sorted({j for i in cameras for j in plan.partners(i) if plan.is_main(j)} - set(cameras))
    maps = {c: (read_state(store, iteration, c, "depth_interpolated").astype(np.float64),
                read_state(store, iteration, c, "visibility_discontinuity")) for c in others}
    return _measured_pixels(store, plan, cameras), maps


def _depth_task(plan, iteration, equations, final, store, step, cams, main, io, matches, t0, whole=True):
    """The body of :func:`depth_task` for the cameras ``main``; ``io`` runs its writes, ``matches`` is the
    future of :func:`_resection_inputs`; ``whole``: all main cameras (else one solve group: no centres written)."""
    o = plan.options
    tol = o.solver_tolerance_at(iteration, final=final)
    visibilities = [read_state(store, iteration, c, "visibility_discontinuity") for c in main]
    depths0 = [read_state(store, iteration, c, "depth_interpolated") for c in main]
    frozen = {}
    for e in equations:
        frozen.update(e["receipt"].get("frozen", {}))
    selected = _selective_unknowns(store, iteration, main, dict(zip(main, visibilities)), frozen)  # (5.3)
    unknowns = [selected[c] for c in main]
    layout = ds.UnknownLayout.from_visibility(main, unknowns, np.stack([cams[c].C for c in main]))
    normals = _take_normal_blocks(equations)
    x0 = ds.initial_vector(layout, depths0)
    maxiter = max(o.solver_max_iterations_per_camera * len(main), 1000)
    threads = min(2, _cores())  # the reduction runs alone: its products use two threads
    system = ds.normal_system(normals, layout, threads=threads, consume=True)  # (3.19)
    t_build = time.perf_counter()
    x, info = ds.solve_normal(system, x0, tol=tol, maxiter=maxiter, sweep_threads=min(o.num_sweep_threads, _cores()))
    residuals, _ = ds.normal_residual_map(system, x)  # eq. (3.25)
    n_rows, nnz = system.n_rows, system.nnz
    del system
    solution = ds.unpack(x, layout, cameras=[cams[c] for c in main])
    n_fixed = 0
    for k, c in enumerate(main):  # the selective run's fixed pixels keep their depth and residual (5.3)
        fixed = (visibilities[k] >= 1) & (unknowns[k] < 1)
        if fixed.any():
            n_fixed += int(np.count_nonzero(fixed))
            solution.depths[k][fixed] = depths0[k][fixed]
            residuals[k][fixed] = read_state(store, iteration - 1, c, "residual")[fixed]
    del depths0
    centres = np.stack([cams[c].C for c in plan.camera_ids])

    def write_maps():
        names = []
        for k, c in enumerate(main):
            names.append(write_state(store, iteration, c, "depth", solution.depths[k], step=step))
            names.append(write_state(store, iteration, c, "residual", np.asarray(residuals[k], np.float32), step=step))
        return names

    written = io.submit(write_maps)  # (the resection only reads the depths)
    resection = {}
    if o.centres_resected:
        pairs, others = matches.result()  # (5.2: other groups' cameras at their depths of the iteration's start)
        depths = {**dict(zip(main, solution.depths)), **{c: d for c, (d, _) in others.items()}}
        labels = {**dict(zip(main, visibilities)), **{c: v for c, (_, v) in others.items()}}
        estimated = main + (_supporting(plan) if whole else [])  # (5.2: centres_task resects the supporting ones)
        new, resection = _resect_centres(plan, cams, depths, labels, pairs, estimated)
        for c in estimated:
            centres[plan.camera_number(c)] = cams[c].C + o.centre_step * (new[c] - cams[c].C)
        if whole:
            _keep_gauge(store, plan, centres, estimated)
        for k, c in enumerate(main):
            solution.centres[k] = centres[plan.camera_number(c)]
        solution.centre_shift[:] = np.linalg.norm(solution.centres - layout.centres, axis=1)
    for k, c in enumerate(main):
        centres[plan.camera_number(c)] = solution.centres[k]
    arrays = written.result()
    if whole:
        arrays.append(write_state(store, iteration, None, "centres", centres, step=step))
    receipt = {
        "unknowns": int(layout.n_unknowns),
        "fixed": n_fixed,
        "equations": n_rows,
        "nonzeros": nnz,
        "solver": info,
        "centre_shift": {c: float(solution.centre_shift[k]) for k, c in enumerate(main)},
        "resection": resection,
        "build_seconds": t_build - t0,
        "seconds": time.perf_counter() - t0,
    }
    if not whole:  # (5.2) the group's cameras and their new (resected) centres
        receipt["cameras"] = main
        receipt["centres"] = {c: [float(v) for v in solution.centres[k]] for k, c in enumerate(main)}
    store.commit(step, receipt, arrays=arrays)
    return receipt


def _merged_solver(infos: list[dict]) -> dict:
    """One solver receipt for the solve groups' (5.2): the largest iterations and residuals, summed seconds."""
    return {
        "method": infos[0]["method"],
        "iterations": max(i["iterations"] for i in infos),
        "relative_residual": max(i["relative_residual"] for i in infos),
        "initial_relative_residual": max(i["initial_relative_residual"] for i in infos),
        "tolerance": infos[0]["tolerance"],
        "seconds": sum(i["seconds"] for i in infos),
        "converged": all(i["converged"] for i in infos),
        "groups": [{k: i[k] for k in ("iterations", "relative_residual", "seconds", "converged")} for i in infos],
    }


@_task_resources
def centres_task(plan: Plan, iteration: int, groups: list[dict]) -> dict:
    """The centres after the solve groups' depth tasks (5.2), and the depth step's one receipt.

    Each group's task (:func:`depth_task` with ``group``) resected its
    cameras' centres (3.5.5; a partner of another group at its depths of the
    iteration's start); here they are written, and the step ``depth-itKKK`` is
    committed with the groups' receipts merged (sums of unknowns, equations
    and seconds; the solver's largest iterations and residual; ``groups``:
    each receipt).
    """
    t0 = time.perf_counter()
    store = open_store(plan.store, "r+")
    step = step_name("depth", iteration)
    cams = cameras_at(store, iteration - 1)
    new = {c: np.asarray(r["centres"][c], np.float64) for r in groups for c in r["cameras"]}
    centres = np.stack([cams[c].C for c in plan.camera_ids])
    for c in plan.main:
        centres[plan.camera_number(c)] = new[c]
    supporting = _supporting(plan) if plan.options.centres_resected else []
    resected = {}
    if supporting:  # (3.5.5) from the groups' new surfaces, as the whole system's depth task does
        resected = _resect_supporting(plan, store, iteration, cams, supporting, centres)
    if plan.options.centres_resected:
        _keep_gauge(store, plan, centres, list(plan.main) + supporting)
    arrays = [write_state(store, iteration, None, "centres", centres, step=step)]
    shifts = {c: float(np.linalg.norm(centres[plan.camera_number(c)] - cams[c].C)) for c in plan.main}
    total = lambda key: sum(r[key] for r in groups)  # noqa: E731
    receipt = {
        "unknowns": total("unknowns"),
        "fixed": total("fixed"),
        "equations": total("equations"),
        "nonzeros": total("nonzeros"),
        "solver": _merged_solver([r["solver"] for r in groups]),
        "centre_shift": {c: shifts[c] for c in plan.main},
        "resection": {**{c: info for r in groups for c, info in r["resection"].items()}, **resected},
        "build_seconds": total("build_seconds"),
        "centres_seconds": time.perf_counter() - t0,
        "seconds": total("seconds") + time.perf_counter() - t0,
        "groups": [{k: v for k, v in r.items() if k != "centres"} for r in groups],
    }
    store.commit(step, receipt, arrays=arrays)
    return receipt


def _resect_supporting(plan: Plan, store, iteration: int, cams, supporting, centres) -> dict:
    """Resect the ``supporting`` cameras' centres into ``centres`` (in place) from the main partners'
    depths of ``iteration`` (5.2: solved by the groups' depth tasks); returns the resection receipts."""
    partners = sorted({j for c in supporting for j in plan.partners(c)}, key=plan.camera_number)
    depths = {j: read_state(store, iteration, j, "depth").astype(np.float64) for j in partners}
    labels = {j: read_state(store, iteration, j, "visibility_discontinuity") for j in partners}
    matches = _measured_pixels(store, plan, supporting)
    new, info = _resect_centres(plan, cams, depths, labels, matches, supporting)
    for c in supporting:
        centres[plan.camera_number(c)] = cams[c].C + plan.options.centre_step * (new[c] - cams[c].C)
    return info


def _resect_centres(plan: Plan, cams, depths, visibilities, matches, cameras):
    """The centres of ``cameras`` from the lines their matches put them on (3.5.5,
    workers/centres.py); ``depths`` and ``visibilities`` hold the main ones among them and their main
    partners.

    For a match of a pair (i, j) with measured pixels x_i, x_j and the fused
    depths (data pixels only, v = 2) with the centres fixed:

    * when i is main, i's own surface point ``C_i + o`` (``o = lambda_i R_i^T K_i^-1 x_i``)
      must lie on j's ray through x_j: ``C_i`` on the line through
      ``C_j - o`` along that ray (every partner; the only one for a
      supporting j);
    * when j is main, j's surface point at x_j must lie on i's ray through
      x_i: ``C_i`` on the line through that point along i's ray (resection;
      the only one for a supporting i, whose centre the main cameras' surface holds).

    ``matches`` is ``{pair: (x_a, x_b)}`` (:func:`_resection_inputs`; read once, the threads only compute).
    """
    zero = np.zeros(3)
    valid = {c: v == 2 for c, v in visibilities.items()}
    buffers = threading.local()  # each thread's lines, reused for its next camera (fresh pages fault: ~1 ms/MB)

    def lines(n):
        ZU = getattr(buffers, "ZU", None)
        if ZU is None:
            ZU = buffers.ZU = np.empty((2, n_most, 3))
        return ZU[0, :n], ZU[1, :n]

    def size(i):
        return sum(len(matches[pair.name][side]) * (plan.is_main(i) + plan.is_main(j)) for pair, side, j in plan.pairs_of(i))

    n_most = max(size(i) for i in cameras) if cameras else 0

    def resect(i):
        ci = cams[i]
        parts = []
        for pair, side, j in plan.pairs_of(i):
            xa, xb = matches[pair.name]
            parts.append((j, (xa, xb) if side == 0 else (xb, xa)))
        Z, U = lines(size(i))  # the lines, written in place (no concatenation)
        r0 = 0
        for j, (xi, xj) in parts:
            cj = cams[j]
            if plan.is_main(i):
                r1 = r0 + len(xi)
                o = centres_k.surface_points(ci.K, ci.R, zero, depths[i], valid[i], xi, out=Z[r0:r1])
                np.subtract(np.asarray(cj.C, np.float64), o, out=o)
                centres_k.rays(cj.K, cj.R, xj, out=U[r0:r1])
                r0 = r1
            if plan.is_main(j):
                r1 = r0 + len(xi)
                centres_k.surface_points(cj.K, cj.R, cj.C, depths[j], valid[j], xj, out=Z[r0:r1])
                centres_k.rays(ci.K, ci.R, xi, out=U[r0:r1])
                r0 = r1
        try:
            return centres_k.centre_from_lines(Z, U, C0=ci.C)
        except ValueError as exc:  # too few points: keep the centre
            log.warning("centre of %s not resected: %s", i, exc)
            return np.asarray(ci.C, np.float64), {}

    # the kernels release the GIL: the cameras in parallel (the depth task runs alone)
    with ThreadPoolExecutor(max(1, min(2, _cores(), len(cameras)))) as pool:
        results = list(pool.map(resect, cameras))
    new = {i: C for i, (C, _) in zip(cameras, results)}
    info = {i: r for i, (_, r) in zip(cameras, results)}
    return new, info


@_task_resources
def repair_task(plan: Plan, iteration: int, pair_name: str, *after) -> dict:
    """Repair of one pair's correspondences, thesis 3.5.6, with the data
    visibility moving with the matches (3.5.5)."""
    t0 = time.perf_counter()
    store = open_store(plan.store, "r+")
    step = step_name("repair", iteration, pair_name)
    pair = next(p for p in plan.pairs if p.name == pair_name)
    i, j, swapped = _oriented(plan, pair)
    before = cameras_at(store, iteration - 1)
    after_ = cameras_at(store, iteration)
    X, visible = pair_points(store, iteration - 1, pair_name)
    X_in = X
    retriangulated = 0
    if plan.options.centres_resected and any(
        np.any(before[c].C != after_[c].C) for c in (i, j)
    ):  # the centres moved (3.5.5): unrepaired points follow their measurements
        (a, _), xa, xb = store.read_matches(pair_name)
        xi, xj = (xa, xb) if a == i else (xb, xa)
        P = {k: {c: geometry.projection_matrix(cs[c].K, cs[c].R, cs[c].C) for c in (i, j)}
             for k, cs in (("b", before), ("a", after_))}
        X, changed = centres_k.retriangulate(X, P["b"][i], P["b"][j], P["a"][i], P["a"][j], xi, xj)
        retriangulated = int(np.count_nonzero(changed))
    pix = {}
    for c in (i, j):
        cam = before[c]
        _, pix[c] = _project_rounded(cam, X)  # = init_k.project_points, without BLAS
    vis_i = _repair_visibility(plan, store, iteration, i)
    depth_i = read_state(store, iteration, i, "depth")
    j_main = plan.is_main(j)
    vis_j = _repair_visibility(plan, store, iteration, j) if j_main else None
    depth_j = read_state(store, iteration, j, "depth") if j_main else None
    result = repair_k.repair_correspondences(
        X, after_[i], after_[j], pix[i], pix[j], vis_i, vis_j, depth_i, depth_j
    )
    # per-side data visibility of every output row: repaired rows are data in both (3.5.6);
    # the others keep data support where their pixel still has v = 2
    src = result.source
    keep_i = np.zeros(len(src), bool)
    ok = pix[i][src] >= 0
    keep_i[ok] = vis_i.reshape(-1)[pix[i][src][ok]] == 2
    if j_main:
        keep_j = np.zeros(len(src), bool)
        ok = pix[j][src] >= 0
        keep_j[ok] = vis_j.reshape(-1)[pix[j][src][ok]] == 2
    else:
        keep_j = np.ones(len(src), bool)
    side_i = (keep_i & visible[src, 1 if swapped else 0]) | result.moved
    side_j = (keep_j & visible[src, 0 if swapped else 1]) | result.moved
    flags = np.stack([side_j, side_i] if swapped else [side_i, side_j], axis=1)
    arrays = [
        write_state(store, iteration, None, f"pairs/{pair_name}/X", result.X, step=step),
        write_state(store, iteration, None, f"pairs/{pair_name}/visible", flags, step=step),
    ]
    if plan.options.freeze_max_change > 0:  # for the next iteration's selective run (5.3)
        moved = result.moved | (flags != visible[src]).any(axis=1) | sel_k.moved_points(
            result.X, X_in[src], before[i].C, max_change=plan.options.freeze_max_change)
        for c in (i, j) if j_main else (i,):
            _, old = _project_rounded(before[c], X_in[src[moved]])  # where the last solve had the rows
            _, new = _project_rounded(after_[c], result.X[moved])  # where the next one has them
            pixels = np.unique(np.concatenate([old, new]))
            arrays.append(write_state(store, iteration, None, f"pairs/{pair_name}/moved_{c}",
                                      pixels[pixels >= 0].astype(np.int32), step=step))
    receipt = {
        "pair": pair_name,
        "correspondences": int(len(result.X)),
        "repaired": int(result.n_repaired),
        "split": int(result.n_split),
        "retriangulated": retriangulated,
        "seconds": time.perf_counter() - t0,
    }
    store.commit(step, receipt, arrays=arrays)
    return receipt


def _repair_visibility(plan: Plan, store, iteration: int, camera: str):
    """The labels the repair (3.5.6) reads: the solve's (``visibility_discontinuity``), with the pixels
    whose depths were transferred from another camera (5.3) hidden, as they were before the transfer: a
    match there is one that this camera hid, and the repair would move it onto the other camera's
    surface and make it data on both sides (measured on the castle: 3x the repairs, and the data
    pixels' median error 0.089% -> 0.095%)."""
    visibility = read_state(store, iteration, camera, "visibility_discontinuity")
    if plan.options.transfers_at(iteration):
        visibility = np.where(read_state(store, iteration, camera, "transferred") > 0, 0, visibility).astype(
            visibility.dtype)
    return visibility


def _visibility_correspondences(store, plan: Plan, iteration: int, camera: str, cams):
    """The correspondences of ``camera`` as the visibility task uses them (3.5.5, 3.6.1).

    Returns the pixels (M,) of the data-visible ones (this side data-visible and
    in the image; when the other camera is main, also data-visible and in the
    image there), the pixels (L,) of those that are also in the other image and
    their colours there (L, 3) uint8, all pairs concatenated in plan order.
    """
    cam = cams[camera]
    data_all, idx_all, colour_all = [], [], []
    for pair, side, other in plan.pairs_of(camera):
        X, visible = pair_points(store, iteration, pair.name)
        _, idx = _project_rounded(cam, X)
        oc = cams[other]
        _, idx_o = _project_rounded(oc, X)
        other_ok = idx_o >= 0
        flag = visible[:, side] & (idx >= 0)
        if plan.is_main(other):
            flag &= visible[:, 1 - side] & other_ok
        coloured = flag & other_ok
        data_all.append(idx[flag])
        idx_all.append(idx[coloured])
        colour_all.append(store.read_image(other).reshape(-1, 3)[idx_o[coloured]])
    cat = (lambda parts, dt, tail=(): np.concatenate(parts) if parts else np.zeros((0,) + tail, dt))
    return cat(data_all, np.int64), cat(idx_all, np.int64), cat(colour_all, np.uint8, (3,))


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
    shape = (cam.height, cam.width)
    previous = read_state(store, iteration, camera, "visibility_discontinuity")
    discontinuity = read_state(store, iteration, camera, "discontinuity").astype(bool)
    depth = read_state(store, iteration, camera, "depth")
    residual = read_state(store, iteration, camera, "residual")
    image = store.read_image(camera)
    data_idx, colour_idx, colours = _visibility_correspondences(store, plan, iteration, camera, cams)
    data_vis = init_k.data_visibility(data_idx, shape)  # data visibility moved with the matches (3.5.5)
    colour_error = vis_k.image_colour_error(
        image, colour_idx, colours, sigma_image_sq=o.sigma_image_sq
    )  # eq. (3.23)
    histogram = vis_k.invisible_histogram(
        image,
        previous >= 1,
        histogram_bin_width=o.histogram_bin_width,
        histogram_threshold=o.histogram_threshold,
    )  # eqs. (3.27)-(3.28)
    sigma_sq = vis_k.residual_sigma(residual, depth, previous >= 1, sigma_lambda0_sq=o.sigma_lambda0_sq)  # (3.25)-(3.26)
    depth_error = vis_k.depth_error_8(depth, previous >= 1, sigma_sq)  # eq. (3.24)
    penalty = init_k.data_penalty(
        data_vis, alpha=o.alpha, beta=o.beta, data_blur_sigma_px=o.data_blur_sigma_px
    )  # eq. (3.5)
    visibility = vis_k.estimate_visibility(
        data_vis,
        colour_error,
        histogram,
        depth_error,
        penalty,
        maxflow_smoothness=o.maxflow_smoothness,
        discontinuity=discontinuity,
    )  # 3.6.4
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
        # against the visibility maps of the last iterations, newest first (the test of 5.2, service.fusion)
        "changed_since": [int(np.count_nonzero(visibility != read_state(store, k, camera, "visibility")))
                          for k in range(iteration - 1, max(iteration - 1 - o.convergence_lag, -1), -1)],
        "data_hidden": int(np.count_nonzero((data_vis == 2) & (visibility < 2))),
        "seconds": time.perf_counter() - t0,
    }
    store.commit(step, receipt, arrays=arrays)
    return receipt
