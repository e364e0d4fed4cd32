"""The depth tasks (thesis 3.5.4-3.5.5): the coupled solve over the main cameras, or one solve group's
(5.2), and the centres after the groups; the centres resected from the new surface (3.5.5)."""

from __future__ import annotations

import time
from concurrent.futures import ThreadPoolExecutor

import numpy as np

from depfusion.storage.store import open_store
from depfusion.workers import centres as centres_k
from depfusion.workers import depth as ds
from depfusion.workers import selective as sel_k

from ..plan import Plan
from ..state import cameras_at, read_state, step_name, write_state
from ._common import _cores, _task_resources
from .equations import selective_unknowns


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


def _supporting(plan: Plan) -> list[str]:
    """The supporting cameras with a main partner: their centres are resected from the main cameras' surface."""
    return [c for c in plan.camera_ids if not plan.is_main(c) and plan.pairs_of(c)]


def _keep_gauge(store, plan: Plan, centres, estimated) -> None:
    """Apply to the rows ``estimated`` of ``centres`` (all cameras, in place) the translation and scale
    that fit them to the input centres (depfusion.workers.centres.keep_gauge: no image fixes those)."""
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


def _resect(plan: Plan, cams, depths, visibilities, matches, cameras):
    """:func:`workers.centres.resection_step` of ``cameras`` with their pairs' measured pixels ``matches``
    (:func:`_measured_pixels`), in two threads at most (the depth task runs alone)."""
    links = {}
    for i in cameras:
        links[i] = []
        for pair, side, j in plan.pairs_of(i):
            xa, xb = matches[pair.name]
            links[i].append((j, *((xa, xb) if side == 0 else (xb, xa))))
    return centres_k.resection_step(cameras, cams, depths, visibilities, links, main=set(plan.main),
                                    threads=min(2, _cores(), len(cameras)))


def _resect_supporting(plan: Plan, store, iteration: int, cams, supporting, centres) -> dict:
    """Resect the ``supporting`` cameras' centres into ``centres`` (in place) from the main partners'
    depths of ``iteration`` (5.2: solved by the groups' depth tasks); returns the resection receipts."""
    partners = sorted({j for c in supporting for j in plan.partners(c)}, key=plan.camera_number)
    depths = {j: read_state(store, iteration, j, "depth").astype(np.float64) for j in partners}
    labels = {j: read_state(store, iteration, j, "visibility_discontinuity") for j in partners}
    new, info = _resect(plan, cams, depths, labels, _measured_pixels(store, plan, supporting), supporting)
    for c in supporting:
        centres[plan.camera_number(c)] = new[c]
    return info


