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
holds the iteration's log; ``iteration-it000`` also holds the plan (main
cameras and options), so ``resume=True`` can continue from the last committed
iteration with nothing but the store: the history of the convergence test,
the discontinuity thresholds delta_0 of iteration 1 (its committed receipts)
and all arrays are read back from it.

Every task's result goes to the store before its receipt returns, so a task
may run twice (a retry after a lost worker) and an interrupted iteration is
simply run again. A ``FusionMonitor`` sees every finished task (progress,
job state) and may stop the run between tasks (cancel).
"""

from __future__ import annotations

import functools
import logging
import re
import time
from dataclasses import dataclass, field
from typing import Callable

import dask
from dask import delayed
from dask.callbacks import Callback
from dask.utils import key_split

from depfusion.storage import jobstate
from depfusion.storage.store import StoreError, open_store
from depfusion.workers.options import FusionOptions

from .plan import Plan, make_plan
from .spans import IterationSpans
from .state import step_name
from .tasks import (
    centres_task,
    depth_task,
    discontinuity_task,
    equations_task,
    initialise_task,
    repair_task,
    visibility_task,
)
from .tasks.visibility import CONVERGENCE_LAG

log = logging.getLogger(__name__)

__all__ = [
    "FusionResult",
    "FusionMonitor",
    "FusionStopped",
    "SchedulerLost",
    "run_fusion",
    "has_converged",
    "committed_history",
    "SCHEDULERS",
    "STAGES",
    "FUSION_STEP",
]

#: Local dask schedulers ``run_fusion`` accepts (a distributed Client is also accepted).
SCHEDULERS = ("threads", "processes", "sync")
#: Stages in the order they run within an iteration (their task-key prefixes).
STAGES = ("initialise", "discontinuity", "equations", "depth", "repair", "visibility")
#: Step names the fusion commits (a new run uncommits them all first).
FUSION_STEP = re.compile(r"^(?:(?:%s|iteration)-it\d{3}(?:-.*)?|fusion)$" % "|".join(STAGES))
#: Retries of a task that raised (a task lost with its worker is rescheduled by dask anyway).
TASK_RETRIES = 1
_POLL = 0.2  # seconds between looks at a distributed computation


class FusionStopped(Exception):
    """Raised by a monitor's :meth:`FusionMonitor.check` to stop the run (e.g. a cancel request)."""


class SchedulerLost(RuntimeError):
    """The distributed scheduler went away while tasks were running."""


class FusionMonitor:
    """Hooks the fusion calls; the defaults do nothing. Must be cheap: called per task."""

    def begin_iteration(self, iteration: int, totals: dict[str, int]) -> None:
        """Iteration ``iteration`` starts with ``totals[stage]`` tasks per stage."""

    def task_done(self, key: str) -> None:
        """Task ``key`` (``<stage>-itKKK[-<id>]``) finished and committed."""

    def end_iteration(self, entry: dict) -> None:
        """Iteration committed; ``entry`` is its log (``iteration-itKKK`` metadata)."""

    def check(self) -> None:
        """Raise :class:`FusionStopped` to stop before the next task."""


@dataclass
class FusionResult:
    store: str
    main: tuple[str, ...]
    iterations: int
    converged: bool
    log: list[dict] = field(default_factory=list)
    seconds: float = 0.0
    resumed_from: int | None = None


def _sum_labels(label_lists) -> list[int]:
    """Total pixels per visibility label over cameras."""
    return [sum(labels[k] for labels in label_lists) for k in range(3)]


