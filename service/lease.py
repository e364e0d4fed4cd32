"""The store's lock as a lease: one job per store, held only while its holder keeps renewing it.

The lock (``_job/lock.json``, :mod:`storage.jobstate`) names the job, a random
holder token, the holder's pid and host (for people: nothing is decided by
them) and the lease's length. The holder rewrites it every
``lease_s / RENEWALS_PER_LEASE`` seconds from a thread (:class:`Lease`). A
lock is **stale** when it was last written more than ``lease_s`` ago; only
then may ``resume`` take it (``run`` refuses it and says so), and
``depfusion unlock`` clear it.

Whose clock says "ago"? The lock's age is the difference of two
modification times the store itself hands out: that of the lock file (set
when the holder last wrote it) and that of ``_job/clock``, written by the
reader just before. Both come from the filesystem or object store that holds
the store (a local disk, an NFS server, S3), so the hosts' clocks never meet,
and a driver on another host, in another container with the same host name,
or behind a hidden ``/proc`` is judged the same way: by whether it still
writes. Where the store gives no modification times (zarr's MemoryStore) or
is open read-only (``depfusion status``), the reader's wall clock stands in
for the store's, against the lock's mtime or else the holder's own
``renewed_ts``; that needs clocks that agree to well within a lease.

A holder that has not managed to renew its lease for ``lease_s`` (it was
stopped, or the store was out of reach) gives it up: :meth:`Lease.check`
raises :class:`LeaseLost` and the job stops without writing anything more.
The same happens when its renewal finds another holder's token. What this
cannot stop is a task already running on a worker for a holder that lost
its lease; such a task rewrites arrays the new holder's tasks rewrite too
(every task is idempotent), and the new holder commits its own iteration.
"""

from __future__ import annotations

import json
import logging
import os
import socket
import threading
import time
import uuid
from dataclasses import dataclass
from datetime import datetime, timezone

from depfusion.storage import jobstate
from depfusion.storage.store import StoreError

log = logging.getLogger(__name__)

__all__ = [
    "LEASE_S",
    "HANDOVER_S",
    "JobError",
    "JobLockedError",
    "LeaseLost",
    "LockInfo",
    "Lease",
    "new_job_id",
    "lease_seconds",
    "host_name",
    "lock_info",
    "acquire",
    "unlock",
]

#: Default lease length (seconds); ``DEPFUSION_LOCK_LEASE_S`` overrides it for the holders this
#: process starts (1 to 3600).
LEASE_S = 30.0
#: The lease ``submit`` gives the detached driver to start in and adopt the lock.
HANDOVER_S = 120.0
#: Renewals per lease: a holder rewrites the lock every ``lease_s / RENEWALS_PER_LEASE`` seconds.
RENEWALS_PER_LEASE = 6


class JobError(StoreError):
    """A job request that cannot be honoured; the message names the store, the field and the value."""


class JobLockedError(JobError):
    """Another job holds the store's lock (or the lock is damaged)."""


class LeaseLost(RuntimeError):
    """This process no longer holds the store's lock: it could not renew it in time, or another took it."""


def _now() -> str:
    return datetime.now(timezone.utc).isoformat(timespec="seconds")


def new_job_id() -> str:
    """``20260105T101502-3fa9c1``: UTC start time and a random suffix."""
    return datetime.now(timezone.utc).strftime("%Y%m%dT%H%M%S") + "-" + uuid.uuid4().hex[:6]


def lease_seconds() -> float:
    """The lease length this process gives its locks: ``$DEPFUSION_LOCK_LEASE_S`` or :data:`LEASE_S`."""
    text = os.environ.get("DEPFUSION_LOCK_LEASE_S")
    if not text:
        return LEASE_S
    try:
        value = float(text)
    except ValueError:
        value = float("nan")
    if not 1.0 <= value <= 3600.0:
        raise JobError(f"DEPFUSION_LOCK_LEASE_S = {text!r}: must be a number of seconds from 1 to 3600")
    return value


def host_name() -> str:
    """The host name written into locks and job records: ``$DEPFUSION_HOST`` or the machine's."""
    return os.environ.get("DEPFUSION_HOST") or socket.gethostname()