@_task_resources
def depth_task(plan: Plan, iteration: int, equations: list[dict], final: bool = False,
               group: int | None = None) -> dict:
    """The coupled depth system over all main cameras, thesis 3.5.4-3.5.5: one
    reduction that sums the cameras' normal-equation blocks
    (3.15), (3.19), solves them warm-started from the interpolated depths, and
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


def _solve(plan: Plan, iteration: int, equations, final, layout, depths0, n_cameras):
    """Sum the equations tasks' blocks (3.15), (3.19) and solve them from the interpolated depths;
    returns the solution vector, the solver's receipt, the residual maps (3.25), the system's rows
    and nonzeros and the time the system was built."""
    o = plan.options
    tol = o.solver_tolerance_at(iteration, final=final)
    normals = _take_normal_blocks(equations)
    x0 = ds.initial_vector(layout, depths0)
    maxiter = max(o.solver_max_iterations_per_camera * n_cameras, 1000)
    threads = min(2, _cores())  # the reduction runs alone: its products use two threads
    system = ds.normal_system(normals, layout, threads=threads, consume=True)  # (3.19)
    t_build = time.perf_counter()
    x, info = ds.solve_normal(system, x0, tol=tol, maxiter=maxiter, sweep_threads=min(o.num_sweep_threads, _cores()))
    residuals, _ = ds.normal_residual_map(system, x)  # eq. (3.25)
    n_rows, nnz = system.n_rows, system.nnz
    del system
    return x, info, residuals, n_rows, nnz, t_build


def _depth_task(plan, iteration, equations, final, store, step, cams, main, io, matches, t0, whole=True):
    """The body of :func:`depth_task` for the cameras ``main``; ``io`` runs its writes, ``matches`` is the
    future of :func:`_resection_inputs`; ``whole``: all main cameras (else one solve group: no centres written)."""
    visibilities = [read_state(store, iteration, c, "visibility_discontinuity") for c in main]
    depths0 = [read_state(store, iteration, c, "depth_interpolated") for c in main]
    frozen = {}
    for e in equations:
        frozen.update(e["receipt"].get("frozen", {}))
    selected = selective_unknowns(store, iteration, main, dict(zip(main, visibilities)), frozen)  # (5.3)
    unknowns = [selected[c] for c in main]
    layout = ds.UnknownLayout.from_visibility(main, unknowns, np.stack([cams[c].C for c in main]))
    x, info, residuals, n_rows, nnz, t_build = _solve(plan, iteration, equations, final, layout, depths0, len(main))
    solution = ds.unpack(x, layout, cameras=[cams[c] for c in main])
    n_fixed = _keep_fixed(store, iteration, main, solution.depths, residuals, visibilities, unknowns, depths0)
    del depths0
    # written while the centres are resected (which only reads the depths)
    written = io.submit(_write_maps, store, iteration, main, solution.depths, residuals, step)
    centres, resection = _new_centres(plan, store, cams, main, solution, layout, visibilities, matches, whole)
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


def _keep_fixed(store, iteration: int, main, depths, residuals, visibilities, unknowns, depths0) -> int:
    """The selective run's fixed pixels keep their depth and their last residual (5.3,
    :func:`workers.selective.keep_fixed`), in place; returns their count."""
    n_fixed = 0
    for k, c in enumerate(main):
        fixed = sel_k.fixed_pixels(visibilities[k], unknowns[k])
        if fixed.any():
            n_fixed += sel_k.keep_fixed(depths[k], residuals[k], fixed, depths0[k],
                                        read_state(store, iteration - 1, c, "residual"))
    return n_fixed


def _write_maps(store, iteration: int, main, depths, residuals, step: str) -> list[str]:
    """Write the solved depths and residuals of ``main``; returns the arrays' names."""
    names = []
    for k, c in enumerate(main):
        names.append(write_state(store, iteration, c, "depth", depths[k], step=step))
        names.append(write_state(store, iteration, c, "residual", np.asarray(residuals[k], np.float32), step=step))
    return names


def _new_centres(plan: Plan, store, cams, main, solution, layout, visibilities, matches, whole):
    """Every camera's centre after the solve of ``main`` (3.5.5): resected from the new surface
    (with ``whole`` also the supporting cameras', and the gauge kept), or the input's when
    ``estimate_centres`` is off; ``solution``'s centres and shifts are updated. Returns the centres
    (all cameras) and the resection receipts."""
    centres = np.stack([cams[c].C for c in plan.camera_ids])
    resection = {}
    if plan.options.centres_resected:
        pairs, others = matches.result()  # (5.2: other groups' cameras at their depths of the iteration's start)
        depths = {**dict(zip(main, solution.depths)), **{c: d for c, (d, _) in others.items()}}
        labels = {**dict(zip(main, visibilities)), **{c: v for c, (_, v) in others.items()}}
        estimated = main + (_supporting(plan) if whole else [])  # (5.2: centres_task resects the supporting ones)
        new, resection = _resect(plan, cams, depths, labels, pairs, estimated)
        for c in estimated:
            centres[plan.camera_number(c)] = new[c]
        if whole:
            _keep_gauge(store, plan, centres, estimated)
        for k, c in enumerate(main):
            solution.centres[k] = centres[plan.camera_number(c)]
        solution.centre_shift[:] = np.linalg.norm(solution.centres - layout.centres, axis=1)
    for k, c in enumerate(main):
        centres[plan.camera_number(c)] = solution.centres[k]
    return centres, resection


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
