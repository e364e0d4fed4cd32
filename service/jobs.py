"""Fusion jobs: one at a time per store, their state in the store, detached runs, cancel, resume.

A job is one fusion run on one store. It holds the store's lock, a lease it
renews (``_job/lock.json``, :mod:`service.lease`), for its whole run, keeps
its record (``_job/job.json``: state, iteration, stage, per-stage progress,
error) up to date, and appends each stage's duration and counts to
``_job/log.jsonl``. All of it is in the store (:mod:`storage.jobstate`), so
``depfusion status`` works from any machine that sees the store.

States: ``queued`` (submitted, driver not started), ``running``, ``done``,
``failed``, ``cancelled``. A driver that died without saying so (SIGKILL,
lost machine) leaves ``running`` and its lock behind; once the lock's lease
has run out, :func:`job_status` reports such a job as ``failed`` and
:func:`run_job` with ``resume=True`` takes the stale lock and continues from
the last committed iteration.
"""

from __future__ import annotations

import logging
import os
import subprocess
import sys
import time
from datetime import datetime, timezone

from depfusion.storage import jobstate
from depfusion.storage.store import open_store
from depfusion.workers.options import FusionOptions

from .cluster import ClusterSpec, connect
from .lease import JobError, JobLockedError, LeaseLost, acquire, host_name, lock_info, new_job_id
from .plan import make_plan
from .fusion import STAGES, FusionMonitor, FusionStopped, committed_history, run_fusion, stage_of
from .progress import Monitors, ProgressBar

log = logging.getLogger(__name__)

__all__ = [
    "JOB_STATES",
    "JobLockedError",
    "JobError",
    "LeaseLost",
    "new_job_id",
    "JobMonitor",
    "run_job",
    "submit_job",
    "job_status",
    "cancel_job",
    "format_status",
]

JOB_STATES = ("queued", "running", "done", "failed", "cancelled")
FINAL_STATES = ("done", "failed", "cancelled")
HEARTBEAT_S = 1.0  # job record rewritten at most this often while tasks finish
CANCEL_POLL_S = 0.5  # cancel request looked for at most this often


def _now() -> str:
    return datetime.now(timezone.utc).isoformat(timespec="seconds")


class JobMonitor(FusionMonitor):
    """Keeps ``_job/job.json`` current, writes ``_job/log.jsonl``, and stops the run on a cancel request."""

    def __init__(self, store, record: dict, lease=None):
        self.store, self.record, self.lease = store, record, lease
        self.job_id = record["job_id"]
        self._last_write = 0.0
        self._last_cancel = 0.0
        self._t_iter = time.time()
        self._stage_wall: dict[str, float] = {}
        self.totals: dict[str, int] = {}
        self.done: dict[str, int] = {}

    def write(self, **fields) -> None:
        if self.lease is not None and self.lease.lost:
            return  # the store is another job's now
        self.record.update(fields)
        self.record["updated"] = _now()
        self.record["elapsed_s"] = round(time.time() - self.record["started_ts"], 3)
        jobstate.write_job(self.store, self.record)
        self._last_write = time.monotonic()

    def _stage(self) -> str | None:
        for s in self.totals:
            if self.done.get(s, 0) < self.totals[s]:
                return s
        return None

    def _progress(self):
        return {s: [self.done.get(s, 0), n] for s, n in self.totals.items()}

    def begin_iteration(self, iteration, totals):
        self.totals, self.done = dict(totals), {s: 0 for s in totals}
        self._t_iter, self._stage_wall = time.time(), {}
        self.write(iteration=iteration, stage=self._stage(), progress=self._progress())

    def task_done(self, key):
        stage = stage_of(key)
        self.done[stage] = self.done.get(stage, 0) + 1
        self._stage_wall[stage] = time.time() - self._t_iter
        if time.monotonic() - self._last_write >= HEARTBEAT_S:
            self.write(stage=self._stage(), progress=self._progress())

    def end_iteration(self, entry):
        k = entry["iteration"]
        lines = []
        for stage, rec in entry.get("stages", {}).items():
            line = {"time": _now(), "job_id": self.job_id, "event": "stage", "iteration": k, "stage": stage}
            line.update(rec)
            line.setdefault("wall", round(self._stage_wall.get(stage, 0.0), 4))
            lines.append(line)
        lines.append({"time": _now(), "job_id": self.job_id, "event": "iteration", "iteration": k,
                      "wall": entry["seconds"].get("wall", entry["seconds"].get("initialise")),
                      "labels": entry["labels"], "changed_labels": entry.get("changed_labels"),
                      "repaired": entry.get("repaired"), "correspondences": entry.get("correspondences")})
        jobstate.append_log(self.store, lines)
        committed = self.record.setdefault("committed_iterations", [])
        if k not in committed:
            committed.append(k)
        self.write(iteration=k, stage=None, progress=self._progress(), committed_iterations=committed)

    def check(self):
        if self.lease is not None:
            self.lease.check()
        now = time.monotonic()
        if now - self._last_cancel < CANCEL_POLL_S:
            return
        self._last_cancel = now
        request = jobstate.read_cancel(self.store)
        if request is not None and request.get("job_id") in (self.job_id, "*"):
            raise FusionStopped(f"cancelled by {request.get('by', '?')} at {request.get('requested', '?')}")