def has_converged(history: list[dict], options: FusionOptions, *, lag: int = CONVERGENCE_LAG) -> bool:
    """The termination criterion of 5.2 (an open problem there) on the iteration logs.

    Two quantities must have settled in the last iteration: the visibility
    labels and the repaired correspondences (the thesis' suggestion, "when the
    number of repaired correspondences does not change over a number of
    iterations"). Each has settled when it is a small fraction
    (``max_changed_fraction``) of the visible pixels / the correspondences, or
    when its count "stopped changing": within ``convergence_tolerance`` of the
    count of one of the ``lag`` previous iterations. The changed
    labels are the pixels whose label differs from the nearest of the last
    ``lag`` visibility maps (``changed_since``; logs without it
    use ``changed_labels``), so a label map that alternates between two states
    (period 2, with the default lag) counts as settled, and so do repair
    counts that alternate. ``lag`` is ``CONVERGENCE_LAG``
    (depfusion.service.tasks.visibility), as many maps as the visibility task counts against.
    """
    if len(history) < 3:  # iteration 0 plus two iterations at least
        return False
    last = history[-1]
    earlier = [e for e in history[-1 - lag:-1] if "changed_labels" in e and "repaired" in e]
    visible = max(1, sum(last["labels"][1:]))
    small = options.max_changed_fraction
    tol = options.convergence_tolerance
    since = list(last.get("changed_since") or [])[:lag]
    labels_changed = min(since) if since else last["changed_labels"]

    def steady(key):
        a = last[key]
        return any(abs(a - e[key]) <= tol * max(a, e[key], 1) for e in earlier)

    labels = labels_changed / visible < small or steady("changed_labels")
    repairs = last["repaired"] / max(1, last["correspondences"]) < small or steady("repaired")
    return labels and repairs


def _iteration_graph(plan: Plan, k: int, thresholds: dict, final: bool):
    """Delayed tasks of iteration ``k`` keyed ``<stage>-itKKK[-<id>]``, each in its stage's span (dashboard)."""
    task = IterationSpans(k).task
    disc = {
        c: task("discontinuity", discontinuity_task)(plan, k, c, thresholds.get(c), final, dask_key_name=step_name("discontinuity", k, c))
        for c in plan.main
    }
    eqs = {}
    for c in plan.main:
        deps = [disc[c]] + [disc[j] for j in plan.partners(c) if j in disc]
        eqs[c] = task("equations", equations_task)(plan, k, c, *deps, dask_key_name=step_name("equations", k, c))
    parts = []  # the solve groups' depth tasks (5.2), then one task for the centres
    if plan.grouped:
        parts = [task("depth", depth_task)(plan, k, [eqs[c] for c in members], final, g,
                                           dask_key_name=step_name("depth", k, plan.group_name(g)))
                 for g, members in enumerate(plan.solve_groups)]
        solve = task("depth", centres_task)(plan, k, parts, dask_key_name=step_name("depth", k))
    else:
        solve = task("depth", depth_task)(plan, k, list(eqs.values()), final, dask_key_name=step_name("depth", k))
    repairs = {
        p.name: task("repair", repair_task)(plan, k, p.name, solve, dask_key_name=step_name("repair", k, p.name))
        for p in plan.pairs
    }
    vis = {}
    if not final:
        for c in plan.main:
            deps = [repairs[p.name] for p, _, _ in plan.pairs_of(c)]
            vis[c] = task("visibility", visibility_task)(
                plan, k, c, solve, *deps, dask_key_name=step_name("visibility", k, c)
            )
    return disc, eqs, parts, solve, repairs, vis


class _LocalCallback(Callback):
    """Per-task hook for dask's local schedulers (runs in the scheduling thread)."""

    def __init__(self, monitor: FusionMonitor):
        super().__init__()
        self.monitor = monitor

    def _posttask(self, key, result, dsk, state, worker_id):
        self.monitor.task_done(key if isinstance(key, str) else str(key))
        self.monitor.check()