@dataclass(frozen=True)
class LockInfo:
    """What a store's lock says now."""

    state: str  # "none", "live", "stale" or "corrupt"
    record: dict | None  # the lock record (None when none or corrupt)
    raw: bytes | None  # the file's bytes (None when there is none)
    age_s: float | None  # seconds since the holder last wrote it (None: unknown)
    lease_s: float

    def describe(self) -> str:
        """Whose lock it is, for messages: job, pid, host, start, last renewal."""
        if self.state == "none":
            return "no lock"
        if self.record is None:
            return f"an unreadable lock file ({len(self.raw or b'')} bytes: {(self.raw or b'')[:40]!r})"
        r = self.record
        age = "" if self.age_s is None else f", renewed {self.age_s:.0f} s ago, lease {self.lease_s:g} s"
        return f"job {r.get('job_id')} (pid {r.get('pid')} on {r.get('host')}, started {r.get('started')}{age})"


def _record_lease(record: dict | None) -> float:
    value = (record or {}).get("lease_s")
    if isinstance(value, (int, float)) and not isinstance(value, bool) and 1.0 <= value <= 3600.0:
        return float(value)
    return LEASE_S


def lock_info(store) -> LockInfo:
    """The state of ``store``'s lock: none, live (renewed within its lease), stale, or corrupt."""
    raw = jobstate.read_lock_bytes(store)
    if raw is None:
        return LockInfo("none", None, None, None, LEASE_S)
    try:
        record = json.loads(raw)
    except (ValueError, RecursionError):
        record = None
    if not isinstance(record, dict) or not isinstance(record.get("job_id"), str):
        return LockInfo("corrupt", None, raw, _age(store, None), LEASE_S)
    lease = _record_lease(record)
    age = _age(store, record)
    state = "stale" if age is not None and age > lease else "live"
    return LockInfo(state, record, raw, age, lease)


def _age(store, record: dict | None) -> float | None:
    """Seconds since the lock was written: by the store's clock where it has one (module docstring)."""
    written = jobstate.lock_written(store)
    try:
        now = jobstate.store_clock(store)
    except (OSError, ValueError):
        now = None
    if written is not None:
        return (now if now is not None else time.time()) - written
    ts = (record or {}).get("renewed_ts")
    if isinstance(ts, (int, float)) and not isinstance(ts, bool):
        return time.time() - ts
    return None


class Lease:
    """This process' hold on a store's lock; :meth:`start` renews it from a thread until :meth:`release`."""

    def __init__(self, store, record: dict):
        self.store, self.record = store, record
        self.lease_s = _record_lease(record)
        self.lost: str | None = None
        self._renewed = time.monotonic()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    @property
    def job_id(self) -> str:
        return self.record["job_id"]

    def start(self) -> "Lease":
        self._thread = threading.Thread(target=self._run, name="depfusion-lease", daemon=True)
        self._thread.start()
        return self

    def _run(self) -> None:
        while not self._stop.wait(self.lease_s / RENEWALS_PER_LEASE):
            try:
                self.renew()
            except Exception as exc:  # noqa: BLE001 - a store out of reach: try again until the lease is up
                log.warning("%s: could not renew the lock of job %s: %s", self.store.location, self.job_id, exc)
                if time.monotonic() - self._renewed > self.lease_s:
                    self.lost = f"could not renew the lock for {self.lease_s:g} s ({exc})"
            if self.lost:
                return

    def renew(self) -> None:
        """Rewrite the lock with a new renewal time, unless the lease has run out or is another's."""
        if self.lost:
            return
        if time.monotonic() - self._renewed > self.lease_s:
            self.lost = (f"its lease ran out: not renewed for {time.monotonic() - self._renewed:.0f} s "
                         f"(lease {self.lease_s:g} s; the process was stopped or the store out of reach)")
            return
        current = jobstate.read_lock(self.store)
        if current is None or current.get("token") != self.record["token"]:
            who = "removed" if current is None else f"taken by job {current.get('job_id')} on {current.get('host')}"
            self.lost = f"the lock was {who}"
            return
        self.record.update(renewed=_now(), renewed_ts=time.time(), renewals=self.record.get("renewals", 0) + 1)
        jobstate.write_lock(self.store, self.record)
        self._renewed = time.monotonic()

    def check(self) -> None:
        """Raise :class:`LeaseLost` when the lease is gone (called by the driver between tasks)."""
        if self.lost is None and time.monotonic() - self._renewed > self.lease_s:
            self.renew()  # (a stopped process that resumes: find out before anything more is written)
        if self.lost is not None:
            raise LeaseLost(f"{self.store.location}: {jobstate.LOCK}: job {self.job_id} lost the store's lock: "
                            f"{self.lost}; it stops without writing more")

    def handed_to(self, pid: int) -> None:
        """Record ``pid`` (a detached driver) as the process that will adopt this handover lock."""
        self.record["pid"] = pid
        jobstate.write_lock(self.store, self.record)

    def release(self) -> bool:
        """Stop renewing and remove the lock if it is still this holder's."""
        self._stop.set()
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(5.0)
        current = jobstate.read_lock(self.store)
        if current is not None and current.get("token") == self.record["token"]:
            jobstate.delete_lock(self.store)
            return True
        return False