def _log_event(store, job_id, **fields):
    jobstate.append_log(store, [{"time": _now(), "job_id": job_id, "event": "job", **fields}])


def run_job(
    location,
    options: FusionOptions | None = None,
    *,
    main_cameras=None,
    cluster: ClusterSpec | None = None,
    job_id: str | None = None,
    resume: bool = False,
    adopt: bool = False,
    adopt_token: str | None = None,
    progress=None,
    progress_bar: bool = False,
    on_start=None,
):
    """Run (or resume) the fusion on ``location`` as a job holding the store's lock (a lease).

    Parameters
    ----------
    location : path or URL
        The store (already ingested).
    options, main_cameras
        As :func:`service.fusion.run_fusion`. With ``resume`` or ``adopt`` they
        come from the job record in the store (None here).
    cluster : ClusterSpec
        Where the tasks run (default: a LocalCluster).
    job_id : str, optional
        With ``adopt``: the id ``submit_job`` gave this detached driver.
    resume : bool
        Continue the store's job from its last committed iteration; a stale
        lock (its lease ran out) is taken over, a live one refused.
    adopt, adopt_token
        This is the detached driver of ``submit_job``: take over the lock it
        handed over with ``adopt_token`` (never a lock another process holds).
    progress : callable, optional
        Called with each iteration's log entry.
    progress_bar : bool
        Draw a tqdm bar on stderr (when it is a terminal).
    on_start : callable, optional
        Called with the job record once the cluster is up (e.g. to print the dashboard link).

    Returns
    -------
    (FusionResult, record)
    """
    cluster = cluster or ClusterSpec()
    store = open_store(location, "r+")
    previous = jobstate.read_job(store)
    job_id, resume = _job_identity(store, previous, job_id, resume, adopt)
    lease = acquire(store, job_id, take_stale=resume and not adopt, adopt_token=adopt_token if adopt else None)
    try:
        if adopt or resume:
            spec = previous or {}
            options = FusionOptions.from_dict(spec["options"], source=f"{store.location} {jobstate.JOB}") \
                if spec.get("options") else options
            main_cameras = spec.get("main_cameras", main_cameras)
        options = (options or FusionOptions()).check()
        make_plan(store, options, main_cameras=main_cameras)  # bad cameras or pairs: an error before any cluster
        record = _running_record(store, job_id, previous, options, main_cameras, cluster, resume, adopt)
        cancel = jobstate.read_cancel(store)
        if cancel is not None and cancel.get("job_id") != job_id or (cancel is not None and resume and not adopt):
            jobstate.delete_cancel(store)  # a request for an earlier job (or run) of this store
        store.clear_staging()
        monitor = JobMonitor(store, record, lease)
        monitor.write()
        _log_event(store, job_id, state="running", command=record["command"], pid=record["pid"], host=record["host"])
    except BaseException:
        lease.release()
        raise
    try:
        return _drive_fusion(store, monitor, lease, cluster, options, main_cameras, resume, progress, progress_bar,
                             on_start)
    finally:
        lease.release()