def _compute(tasks: list, scheduler, monitor: FusionMonitor, *, keep: list[bool] | None = None) -> list:
    """Run delayed ``tasks``; results of those with ``keep`` (default all), None for the others.

    With a distributed Client every task is a future, polled every 0.2 s: the
    monitor sees each one finish and may stop the run (the futures are then
    cancelled); a task that raised is retried once; losing the scheduler raises
    :class:`SchedulerLost`. A finished task whose result is not kept is
    released at once, so the workers free it as soon as its dependents have
    run (the equations tasks' normal blocks: once the depth task has summed
    them, not at the end of the iteration).
    """
    keep = keep or [True] * len(tasks)
    if scheduler is None or isinstance(scheduler, str):
        monitor.check()
        with _LocalCallback(monitor):
            out = dask.compute(*tasks, scheduler=scheduler or "threads")
        return [r if k else None for r, k in zip(out, keep)]
    client = scheduler
    futures = client.compute(tasks, retries=TASK_RETRIES)
    unwanted = {f.key for f, k in zip(futures, keep) if not k}
    try:
        pending = list(futures)
        while pending:
            monitor.check()
            still = []
            for f in pending:
                status = f.status
                if status == "finished":
                    monitor.task_done(str(f.key))
                    if f.key in unwanted:  # the scheduler keeps it for its dependents, then frees it
                        f.release()
                elif status == "error":
                    f.result()  # raises the task's exception
                elif status == "cancelled":
                    raise SchedulerLost(f"task {f.key} was cancelled: lost the connection to the dask scheduler "
                                        f"{client.scheduler.address if client.scheduler else ''}".rstrip())
                else:  # pending, or "lost" with its worker: the scheduler computes it again
                    still.append(f)
            if still and len(still) == len(pending):
                if client.status not in ("running", "connecting", "newly-created"):
                    raise SchedulerLost(f"dask client is {client.status}: lost the dask scheduler")
                time.sleep(_POLL)
            pending = still
        wanted = [f for f, k in zip(futures, keep) if k]
        results = iter(client.gather(wanted))
        return [next(results) if k else None for k in keep]
    except BaseException:
        try:
            client.cancel(futures)
        except Exception:  # noqa: BLE001 - the scheduler may be gone; nothing left to cancel then
            pass
        raise


def committed_history(store) -> list[dict]:
    """Logs of the committed iterations 0, 1, ... up to the first gap (the resume point)."""
    history = []
    while True:
        record = store.committed(step_name("iteration", len(history)))
        if record is None:
            return history
        history.append(record["metadata"])


def _plan_record(plan: Plan, options: FusionOptions) -> dict:
    return {"main_cameras": list(plan.main), "options": options.to_dict(), "coverage": plan.coverage}


def _resume_state(store, plan: Plan, options: FusionOptions):
    """History and thresholds of the committed iterations, checked against the plan."""
    history = committed_history(store)
    if not history:
        return history, {}
    recorded = history[0].get("plan")
    if recorded is not None and (  # (options added since the store was fused count as their defaults)
            recorded["main_cameras"] != list(plan.main)
            or FusionOptions.from_dict(recorded["options"], source=f"{store.location} iteration-it000.plan") != options):
        raise StoreError(
            f"{store.location}: iteration-it000.plan = {recorded}: the committed iterations were fused with other "
            "main cameras or options; resume with the job's own (depfusion resume reads them from the store) "
            "or start over with depfusion run --overwrite"
        )
    thresholds = {}
    if len(history) > 1:
        for c in plan.main:
            rec = store.committed(step_name("discontinuity", 1, c))
            if rec is None:
                raise StoreError(f"{store.location}: commits/{step_name('discontinuity', 1, c)} = missing: "
                                 "iteration 1 is committed without its discontinuity thresholds")
            thresholds[c] = rec["metadata"]["threshold"]
    return history, thresholds


def _stage_record(receipts: list[dict], seconds_key="seconds", counts=()) -> dict:
    rec = {"tasks": len(receipts), "seconds": float(sum(r.get(seconds_key, 0.0) for r in receipts))}
    for c in counts:
        rec[c] = sum(r.get(c, 0) for r in receipts)
    return rec


