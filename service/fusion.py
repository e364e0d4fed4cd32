"""The fusion job: the per-iteration dask graph of thesis chapter 3 and its loop.

Iteration ``k`` (3.7) is one graph, like dask-image's ``label`` (a map over
blocks, then one global step):

    discontinuity-itK-<cam>     per main camera (3.4)
    equations-itK-<cam>         per main camera, after its own and its partners'
                                discontinuity tasks (3.5.1-3.5.3)
    depth-itK                   one reduction: assemble, solve, centres (3.5.4-3.5.5)
    repair-itK-<a>-<b>          per pair (3.5.6)
    visibility-itK-<cam>        per main camera, after the repairs of its pairs (3.6)

preceded once by ``initialise-it000-<cam>`` (3.3); the last iteration ends
with the depth step (3.7: "terminate with step 4"). Tasks get the store path
and an id, read their arrays, write their results and return small receipts;
only receipts and the sparse equation blocks pass through the scheduler. Each
finished iteration is committed as the step ``iteration-itKKK`` whose metadata
holds the iteration's log.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field
from typing import Callable

import dask
from dask import delayed

from storage.store import open_store
from workers.options import FusionOptions

from .plan import Plan, make_plan
from .state import step_name
from .tasks import (
    depth_task,
    discontinuity_task,
    equations_task,
    initialise_task,
    repair_task,
    visibility_task,
)

log = logging.getLogger(__name__)

__all__ = ["FusionResult", "run_fusion", "has_converged", "SCHEDULERS"]

#: Local dask schedulers ``run_fusion`` accepts (a distributed Client is also accepted).
SCHEDULERS = ("threads", "processes", "sync")


@dataclass
class FusionResult:
    store: str
    main: tuple[str, ...]
    iterations: int
    converged: bool
    log: list[dict] = field(default_factory=list)
    seconds: float = 0.0


def _sum_labels(label_lists) -> list[int]:
    """Total pixels per visibility label over cameras."""
    return [sum(labels[k] for labels in label_lists) for k in range(3)]


def has_converged(history: list[dict], options: FusionOptions) -> bool:
    """The termination criterion of 5.2 (an open problem there) on the iteration logs.

    Converged when, in the last iteration, the changed visibility labels and
    the repaired correspondences are both a small fraction of the visible
    pixels and of the correspondences (``max_changed_fraction``), or both
    counts "stop changing": each is within ``convergence_tolerance`` of the
    previous iteration's count.
    """
    if len(history) < 3:  # iteration 0 plus two iterations at least
        return False
    last, before = history[-1], history[-2]
    visible = max(1, sum(last["labels"][1:]))
    small = options.max_changed_fraction
    if last["changed_labels"] / visible < small and last["repaired"] / max(1, last["correspondences"]) < small:
        return True
    tol = options.convergence_tolerance

    def steady(key):
        a, b = last[key], before[key]
        return abs(a - b) <= tol * max(a, b, 1)

    return steady("changed_labels") and steady("repaired")


def _iteration_graph(plan: Plan, k: int, thresholds: dict, final: bool):
    """Delayed tasks of iteration ``k`` keyed ``<stage>-itKKK[-<id>]``."""
    disc = {
        c: delayed(discontinuity_task, pure=False)(plan, k, c, thresholds.get(c), dask_key_name=step_name("discontinuity", k, c))
        for c in plan.main
    }
    eqs = {}
    for c in plan.main:
        deps = [disc[c]] + [disc[j] for j in plan.partners(c) if j in disc]
        eqs[c] = delayed(equations_task, pure=False)(plan, k, c, *deps, dask_key_name=step_name("equations", k, c))
    solve = delayed(depth_task, pure=False)(plan, k, list(eqs.values()), dask_key_name=step_name("depth", k))
    repairs = {
        p.name: delayed(repair_task, pure=False)(plan, k, p.name, solve, dask_key_name=step_name("repair", k, p.name))
        for p in plan.pairs
    }
    vis = {}
    if not final:
        for c in plan.main:
            deps = [repairs[p.name] for p, _, _ in plan.pairs_of(c)]
            vis[c] = delayed(visibility_task, pure=False)(
                plan, k, c, solve, *deps, dask_key_name=step_name("visibility", k, c)
            )
    return disc, eqs, solve, repairs, vis


def _compute(objs, scheduler):
    if scheduler is None or isinstance(scheduler, str):
        return dask.compute(objs, scheduler=scheduler or "threads")[0]
    return scheduler.compute(objs, sync=True)  # a distributed.Client


def run_fusion(
    store_path,
    options: FusionOptions | None = None,
    *,
    main_cameras=None,
    scheduler="threads",
    progress: Callable[[dict], None] | None = None,
) -> FusionResult:
    """Fuse the correspondences of a store into depth and visibility maps (thesis ch. 3).

    Parameters
    ----------
    store_path : path
        An ingested store (``depfusion ingest``), opened read-write.
    options : FusionOptions, optional
        Every constant; defaults are the thesis'.
    main_cameras : sequence of str, optional
        Main cameras (3.2); chosen automatically when None.
    scheduler : {"threads", "processes", "sync"} or distributed.Client
        Where the tasks run.
    progress : callable, optional
        Called with each iteration's log entry.
    """
    t_start = time.perf_counter()
    options = (options or FusionOptions()).check()
    if isinstance(scheduler, str) and scheduler not in SCHEDULERS:
        raise ValueError(f"scheduler must be one of {', '.join(SCHEDULERS)} or a distributed Client, got {scheduler!r}")
    store = open_store(store_path, "r+")
    plan = make_plan(store, options, main_cameras=main_cameras)
    log.info("fusion of %s: main cameras %s, %d pairs", store.path, ", ".join(plan.main), len(plan.pairs))

    t0 = time.perf_counter()
    init = {c: delayed(initialise_task, pure=False)(plan, c, dask_key_name=step_name("initialise", 0, c)) for c in plan.main}
    init_receipts = _compute(list(init.values()), scheduler)
    entry0 = {
        "iteration": 0,
        "labels": _sum_labels([r["labels"] for r in init_receipts]),
        "correspondences": sum(r["correspondences"] for r in init_receipts),
        "seconds": {"initialise": time.perf_counter() - t0},
    }
    store.commit(step_name("iteration", 0), entry0)
    history = [entry0]
    if progress:
        progress(entry0)

    thresholds: dict = {}
    converged = False
    k = 0
    while k < options.num_iterations:
        k += 1
        final = k == options.num_iterations or converged
        t0 = time.perf_counter()
        disc, eqs, solve, repairs, vis = _iteration_graph(plan, k, thresholds, final)
        graph = {"disc": list(disc.values()), "solve": solve, "repairs": list(repairs.values()), "vis": list(vis.values())}
        out = _compute(graph, scheduler)
        equations = [store.committed(step_name("equations", k, c)) for c in plan.main]
        seconds = time.perf_counter() - t0
        if k == 1:
            thresholds = {r["camera"]: r["threshold"] for r in out["disc"]}
        stage_seconds = {
            "discontinuity": sum(r["seconds"] for r in out["disc"]),
            "equations": sum(e["metadata"]["seconds"] for e in equations if e),
            "depth": out["solve"]["seconds"],
            "repair": sum(r["seconds"] for r in out["repairs"]),
            "visibility": sum(r["seconds"] for r in out["vis"]),
            "wall": seconds,
        }
        n_corr = sum(r["correspondences"] for r in out["repairs"])
        repaired = sum(r["repaired"] for r in out["repairs"])
        split = sum(r["split"] for r in out["repairs"])
        labels_now = {r["camera"]: r["labels"] for r in (out["vis"] or out["disc"])}
        changed = sum(r.get("changed", 0) for r in out["vis"])
        entry = {
            "iteration": k,
            "final": final,
            "labels": _sum_labels(list(labels_now.values())),
            "labels_per_camera": labels_now,
            "changed_labels": changed,
            "repaired": repaired,
            "split": split,
            "correspondences": n_corr,
            "solver": out["solve"]["solver"],
            "unknowns": out["solve"]["unknowns"],
            "centre_shift": out["solve"]["centre_shift"],
            "seconds": stage_seconds,
        }
        store.commit(step_name("iteration", k), entry)
        history.append(entry)
        if progress:
            progress(entry)
        if final:
            break
        converged = k >= options.min_iterations and has_converged(history, options)
    result = FusionResult(str(store.path), plan.main, k, converged, history, time.perf_counter() - t_start)
    store.commit(
        "fusion",
        {"main_cameras": list(plan.main), "iterations": k, "converged": converged, "options": options.to_dict(),
         "seconds": result.seconds},
    )
    return result