def _job_identity(store, previous, job_id, resume, adopt):
    """The job id and whether this run resumes, checked against the store's job record."""
    if adopt:
        if previous is None or previous.get("job_id") != job_id:
            raise JobError(f"{store.location}: {jobstate.JOB}.job_id = {(previous or {}).get('job_id')!r}: "
                           f"not the submitted job {job_id!r}")
        return job_id, previous.get("command") == "resume"
    if resume:
        if previous is None and not committed_history(store):
            raise JobError(f"{store.location}: {jobstate.JOB} = missing: no job to resume on this store; "
                           "start one with `depfusion run`")
        return (previous or {}).get("job_id") or new_job_id(), True
    return job_id or new_job_id(), False


def _running_record(store, job_id, previous, options, main_cameras, cluster, resume, adopt) -> dict:
    earlier = previous or {}
    if adopt:
        resumes = earlier.get("resumes", 0)
    else:
        resumes = earlier.get("resumes", 0) + 1 if resume else 0
    return {
        "job_id": job_id,
        "state": "running",
        "store": store.location,
        "command": "resume" if resume else "run",
        "host": host_name(),
        "pid": os.getpid(),
        "created": earlier.get("created") if (adopt or resume) and previous else _now(),
        "started": _now(),
        "started_ts": time.time(),
        "finished": None,
        "scheduler": cluster.scheduler or "local",
        "dashboard": None,
        "options": options.to_dict(),
        "main_cameras": None if main_cameras is None else list(main_cameras),
        "num_iterations": options.num_iterations,
        "iteration": None,
        "stage": None,
        "progress": {},
        "committed_iterations": [int(e["iteration"]) for e in committed_history(store)] if resume else [],
        "error": None,
        "log_file": earlier.get("log_file") if adopt else None,
        "resumes": resumes,
    }


def _drive_fusion(store, monitor, lease, cluster, options, main_cameras, resume, progress, progress_bar, on_start):
    """Connect, fuse and record how the job ended (nothing once the lease is lost: the store is another's)."""
    job_id, record = monitor.job_id, monitor.record
    try:
        with connect(cluster, location=store.location) as (scheduler, dashboard):
            monitor.write(dashboard=dashboard)
            if on_start:
                on_start(record)
            monitors = Monitors(monitor, ProgressBar() if progress_bar else None)
            result = run_fusion(store.location, options, main_cameras=main_cameras, scheduler=scheduler,
                                progress=progress, monitor=monitors, resume=resume, lease=lease)
        store.clear_staging()
        monitor.write(state="done", finished=_now(), stage=None, iteration=result.iterations,
                      converged=result.converged)
        _log_event(store, job_id, state="done", iterations=result.iterations, converged=result.converged,
                   seconds=round(result.seconds, 3))
        return result, record
    except LeaseLost:
        raise
    except FusionStopped as exc:
        monitor.write(state="cancelled", finished=_now(), error=str(exc))
        _log_event(store, job_id, state="cancelled", reason=str(exc))
        raise
    except KeyboardInterrupt:
        monitor.write(state="cancelled", finished=_now(), error="interrupted (Ctrl-C)")
        _log_event(store, job_id, state="cancelled", reason="interrupted")
        raise
    except BaseException as exc:
        if not lease.lost:
            monitor.write(state="failed", finished=_now(), error=f"{type(exc).__name__}: {exc}")
            _log_event(store, job_id, state="failed", error=f"{type(exc).__name__}: {exc}")
        raise