class _LeaseMonitor(FusionMonitor):
    """``monitor``, and a stop (:class:`service.lease.LeaseLost`) once the store's lock is lost."""

    def __init__(self, monitor: FusionMonitor, lease):
        self.monitor, self.lease = monitor, lease

    def begin_iteration(self, iteration, totals):
        self.monitor.begin_iteration(iteration, totals)

    def task_done(self, key):
        self.monitor.task_done(key)

    def end_iteration(self, entry):
        self.monitor.end_iteration(entry)

    def check(self):
        self.lease.check()
        self.monitor.check()


def _holding_the_lock(fuse):
    """:func:`run_fusion` holds the store's lock (:mod:`service.lease`) for its whole run, as every
    command does: the caller's ``lease``, or its own, taken here (a stale one only with ``resume``)."""

    @functools.wraps(fuse)
    def run(store_path, *args, lease=None, **kwargs):
        from .lease import acquire, new_job_id

        own = None
        if lease is None:
            store = open_store(store_path, "r+")
            resume = bool(kwargs.get("resume"))
            job_id = (jobstate.read_job(store) or {}).get("job_id") if resume else None
            own = lease = acquire(store, job_id or new_job_id(), take_stale=resume)
        kwargs["monitor"] = _LeaseMonitor(kwargs.get("monitor") or FusionMonitor(), lease)
        try:
            return fuse(store_path, *args, **kwargs)
        finally:
            if own is not None:
                own.release()

    return run


def _options_and_plans(store, options, main_cameras, resume):
    """The checked options (with ``resume`` and None: those recorded in ``iteration-it000``), the plan
    and the final iteration's plan (5.2: the coupled system with ``coupled_final_solve``)."""
    if resume and options is None:
        first = store.committed(step_name("iteration", 0))
        plan_rec = (first or {}).get("metadata", {}).get("plan")
        if plan_rec:
            options = FusionOptions.from_dict(plan_rec["options"], source=f"{store.location} iteration-it000")
            main_cameras = main_cameras if main_cameras is not None else plan_rec["main_cameras"]
    options = (options or FusionOptions()).check()
    plan = make_plan(store, options, main_cameras=main_cameras)
    final_plan = (make_plan(store, options, main_cameras=plan.main, grouped=False)  # (5.2) the last solve coupled
                  if plan.grouped and options.coupled_final_solve else plan)
    log.info("fusion of %s: main cameras %s (%d of %d), %d pairs; the main cameras' pairs hold %.1f%% of the "
             "correspondences", store.location, ", ".join(plan.main), len(plan.main), len(plan.camera_ids),
             len(plan.pairs), 100 * plan.coverage)
    return options, plan, final_plan


def _start(store, plan: Plan, options: FusionOptions, resume: bool):
    """History and thresholds to continue from: the committed ones with ``resume``, else none (every
    fusion step of an earlier run uncommitted)."""
    if resume:
        history, thresholds = _resume_state(store, plan, options)
        if history:
            log.info("resuming %s after committed iteration %d", store.location, len(history) - 1)
        return history, thresholds
    for name in store.steps():
        if FUSION_STEP.match(name):
            store.uncommit(name)
    return [], {}


def _initialise(store, plan: Plan, options: FusionOptions, scheduler, monitor: FusionMonitor) -> dict:
    """Iteration 0 (3.3): the initialisation tasks; returns its log entry (with the plan)."""
    t0 = time.perf_counter()
    monitor.begin_iteration(0, {"initialise": len(plan.main)})
    init = [delayed(initialise_task, pure=False)(plan, c, dask_key_name=step_name("initialise", 0, c)) for c in plan.main]
    init_receipts = _compute(init, scheduler, monitor)
    wall = time.perf_counter() - t0
    return {
        "iteration": 0,
        "labels": _sum_labels([r["labels"] for r in init_receipts]),
        "correspondences": sum(r["correspondences"] for r in init_receipts),
        "seconds": {"initialise": wall},
        "stages": {"initialise": dict(_stage_record(init_receipts, counts=("correspondences",)), wall=wall)},
        "plan": _plan_record(plan, options),
    }


