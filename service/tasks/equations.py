"""The equations task of one main camera (thesis 3.5.1-3.5.3): its rows, reduced to a normal block."""

from __future__ import annotations

import time

import numpy as np

from depfusion.storage.store import open_store
from depfusion.workers import correspondences as corr_k
from depfusion.workers import depth as ds
from depfusion.workers import selective as sel_k

from ..plan import Plan
from ..state import cameras_at, pair_points, read_state, step_name, write_state
from ._common import _task_resources


def _owned_pairs(plan: Plan, camera: str):
    """Pairs whose projective equations the equations task of ``camera`` builds, as
    ``(pair, i, j, first, last)`` with ``i = camera``: each correspondence once, by the
    main camera :meth:`Plan.owned` gives (balanced, :func:`service.plan.balanced_owners`)."""
    for pair, first, last in plan.owned(camera):
        a, b = pair.cameras
        yield pair, camera, (b if a == camera else a), first, last


def selective_unknowns(store, iteration: int, cameras, visibilities: dict, frozen: dict) -> dict:
    """``visibilities`` with the selective run's fixed pixels set to 0 (5.3,
    :func:`workers.selective.selective_unknowns`) for the cameras whose discontinuity receipt
    counted fixed pixels (``frozen``); ``visibilities`` itself when none did."""
    actives = {c: read_state(store, iteration, c, "active").astype(bool) for c in cameras if frozen.get(c, 0)}
    return sel_k.selective_unknowns(visibilities, actives)


def _fixed_depths(store, iteration: int, visibilities: dict, unknowns: dict):
    """The fixed pixels (flat bool) and their depths (flat float64, ``depth_interpolated``) per camera."""
    fixed, values = {}, {}
    for c, vis in visibilities.items():
        f = sel_k.fixed_pixels(vis, unknowns[c])
        if f.any():
            fixed[c] = f.reshape(-1)
            values[c] = read_state(store, iteration, c, "depth_interpolated").astype(np.float64).reshape(-1)
    return fixed, values


def _partner_maps(store, plan: Plan, iteration: int, camera: str, owned):
    """The labels of the main cameras of ``camera``'s system that its pairs touch, and the
    ``(depth_interpolated, labels)`` of the main cameras of other solve groups (5.2: their current
    depths are known, 3.14)."""
    visibilities = {camera: read_state(store, iteration, camera, "visibility_discontinuity")}
    others = {}
    for _, _, j, _, _ in owned:
        if plan.solved_with(camera, j) and j not in visibilities:
            visibilities[j] = read_state(store, iteration, j, "visibility_discontinuity")
        elif plan.is_main(j) and j not in others:
            others[j] = (read_state(store, iteration, j, "depth_interpolated"),
                         read_state(store, iteration, j, "visibility_discontinuity"))
    return visibilities, others


def _pair_rows(plan: Plan, cams, X, i, j, visibilities, others, interior):
    """The projective (2.49) / (3.14) and data (2.50) rows of one owned share of a pair, and the
    correspondences they use; ``interior`` (5.3, or None): no rows for matches on fixed depths only."""
    o = plan.options
    visibility = visibilities[i]
    ci, cj = cams[i], cams[j]
    xi, pi = corr_k.project_rounded(ci, X)  # eq. (3.13)
    xj, pj = corr_k.project_rounded(cj, X)
    j_main = plan.solved_with(i, j)
    vis_j = visibilities[j] if j_main else None
    depth_j = ds.known_depths(*others[j], xj, pj) if j in others else None  # (5.2) another group's
    if interior is not None:  # (5.3) no rows for matches whose every entry would be a fixed depth
        use = sel_k.matches_with_unknowns(pi, pj, interior.get(i), interior.get(j), j_solved=j_main)
        if not use.all():
            X, xi, pi, xj, pj = X[use], xi[use], pi[use], xj[use], pj[use]
            depth_j = None if depth_j is None else depth_j[use]
    block = ds.projective_equations(
        ci, cj, X, pi, pj, visibility, vis_j, j_is_main=j_main, sigma_lambda=o.sigma_lambda,
        subpixel_i=xi, subpixel_j=xj, depth_j=depth_j,
    )  # eqs. (2.49), (3.14)
    blocks = [block, ds.data_equations(ci, X, pi, visibility, subpixel=xi, sigma_lambda=o.sigma_lambda)]  # (2.50)
    if j_main:
        blocks.append(ds.data_equations(cj, X, pj, vis_j, subpixel=xj, sigma_lambda=o.sigma_lambda))
    return blocks, block.n_rows // (2 if j_main else 1)


def _selective(store, iteration: int, touched, visibilities: dict, frozen: dict):
    """The layout's labels (:func:`selective_unknowns`) and, under the selective run (5.3), the fixed
    pixels, their depths and the fixed windows' interiors (:func:`workers.selective.fixed_interior`,
    flat) per camera (None, None, None without fixed pixels)."""
    unknowns = selective_unknowns(store, iteration, touched, visibilities, frozen)
    if unknowns is visibilities:
        return unknowns, None, None, None
    fixed, values = _fixed_depths(store, iteration, visibilities, unknowns)  # fixed depths go to the right side
    interior = {c: sel_k.fixed_interior(f.reshape(visibilities[c].shape)).reshape(-1) for c, f in fixed.items()}
    return unknowns, fixed, values, interior


def _camera_rows(plan: Plan, store, iteration: int, camera: str, cams, owned, visibilities, others, interior):
    """All rows the task builds: the surface model's, then each owned pair share's (:func:`_pair_rows`);
    with the model-order map, the surface rows and the correspondences used."""
    o = plan.options
    surface, order = ds.surface_equations(
        visibilities[camera], read_state(store, 0, camera, "contrast"), camera=camera, surface_order=o.surface_order,
        smoothing_sigma=o.smoothing_sigma)
    blocks = [surface]
    n_corr = 0
    for pair, i, j, first, last in owned:
        X, _ = pair_points(store, iteration - 1, pair.name)
        X = X[round(first * len(X)) : round(last * len(X))]  # this task's share of the pair
        rows, n = _pair_rows(plan, cams, X, i, j, visibilities, others, interior)
        blocks += rows
        n_corr += n
    return blocks, order, surface.n_rows, n_corr


@_task_resources
def equations_task(plan: Plan, iteration: int, camera: str, *after) -> dict:
    """Equation blocks of one main camera, thesis 3.5.1-3.5.3: the surface model
    rows with order fallback (2.31), (2.37), (2.41) and the projective rows
    (2.49) / (3.14) and data rows (2.50) of the pairs it owns, reduced here (in
    parallel over cameras) to their normal-equation block ``A^T A``, ``A^T b``
    (3.19) over the cameras they touch. Returns that block (for the solve) and
    writes the model-order map."""
    t0 = time.perf_counter()
    store = open_store(plan.store, "r+")
    step = step_name("equations", iteration, camera)
    cams = cameras_at(store, iteration - 1)
    owned = list(_owned_pairs(plan, camera))
    visibilities, others = _partner_maps(store, plan, iteration, camera, owned)
    touched = [c for c in plan.main if c in visibilities]  # system order
    frozen = {r["camera"]: r.get("frozen", 0) for r in after if isinstance(r, dict) and "camera" in r}
    unknowns, fixed, values, interior = _selective(store, iteration, touched, visibilities, frozen)
    blocks, order, surface_rows, n_corr = _camera_rows(plan, store, iteration, camera, cams, owned, visibilities,
                                                       others, interior)
    t_rows = time.perf_counter()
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