def submit_job(
    location,
    options: FusionOptions | None = None,
    *,
    main_cameras=None,
    cluster: ClusterSpec | None = None,
    resume: bool = False,
    verbose: bool = False,
) -> dict:
    """Start a detached driver (``python -m depfusion.service.cli run STORE --out STORE --job-id ID``) and return at once.

    The lock is taken here (so a second submit is refused at once; with
    ``resume`` a stale lock is taken over) as a handover lease, and the driver
    adopts it with the token it gets in ``$DEPFUSION_LOCK_TOKEN``. Its output
    goes to ``_job/<id>.log`` in the store (or the temporary directory for a
    URL store). Returns the queued job record.
    """
    cluster = cluster or ClusterSpec()
    store = open_store(location, "r+")
    previous = jobstate.read_job(store)
    if resume:
        if previous is None:
            raise JobError(f"{store.location}: {jobstate.JOB} = missing: no job to resume on this store")
        job_id = previous["job_id"]
        options = FusionOptions.from_dict(previous["options"], source=f"{store.location} {jobstate.JOB}")
        main_cameras = previous.get("main_cameras")
    else:
        job_id = new_job_id()
    options = (options or FusionOptions()).check()
    lease = acquire(store, job_id, take_stale=resume, handover=True)
    try:
        out, log_path = jobstate.open_driver_log(store, job_id)
        record = {
            "job_id": job_id, "state": "queued", "store": store.location, "command": "resume" if resume else "run",
            "created": _now(), "started_ts": time.time(), "options": options.to_dict(),
            "main_cameras": None if main_cameras is None else list(main_cameras),
            "num_iterations": options.num_iterations, "scheduler": cluster.scheduler or "local",
            "iteration": None, "stage": None, "progress": {}, "error": None, "log_file": str(log_path),
            "committed_iterations": [int(e["iteration"]) for e in committed_history(store)] if resume else [],
            "resumes": (previous or {}).get("resumes", 0) + (1 if resume else 0),
        }
        jobstate.write_job(store, record)
        if jobstate.read_cancel(store) is not None:
            jobstate.delete_cancel(store)
        argv = [sys.executable, "-m", "depfusion.service.cli"] + (["-v"] if verbose else []) + [
            "run", store.location, "--out", store.location, "--job-id", job_id] + cluster.to_args()
        env = dict(os.environ, DEPFUSION_LOCK_TOKEN=lease.record["token"])
        with out:
            proc = subprocess.Popen(argv, stdin=subprocess.DEVNULL, stdout=out, stderr=subprocess.STDOUT,
                                    start_new_session=True, close_fds=True, env=env)
        lease.handed_to(proc.pid)  # the driver adopts the lock with the token (depfusion.service.lease)
        record["pid"] = proc.pid
        return record
    except BaseException:
        lease.release()
        raise


def job_status(location) -> dict:
    """The job of a store: its record plus what the store itself says.

    Keys: ``state`` (one of :data:`JOB_STATES`, or ``"none"`` when the store
    never ran a job), ``job_id``, ``iteration``, ``stage``, ``progress``,
    ``committed_iterations`` (from the commits), ``elapsed_s``, ``error``,
    ``lock`` (the lock record without its holder token, or None), ``lock_state``
    (``none``, ``live``, ``stale`` or ``corrupt``, :func:`service.lease.lock_info`),
    ``lock_age_s`` (seconds since its holder renewed it), ``store``, ``log_file``.
    """
    store = open_store(location, "r")
    record = jobstate.read_job(store) or {}
    info = lock_info(store)
    lock = None if info.record is None else {k: v for k, v in info.record.items() if k != "token"}
    lstate = info.state
    history = committed_history(store)
    out = {
        "store": store.location,
        "state": record.get("state", "none"),
        "job_id": record.get("job_id"),
        "iteration": record.get("iteration"),
        "stage": record.get("stage"),
        "progress": record.get("progress", {}),
        "committed_iterations": [int(e["iteration"]) for e in history],
        "num_iterations": record.get("num_iterations"),
        "error": record.get("error"),
        "started": record.get("started") or record.get("created"),
        "finished": record.get("finished"),
        "updated": record.get("updated"),
        "host": record.get("host"),
        "pid": record.get("pid"),
        "dashboard": record.get("dashboard"),
        "log_file": record.get("log_file"),
        "lock": lock,
        "lock_state": lstate,
        "lock_age_s": None if info.age_s is None else round(info.age_s, 1),
        "fused": store.committed("fusion") is not None,
    }
    t0 = record.get("started_ts")
    if t0 is not None:
        if out["state"] in FINAL_STATES and record.get("elapsed_s") is not None:
            out["elapsed_s"] = record["elapsed_s"]
        else:
            out["elapsed_s"] = round(time.time() - t0, 1)
    else:
        out["elapsed_s"] = None
    if out["state"] in ("queued", "running") and lstate in ("stale", "none"):
        who = f"pid {(lock or record).get('pid')} on {(lock or record).get('host')}"
        why = "has stopped renewing its lock (killed, stopped or cut off)" if lstate == "stale" else "released its lock"
        out["state"] = "failed"
        out["error"] = (f"the driver ({who}) {why} without finishing; committed iterations "
                        f"{out['committed_iterations']}; `depfusion resume {store.location}` continues the job")
    return out