def _new_record(job_id: str, lease_s: float, handover: bool) -> dict:
    return {"job_id": job_id, "token": uuid.uuid4().hex, "pid": os.getpid(), "host": host_name(),
            "started": _now(), "renewed": _now(), "renewed_ts": time.time(), "lease_s": lease_s,
            "renewals": 0, "handover": handover}


def _locked_message(store, info: LockInfo) -> str:
    where = f"{store.location}: {jobstate.LOCK} = {info.describe()}"
    if info.state == "corrupt":
        return (f"{where}: the lock file is damaged, so whether a job runs cannot be told; if none does, "
                f"`depfusion unlock {store.location} --yes` removes it")
    if info.state == "stale":
        return (f"{where}: its lease ran out (its driver stopped renewing it: killed, stopped or cut off); "
                f"`depfusion resume {store.location}` continues that job, `depfusion unlock {store.location} "
                "--yes` clears the lock")
    return (f"{where}: another job holds this store; wait for it, or stop it with "
            f"`depfusion cancel {store.location}`")


def acquire(store, job_id: str, *, take_stale: bool = False, adopt_token: str | None = None,
            handover: bool = False) -> Lease:
    """Take ``store``'s lock for ``job_id`` and start renewing it (unless ``handover``).

    ``take_stale``: a stale lock (lease run out) is replaced (``resume``).
    ``adopt_token``: the token ``submit`` handed this detached driver; a
    handover lock holding it is taken over, whatever its age (a token is
    adopted once: the lock then carries this holder's new token).
    ``handover``: a lock for a detached driver to adopt, with the longer
    :data:`HANDOVER_S` lease and no renewal here.

    Raises
    ------
    JobLockedError
        The lock is live (another job's), stale without ``take_stale``, or damaged.
    """
    record = _new_record(job_id, HANDOVER_S if handover else lease_seconds(), handover)
    for _ in range(3):
        if jobstate.create_lock(store, record):
            return _started(Lease(store, record), handover)
        info = lock_info(store)
        if info.state == "none":
            continue  # released meanwhile
        if adopt_token is not None and info.record is not None and info.record.get("handover") \
                and info.record.get("token") == adopt_token and info.record.get("job_id") == job_id:
            jobstate.write_lock(store, record)
            return _started(Lease(store, record), handover)
        if take_stale and info.state == "stale":
            if jobstate.read_lock_bytes(store) == info.raw:  # (unchanged since it was judged)
                log.warning("%s: taking the stale lock of %s", store.location, info.describe())
                jobstate.delete_lock(store)
            continue
        raise JobLockedError(_locked_message(store, info))
    raise JobLockedError(f"{store.location}: {jobstate.LOCK} = (contended): other processes keep taking the lock")


def _started(lease: Lease, handover: bool) -> Lease:
    current = jobstate.read_lock(lease.store)  # read back: object stores have no exclusive create
    if current is None or current.get("token") != lease.record["token"]:
        raise JobLockedError(f"{lease.store.location}: {jobstate.LOCK} = (contended): another process took the "
                             "lock at the same moment")
    return lease if handover else lease.start()


def unlock(store, *, confirmed: bool) -> str:
    """Remove a stale or damaged lock (``depfusion unlock``); returns a line saying whose it was
    (or that there was none).

    Raises
    ------
    JobLockedError
        The lock is live: its holder renews it.
    JobError
        ``confirmed`` is false (nothing is removed without it).
    """
    info = lock_info(store)
    if info.state == "none":
        return f"{store.location}: no lock to remove"
    if info.state == "live":
        raise JobLockedError(f"{store.location}: {jobstate.LOCK} = {info.describe()}: the lock is live (its holder "
                             f"renews it); stop the job with `depfusion cancel {store.location}` instead")
    why = "damaged" if info.state == "corrupt" else "stale (its lease ran out)"
    if not confirmed:
        raise JobError(f"{store.location}: {jobstate.LOCK} = {info.describe()}: the lock is {why}; "
                       f"pass --yes to remove it")
    if jobstate.read_lock_bytes(store) != info.raw:
        raise JobLockedError(f"{store.location}: {jobstate.LOCK}: changed while it was looked at; try again")
    jobstate.delete_lock(store)
    return f"{store.location}: removed the {why} lock of {info.describe()}"