def _run_iteration(store, plan: Plan, k: int, thresholds: dict, final: bool, scheduler, monitor: FusionMonitor):
    """Iteration ``k``'s graph computed: the receipts per stage and the equations tasks' committed receipts."""
    disc, eqs, parts, solve, repairs, vis = _iteration_graph(plan, k, thresholds, final)
    groups = {"discontinuity": list(disc.values()), "equations": list(eqs.values()), "depth": [*parts, solve],
              "repair": list(repairs.values()), "visibility": list(vis.values())}
    monitor.begin_iteration(k, {s: len(t) for s, t in groups.items() if t})
    tasks = [t for ts in groups.values() for t in ts]
    keep = [s != "equations" for s, ts in groups.items() for _ in ts]  # equation blocks stay on the workers
    results = iter(_compute(tasks, scheduler, monitor, keep=keep))
    out = {s: [next(results) for _ in ts] for s, ts in groups.items()}
    equations = [store.committed(step_name("equations", k, c)) for c in plan.main]
    return out, [e["metadata"] for e in equations if e]


def _stages(out: dict, eq_receipts: list[dict]) -> dict:
    """The iteration log's per-stage records (tasks, seconds, counts)."""
    solve_r = out["depth"][-1]  # (after the solve groups' receipts, 5.2)
    stages = {
        "discontinuity": _stage_record(out["discontinuity"], counts=(
            "interpolated", "interpolation_failed", "discontinuity_pixels")),
        "equations": _stage_record(eq_receipts, counts=("surface_rows", "correspondences_used")),
        "depth": {"tasks": len(out["depth"]), "seconds": solve_r["seconds"], "unknowns": solve_r["unknowns"],
                  "fixed": solve_r.get("fixed", 0),
                  "equations": solve_r["equations"], "nonzeros": solve_r["nonzeros"],
                  "solver_iterations": solve_r["solver"].get("iterations"),
                  "relative_residual": solve_r["solver"].get("relative_residual"),
                  **{k: solve_r["solver"][k] for k in ("tolerance", "sweep_threads", "sweep_ms")
                     if k in solve_r["solver"]}},
        "repair": _stage_record(out["repair"], counts=("correspondences", "repaired", "split")),
    }
    if out["visibility"]:
        stages["visibility"] = _stage_record(out["visibility"], counts=("changed", "data_hidden"))
    return stages


def _iteration_entry(k: int, final: bool, converged: bool, out: dict, eq_receipts: list[dict], seconds: float) -> dict:
    """Iteration ``k``'s log (``iteration-itKKK`` metadata) from its receipts."""
    solve_r = out["depth"][-1]  # (after the solve groups' receipts, 5.2)
    labels_now = {r["camera"]: r["labels"] for r in (out["visibility"] or out["discontinuity"])}
    since = [r.get("changed_since", []) for r in out["visibility"]]
    return {
        "iteration": k,
        "final": final,
        "labels": _sum_labels(list(labels_now.values())),
        "labels_per_camera": labels_now,
        "changed_labels": sum(r.get("changed", 0) for r in out["visibility"]),
        "changed_since": [sum(c[j] for c in since) for j in range(min(map(len, since)))] if since else [],
        "repaired": sum(r["repaired"] for r in out["repair"]),
        "split": sum(r["split"] for r in out["repair"]),
        "correspondences": sum(r["correspondences"] for r in out["repair"]),
        "solver": solve_r["solver"],
        "unknowns": solve_r["unknowns"],
        "fixed": solve_r.get("fixed", 0),
        "centre_shift": solve_r["centre_shift"],
        "seconds": {
            "discontinuity": sum(r["seconds"] for r in out["discontinuity"]),
            "equations": sum(e["seconds"] for e in eq_receipts),
            "depth": solve_r["seconds"],
            "repair": sum(r["seconds"] for r in out["repair"]),
            "visibility": sum(r["seconds"] for r in out["visibility"]),
            "wall": seconds,
        },
        "stages": _stages(out, eq_receipts),
        "converged": converged,
    }