def cancel_job(location, *, wait: float = 60.0) -> dict:
    """Ask the store's running job to stop; wait up to ``wait`` seconds for it to say it stopped.

    The request is ``_job/cancel.json``; the driver looks for it between tasks,
    cancels its futures, marks the job ``cancelled`` and releases the lock. A
    job whose lock is stale or gone (its driver is not running) is marked
    cancelled here and its stale lock removed. Returns :func:`job_status` after.
    """
    store = open_store(location, "r+")
    record = jobstate.read_job(store)
    if record is None or record.get("state") in FINAL_STATES:
        state = (record or {}).get("state", "none")
        raise JobError(f"{store.location}: {jobstate.JOB}.state = {state!r}: no queued or running job to cancel")
    job_id = record["job_id"]
    jobstate.write_cancel(store, {"job_id": job_id, "requested": _now(), "by": f"{host_name()}:{os.getpid()}"})
    info = lock_info(store)
    if info.state in ("stale", "none"):
        record.update(state="cancelled", finished=_now(), error="cancelled (its driver was not running)")
        jobstate.write_job(store, record)
        if info.record is not None and info.record.get("job_id") == job_id \
                and jobstate.read_lock_bytes(store) == info.raw:
            jobstate.delete_lock(store)
        return job_status(location)
    deadline = time.monotonic() + wait
    while time.monotonic() < deadline:
        status = job_status(location)
        if status["state"] in FINAL_STATES and status["lock"] is None:
            return status
        time.sleep(0.2)
    return job_status(location)


def format_status(s: dict) -> str:
    """A few lines for ``depfusion status``."""
    if s["state"] == "none":
        return f"{s['store']}: no job has run on this store"
    lines = [f"{s['store']}: job {s['job_id']} {s['state']}"]
    it = s["iteration"]
    n = s.get("num_iterations")
    lines.append(f"  iteration  {it if it is not None else '-'}{f' of {n}' if n else ''}, stage {s['stage'] or '-'}")
    prog = s.get("progress") or {}
    if prog:
        order = [st for st in STAGES if st in prog] + [st for st in prog if st not in STAGES]
        lines.append("  progress   " + ", ".join(f"{st} {prog[st][0]}/{prog[st][1]}" for st in order))
    lines.append(f"  committed  iterations {s['committed_iterations'] or 'none'}" + (" (fusion finished)" if s["fused"] else ""))
    if s.get("elapsed_s") is not None:
        lines.append(f"  elapsed    {s['elapsed_s']:.1f} s")
    if s.get("dashboard"):
        lines.append(f"  dashboard  {s['dashboard']}")
    if s.get("lock"):
        lk = s["lock"]
        age = "" if s.get("lock_age_s") is None else f", renewed {s['lock_age_s']:.0f} s ago"
        lines.append(f"  lock       job {lk.get('job_id')}, pid {lk.get('pid')} on {lk.get('host')} since "
                     f"{lk.get('started')} ({s['lock_state']}{age})")
    elif s.get("lock_state") == "corrupt":
        lines.append(f"  lock       damaged: `depfusion unlock {s['store']} --yes` removes it")
    if s.get("log_file"):
        lines.append(f"  log        {s['log_file']}")
    if s.get("error"):
        lines.append(f"  error      {s['error']}")
    return "\n".join(lines)