def _commit_iteration(store, entry: dict, history: list, monitor: FusionMonitor, progress) -> None:
    """Commit an iteration's log as ``iteration-itKKK`` and report it."""
    store.commit(step_name("iteration", entry["iteration"]), entry)
    history.append(entry)
    monitor.end_iteration(entry)
    if progress:
        progress(entry)


@_holding_the_lock
def run_fusion(
    store_path,
    options: FusionOptions | None = None,
    *,
    main_cameras=None,
    scheduler="threads",
    progress: Callable[[dict], None] | None = None,
    monitor: FusionMonitor | None = None,
    resume: bool = False,
) -> FusionResult:
    """Fuse the correspondences of a store into depth and visibility maps (thesis ch. 3).

    Parameters
    ----------
    store_path : path or URL
        An ingested store (``depfusion ingest``), opened read-write.
    options : FusionOptions, optional
        Every constant; defaults are the thesis'. With ``resume`` and None, the
        options recorded in the store's ``iteration-it000`` are used.
    main_cameras : sequence of str, optional
        Main cameras (3.2); chosen automatically when None (with ``resume``: the recorded ones).
    scheduler : {"threads", "processes", "sync"} or distributed.Client
        Where the tasks run.
    progress : callable, optional
        Called with each iteration's log entry.
    monitor : FusionMonitor, optional
        Sees every task finish; its ``check`` may stop the run (:class:`FusionStopped`).
    resume : bool
        Continue after the last committed iteration instead of starting over
        (a new run first uncommits every fusion step of an earlier one).
    lease : depfusion.service.lease.Lease, optional
        The store's lock, already held by the caller (a job); without it the
        lock is taken for the run (:class:`service.lease.JobLockedError` when
        another job holds it; with ``resume``, a stale lock is taken over).
    """
    t_start = time.perf_counter()
    monitor = monitor or FusionMonitor()
    if isinstance(scheduler, str) and scheduler not in SCHEDULERS:
        raise ValueError(f"scheduler must be one of {', '.join(SCHEDULERS)} or a distributed Client, got {scheduler!r}")
    store = open_store(store_path, "r+")
    options, plan, final_plan = _options_and_plans(store, options, main_cameras, resume)
    history, thresholds = _start(store, plan, options, resume)
    resumed_from = len(history) - 1 if resume and history else None
    if not history:
        _commit_iteration(store, _initialise(store, plan, options, scheduler, monitor), history, monitor, progress)

    k = len(history) - 1
    done = k > 0 and history[-1].get("final", False)
    converged = bool(history[-1].get("converged", False)) if done else (
        k >= options.min_iterations and has_converged(history, options))
    while not done and k < options.num_iterations:
        k += 1
        final = k == options.num_iterations or converged
        t0 = time.perf_counter()
        out, eq_receipts = _run_iteration(store, final_plan if final else plan, k, thresholds, final, scheduler,
                                          monitor)
        if k == 1:
            thresholds = {r["camera"]: r["threshold"] for r in out["discontinuity"]}
        entry = _iteration_entry(k, final, converged, out, eq_receipts, time.perf_counter() - t0)
        _commit_iteration(store, entry, history, monitor, progress)
        if final:
            break
        converged = k >= options.min_iterations and has_converged(history, options)
    result = FusionResult(store.location, plan.main, k, converged, history, time.perf_counter() - t_start, resumed_from)
    store.commit(
        "fusion",
        {"main_cameras": list(plan.main), "iterations": k, "converged": converged, "options": options.to_dict(),
         "seconds": result.seconds, "resumed_from": resumed_from},
    )
    return result


def stage_of(key: str) -> str:
    """The stage of a task key: ``dask.utils.key_split('visibility-it002-cam03') == 'visibility'``."""
    return key_split(key)
